"""PointRCNN's refinement head (OpenPCDet ``PointRCNNHead``), for any RPN that offers per-point
features and per-point foreground scores.

For every ROI (OpenPCDet ``roipoint_pool3d`` semantics, through ``pooling.pool_points``): the first
``num_points`` (512) points inside the ROI enlarged by ``pool_extra_width`` (in point order, after a
random permutation in training), repeated cyclically when fewer, zeros when none; each carries
``[x, y, z, score, depth, features]`` with depth = ``|xyz| / depth_normalizer - 0.5`` (70 m) and
xyz moved into the ROI's canonical frame. The gradient does not reach the RPN through pooling (as the
original, which pools under ``no_grad``). Then:

* ``xyz_up_layer``: [x, y, z, score, depth] -> 128 -> 128 (1x1 conv + ReLU, no BN: ``USE_BN: False``),
  concatenated with the 128 point features and merged back to 128 (``merge_down_layer``);
* three PointNet++ set-abstraction layers on the 512 canonical points: FPS 128, ball r 0.2, 16
  samples, MLP [128, 128, 128]; FPS 32, r 0.4, 16, [128, 128, 256]; all points, [256, 256, 512];
* ``cls_layers`` [256, 256] -> 1 logit and ``reg_layers`` [256, 256] -> 7 residuals (1x1 Conv1d + BN
  + ReLU, dropout after the first layer, as the original).

Targets and losses are the package's shared modules: ``RoiTargetSampler`` (defaults here: OpenPCDet's
PointRCNN TARGET_CONFIG, ``cls_score_type "cls"``: label 1 above IoU 0.6, 0 below 0.45, ignored in
between; regression above 0.55; no GT boxes added to the candidates), ``box_coding`` residuals in the
ROI's canonical frame, ``RefinementLoss`` (BCE + smooth-L1 + corner loss). Module and layer names are
OpenPCDet's, so ``pointrcnn_head_from_openpcdet`` only strips the ``roi_head.`` prefix.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from apro3d.box_ops.pointnet import SetAbstraction, SharedMLP
from apro3d.box_ops.structures import PointFeatures

from .extractors import PointRCNNPoolExtractor
from .losses import RefinementLossConfig
from .pooling import PooledPoints
from .roi_head import RoiHead
from .target_sampler import RoiTargetConfig

__all__ = ["PointRCNNHeadConfig", "PointRCNNHead", "RoiSetAbstraction", "pointrcnn_head_from_openpcdet"]


def _pointrcnn_targets() -> RoiTargetConfig:
    return RoiTargetConfig(rois_per_frame=128, fg_ratio=0.5, fg_iou=0.55, bg_iou=0.55, bg_iou_lo=0.1,
                           hard_bg_ratio=0.8, cls_fg_iou=0.6, cls_bg_iou=0.45, reg_fg_iou=0.55,
                           add_gt_to_candidates=False, cls_score_type="cls")


@dataclass(frozen=True)
class PointRCNNHeadConfig:
    """Defaults: OpenPCDet ``pointrcnn.yaml`` ROI_HEAD (829,704 parameters)."""

    num_classes: int = 3
    #: the RPN's per-point feature map and its channels, and its 1-channel per-point score map
    features: str = "point_features"
    feature_channels: int = 128
    scores: str = "point_scores"
    num_points: int = 512
    pool_extra_width: tuple[float, float, float] = (0.0, 0.0, 0.0)
    depth_normalizer: float = 70.0
    xyz_up_layer: tuple[int, ...] = (128, 128)
    #: per SA layer: centres (None: one group of all points), radius, samples (None with npoint None)
    sa_npoints: tuple[int | None, ...] = (128, 32, None)
    sa_radii: tuple[float | None, ...] = (0.2, 0.4, None)
    sa_nsamples: tuple[int | None, ...] = (16, 16, None)
    sa_mlps: tuple[tuple[int, ...], ...] = ((128, 128, 128), (128, 128, 256), (256, 256, 512))
    cls_fc: tuple[int, ...] = (256, 256)
    reg_fc: tuple[int, ...] = (256, 256)
    dropout: float = 0.0
    targets: RoiTargetConfig = field(default_factory=_pointrcnn_targets)
    loss: RefinementLossConfig = field(default_factory=RefinementLossConfig)

    def __post_init__(self) -> None:
        if self.num_classes < 1:
            raise ValueError(f"num_classes: expected >= 1, got {self.num_classes}")
        for name in ("features", "scores"):
            if not getattr(self, name):
                raise ValueError(f"{name}: expected a feature-map name, got {getattr(self, name)!r}")
        if self.features == self.scores:
            raise ValueError(f"features, scores: expected two different maps, got {self.features!r} twice")
        if self.feature_channels < 1 or self.num_points < 1:
            raise ValueError(f"feature_channels, num_points: expected >= 1, got {self.feature_channels}, "
                             f"{self.num_points}")
        if len(self.pool_extra_width) != 3 or min(self.pool_extra_width) < 0:
            raise ValueError(f"pool_extra_width: expected 3 non-negative floats, got {self.pool_extra_width}")
        if not self.depth_normalizer > 0:
            raise ValueError(f"depth_normalizer: expected > 0, got {self.depth_normalizer}")
        if not self.xyz_up_layer or min(self.xyz_up_layer) < 1:
            raise ValueError(f"xyz_up_layer: expected positive widths, got {self.xyz_up_layer}")
        n = len(self.sa_mlps)
        if n < 1 or not (len(self.sa_npoints) == len(self.sa_radii) == len(self.sa_nsamples) == n):
            raise ValueError(f"sa_npoints, sa_radii, sa_nsamples, sa_mlps: expected equally many (>= 1) "
                             f"entries, got {len(self.sa_npoints)}, {len(self.sa_radii)}, "
                             f"{len(self.sa_nsamples)}, {n}")
        prev = self.num_points
        for k in range(n):
            p, r, s = self.sa_npoints[k], self.sa_radii[k], self.sa_nsamples[k]
            if p is None:
                if r is not None or s is not None:
                    raise ValueError(f"SA layer {k}: a group-all layer (npoint None) takes radius and "
                                     f"nsample None, got {r}, {s}")
            else:
                if not (1 <= p <= prev) or r is None or r <= 0 or s is None or s < 1:
                    raise ValueError(f"SA layer {k}: expected 1 <= npoint <= {prev} points of the layer "
                                     f"before, radius > 0, nsample >= 1, got {p}, {r}, {s}")
                prev = p
            if not self.sa_mlps[k] or min(self.sa_mlps[k]) < 1:
                raise ValueError(f"sa_mlps[{k}]: expected positive widths, got {self.sa_mlps[k]}")
        if any(w < 1 for w in (*self.cls_fc, *self.reg_fc)):
            raise ValueError(f"cls_fc, reg_fc: expected positive widths, got {self.cls_fc}, {self.reg_fc}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: expected a probability in [0, 1), got {self.dropout}")


def _fc_layers(c_in: int, widths: Sequence[int], c_out: int, dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k, w in enumerate(widths):
        layers += [nn.Conv1d(c_in, w, kernel_size=1, bias=False), nn.BatchNorm1d(w), nn.ReLU()]
        if k == 0:
            layers.append(nn.Dropout(dropout))
        c_in = w
    layers.append(nn.Conv1d(c_in, c_out, kernel_size=1, bias=True))
    return nn.Sequential(*layers)


class RoiSetAbstraction(SetAbstraction):
    """A single-scale PointNet++ SA layer (``apro3d.box_ops.pointnet.SetAbstraction``) on per-ROI point
    sets, relative xyz concatenated first.

    ``(xyz (R, M, 3), features (R, C, M)) -> (new_xyz (R, S, 3) | None, new_features (R, C', S))``;
    with ``npoint`` None all M points form one group (absolute xyz, as the original ``GroupAll``)
    and S = 1.
    """

    def __init__(self, npoint: int | None, radius: float | None, nsample: int | None,
                 mlp: Sequence[int], in_channels: int) -> None:
        scales = ((), ()) if npoint is None else ((radius,), (nsample,))
        super().__init__(npoint, *scales, (mlp,), in_channels)
        self.radius, self.nsample = radius, nsample


class PointRCNNHead(RoiHead):
    """The PointRCNN refiner (``RoiHead`` parts: ``PointRCNNPoolExtractor`` -> xyz up / merge layers
    and the SA layers -> ``cls_layers`` / ``reg_layers``); the ``Refiner`` protocol of
    ``apro3d.box_ops.structures``.

    ``forward(rpn_output, gt)`` is ``RoiHead``'s: eval (or no ``gt``) refines every valid proposal in
    the proposals' (B, K) layout; training with ``gt`` re-samples ``targets.rois_per_frame`` ROIs per
    frame and returns ``refine_cls``, ``refine_reg``, ``refine_corner``. Boxes are decoded in each
    ROI's canonical frame; score = sigmoid(logit) (class-agnostic); label = the ROI's label.
    """

    def __init__(self, config: PointRCNNHeadConfig | None = None) -> None:
        cfg = config or PointRCNNHeadConfig()
        super().__init__(cfg.num_classes, cfg.targets, cfg.loss)
        self.config = cfg
        self.extractor = PointRCNNPoolExtractor(cfg.features, cfg.feature_channels, cfg.scores, cfg.num_points,
                                                cfg.pool_extra_width, cfg.depth_normalizer)
        self.required_features = list(self.extractor.required_features)
        c_up = cfg.xyz_up_layer[-1]
        self.xyz_up_layer = SharedMLP([5, *cfg.xyz_up_layer], norm=False)
        self.merge_down_layer = SharedMLP([c_up + cfg.feature_channels, c_up], norm=False)
        self.SA_modules = nn.ModuleList()
        c = c_up
        for k in range(len(cfg.sa_mlps)):
            sa = RoiSetAbstraction(cfg.sa_npoints[k], cfg.sa_radii[k], cfg.sa_nsamples[k], cfg.sa_mlps[k], c)
            self.SA_modules.append(sa)
            c = sa.out_channels
        self.cls_layers = _fc_layers(c, cfg.cls_fc, 1, cfg.dropout)
        self.reg_layers = _fc_layers(c, cfg.reg_fc, 7, cfg.dropout)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """As the original: Xavier-normal conv weights, zero biases, N(0, 0.001) for the last
        regression layer."""
        for m in self.modules():
            if isinstance(m, (nn.Conv1d, nn.Conv2d)):
                nn.init.xavier_normal_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.reg_layers[-1].weight, mean=0.0, std=0.001)

    # ------------------------------------------------------------------------------------------
    def pool(self, features: Mapping[str, PointFeatures], rois: Tensor, roi_frame: Tensor,
             batch_size: int) -> PooledPoints:
        """The extractor: pooled points (R, M, 3) canonical and (R, M, 2 + C) ``[score, depth, features]``."""
        return self.extractor(features, rois, roi_frame, batch_size)

    def encode_points(self, pooled: PooledPoints) -> Tensor:
        """The encoder: (R, C, 1) per-ROI features from pooled points."""
        xyz = pooled.xyz.contiguous()
        prefix = torch.cat([xyz, pooled.features[..., :2].to(xyz.dtype)], dim=-1)  # (R, M, 5)
        up = self.xyz_up_layer(prefix.transpose(1, 2).unsqueeze(-1))
        point = pooled.features[..., 2:].transpose(1, 2).unsqueeze(-1).to(up.dtype)
        x = self.merge_down_layer(torch.cat([up, point], dim=1)).squeeze(-1)  # (R, C, M)
        for sa in self.SA_modules:
            new_xyz, x = sa(xyz, x)
            if new_xyz is not None:
                xyz = new_xyz
        if x.shape[2] != 1:  # the last layer is not a group-all: pool what is left
            x = x.max(dim=2, keepdim=True).values
        return x

    def head(self, pooled: PooledPoints) -> tuple[Tensor, Tensor]:
        """cls logits (R,) and residuals (R, 7) from pooled points."""
        return self.run_heads(self.encode_points(pooled))

    # -- RoiHead parts ---------------------------------------------------------------------------
    def encode_rois(self, extracted: PooledPoints, rois: Tensor, labels: Tensor) -> Tensor:
        return self.encode_points(extracted)

    def run_heads(self, encoded: Tensor) -> tuple[Tensor, Tensor]:
        return self.cls_layers(encoded).reshape(-1), self.reg_layers(encoded).reshape(-1, 7)


def pointrcnn_head_from_openpcdet(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The ``PointRCNNHead`` state dict from a whole OpenPCDet PointRCNN ``model_state`` (or a
    checkpoint dict holding one): its ``roi_head.*`` entries with the prefix removed, layouts
    unchanged (the 1x1 convolutions are kept as convolutions)."""
    sd = state_dict.get("model_state", state_dict) if isinstance(state_dict, Mapping) else state_dict
    if not isinstance(sd, Mapping):
        raise ValueError(f"state_dict: expected a mapping of names to tensors, got {type(state_dict).__name__}")
    out = {k[len("roi_head."):]: v for k, v in sd.items() if k.startswith("roi_head.")}
    if not out:
        raise ValueError(f"state_dict: expected OpenPCDet keys starting with 'roi_head.', found none "
                         f"(first keys: {list(sd)[:5]})")
    return out
