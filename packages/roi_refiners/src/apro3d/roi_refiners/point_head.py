"""The auxiliary point head (paper Eq. 10; the official ``SECONDPointHead``).

It reads sparse feature maps (F3, F4 by default) as point sets, projects each to a common width,
and predicts per point: foreground (focal loss), intra-object part location (BCE on sigmoid) and the
offset to the object centre (smooth-L1 on ``box_ops.PointResidualCoder`` codes with class mean
sizes). Points inside a ground-truth box are foreground; those only inside the box enlarged by
``gt_extra_width`` are ignored by the classification loss. Its losses train the backbone; it plays
no part at inference.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from apro3d.box_ops import PointResidualCoder, points_in_boxes, points_to_box_frame
from apro3d.box_ops.structures import FeatureSpec, GroundTruth, PointFeatures

from .losses import smooth_l1
from .point_rows import linear_moments, moments_bn_act_linear, row_moments, update_running_stats, uses_batch_stats

__all__ = ["AuxiliaryPointHeadConfig", "AuxiliaryPointHead", "branch_on_rows", "sigmoid_focal_loss"]


@dataclass(frozen=True)
class AuxiliaryPointHeadConfig:
    """Defaults: the official ``swh_kitti.yaml`` POINT_HEAD (34,439 parameters)."""

    sources: tuple[tuple[str, int], ...] = (("x_conv3", 64), ("x_conv4", 64))
    unified_dim: int = 64
    hidden: int = 128
    gt_extra_width: tuple[float, float, float] = (0.2, 0.2, 0.2)
    #: class mean sizes (dx, dy, dz) for the centre code, 0-based class order (KITTI Car, Ped, Cyc)
    mean_sizes: tuple[tuple[float, float, float], ...] = (
        (3.9, 1.6, 1.56),
        (0.8, 0.6, 1.73),
        (1.76, 0.6, 1.73),
    )
    cls_weight: float = 1.0
    part_weight: float = 1.0
    center_weight: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_beta: float = 1.0 / 9.0

    def __post_init__(self) -> None:
        if not self.sources:
            raise ValueError("sources: expected at least one (name, channels) pair, got none")
        if len(self.gt_extra_width) != 3 or min(self.gt_extra_width) < 0:
            raise ValueError(f"gt_extra_width: expected 3 non-negative floats, got {self.gt_extra_width}")
        if not self.mean_sizes or any(len(m) != 3 or min(m) <= 0 for m in self.mean_sizes):
            raise ValueError(f"mean_sizes: expected positive (dx, dy, dz) per class, got {self.mean_sizes}")


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float, gamma: float) -> Tensor:
    """Elementwise focal loss on logits (any shape) with {0, 1} targets."""
    p = torch.sigmoid(logits)
    alpha_w = targets * alpha + (1 - targets) * (1 - alpha)
    pt = targets * (1 - p) + (1 - targets) * p
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    return alpha_w * pt.pow(gamma) * bce


def branch_on_rows(branch: nn.Sequential, x: Tensor, index: Tensor, moments: tuple[Tensor, Tensor]) -> Tensor:
    """``branch(x)[index]`` for a ``Linear, BatchNorm1d, activation, Linear`` branch, computing only
    the rows ``index``.

    In training the BatchNorm's statistics are still those of *all* rows of x, taken from x's
    moments (``moments = (mean, covariance)`` of x, shared by every branch on the same x): the
    pre-activation h = x Wᵀ + b has mean ``mean Wᵀ + b`` and variance ``diag(W Σ Wᵀ)``; the running
    statistics are updated as ``nn.BatchNorm1d`` updates them. Gradients reach every row of x
    through the moments. In eval the rows are independent and only ``index`` is computed.
    x: (N, C); index: (K,) int64. Returns (K, C_out).
    """
    l1, bn, act, l2 = branch
    sub = x.index_select(0, index)
    if not uses_batch_stats(bn):
        return branch(sub)
    if moments[0] is None:
        raise ValueError("moments: expected x's (mean, covariance) for a BatchNorm on batch statistics, got None")
    n = x.shape[0]
    if n <= 1:
        raise ValueError(f"Expected more than 1 value per channel when training, got input size {n}")
    mean_x, cov_x = moments
    w = l1.weight
    mean, var = linear_moments(w, mean_x, cov_x)  # var biased
    if l1.bias is not None:
        mean = mean + l1.bias
    h = l1(sub)
    scale = torch.rsqrt(var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -mean * scale if bn.bias is None else bn.bias - mean * scale
    out = l2(act(torch.addcmul(shift, h, scale)))
    update_running_stats(bn, mean, var, n)
    return out


def _branch_on_all_rows(branch: nn.Sequential, x: Tensor, moments: tuple[Tensor, Tensor]) -> Tensor:
    """``branch(x)`` for a ``Linear (no bias), BatchNorm1d, ReLU, Linear`` branch; in training through
    :func:`moments_bn_act_linear` (statistics from x's shared moments, rows in cache-sized chunks: no
    (N, hidden) tensor is formed)."""
    l1, bn, _, l2 = branch
    if not uses_batch_stats(bn):
        return branch(x)
    out = moments_bn_act_linear(x, moments, x.shape[0], l1.weight, bn, "relu", l2.weight)
    return out if l2.bias is None else out + l2.bias


def _branch(c_in: int, hidden: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(c_in, hidden, bias=False),
        nn.BatchNorm1d(hidden),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, c_out),
    )


class AuxiliaryPointHead(nn.Module):
    def __init__(self, config: AuxiliaryPointHeadConfig | None = None):
        super().__init__()
        self.config = cfg = config or AuxiliaryPointHeadConfig()
        self.required_features = [FeatureSpec(n, c) for n, c in cfg.sources]
        self.projections = nn.ModuleList(nn.Linear(c, cfg.unified_dim, bias=False) for _, c in cfg.sources)
        self.cls = _branch(cfg.unified_dim, cfg.hidden, 1)
        self.part = _branch(cfg.unified_dim, cfg.hidden, 3)
        self.center = _branch(cfg.unified_dim, cfg.hidden, 3)
        self.coder = PointResidualCoder(mean_sizes=cfg.mean_sizes, use_mean_size=True)

    def point_rows(self, features: dict[str, PointFeatures]) -> tuple[Tensor, Tensor, Tensor]:
        """xyz (N, 3), batch_index (N,) and projected features (N, unified_dim) of all points of all
        sources."""
        xyz, bi, feats = [], [], []
        for (name, _), proj in zip(self.config.sources, self.projections, strict=True):
            f = features[name]
            xyz.append(f.xyz)
            bi.append(f.batch_index)
            feats.append(proj(f.features))
        return torch.cat(xyz), torch.cat(bi), torch.cat(feats)

    def predict(self, features: dict[str, PointFeatures]) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """xyz (N, 3), batch_index (N,), cls logits (N,), part logits (N, 3), centre codes (N, 3) of all
        points of all sources."""
        xyz, bi, x = self.point_rows(features)
        return xyz, bi, self.cls(x).squeeze(-1), self.part(x), self.center(x)

    @torch.no_grad()
    def targets(self, xyz: Tensor, batch_index: Tensor, gt: GroundTruth) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """fg (N,) bool, ignore (N,) bool, part targets (N, 3), centre targets (N, 3) (zero off fg)."""
        n = xyz.shape[0]
        fg = torch.zeros(n, dtype=torch.bool, device=xyz.device)
        ignore = torch.zeros_like(fg)
        part = xyz.new_zeros((n, 3))
        center = xyz.new_zeros((n, 3))
        extra = torch.tensor(self.config.gt_extra_width, dtype=xyz.dtype, device=xyz.device)
        for b in range(gt.boxes.shape[0]):
            sel = (batch_index == b).nonzero().view(-1)
            boxes = gt.boxes[b][gt.valid[b]][:, :7].to(xyz.dtype)
            if sel.numel() == 0 or boxes.shape[0] == 0:
                continue
            labels = gt.labels[b][gt.valid[b]]
            pts = xyz[sel]
            box_of = points_in_boxes(pts, boxes)
            in_big = points_in_boxes(pts, boxes, extra) >= 0
            inside = box_of >= 0
            fg[sel] = inside
            ignore[sel] = in_big & ~inside
            if inside.any():
                idx = sel[inside]
                own = boxes[box_of[inside]]
                local = points_to_box_frame(pts[inside][:, None, :], own)[:, 0]
                part[idx] = local / own[:, 3:6] + 0.5  # in [0, 1] up to rounding on the faces
                center[idx] = self.coder.encode(own, pts[inside], labels[box_of[inside]])[:, 0:3]
        return fg, ignore, part, center

    def forward(self, features: dict[str, PointFeatures], gt: GroundTruth) -> dict[str, Tensor]:
        """The three auxiliary losses ``aux_cls``, ``aux_part``, ``aux_center``."""
        cfg = self.config
        xyz, bi, x = self.point_rows(features)
        # every branch's BatchNorm statistics are those of all rows of x, from x's moments (shared)
        batch_stats = any(uses_batch_stats(b[1]) for b in (self.cls, self.part, self.center))
        moments = row_moments(x) if batch_stats else (None, None)
        cls = _branch_on_all_rows(self.cls, x, moments).squeeze(-1)
        fg, ignore, part_t, center_t = self.targets(xyz.detach(), bi, gt)
        n_pos = max(int(fg.sum()), 1)
        weights = (~ignore).to(cls.dtype) / n_pos
        loss_cls = (sigmoid_focal_loss(cls, fg.to(cls.dtype), cfg.focal_alpha, cfg.focal_gamma) * weights).sum()
        # the part and centre losses read foreground points only: those branches run on them alone
        # (their BatchNorm statistics still come from all points, as in the official head)
        idx = fg.nonzero().view(-1)
        part = branch_on_rows(self.part, x, idx, moments)
        center = branch_on_rows(self.center, x, idx, moments)
        bce = F.binary_cross_entropy_with_logits(part, part_t[idx].clamp(0.0, 1.0), reduction="none")
        loss_part = bce.sum() / (3 * n_pos)
        loss_center = smooth_l1(center - center_t[idx], cfg.smooth_l1_beta).sum() / n_pos
        return {
            "aux_cls": loss_cls * cfg.cls_weight,
            "aux_part": loss_part * cfg.part_weight,
            "aux_center": loss_center * cfg.center_weight,
        }
