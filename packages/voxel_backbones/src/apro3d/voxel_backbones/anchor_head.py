"""SECOND's dense anchor head (OpenPCDet's ``AnchorHeadSingle``): per-anchor class, box and direction."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from apro3d.box_ops.structures import GroundTruth

from . import anchor_head_losses as L
from .anchor_generator import AnchorClassConfig, AnchorGenerator
from .target_assigner import AnchorTargetAssigner, AnchorTargets

__all__ = ["AnchorHeadConfig", "HeadPredictions", "AnchorHead"]


@dataclass(frozen=True)
class AnchorHeadConfig:
    """Anchors per class, the BEV map's stride, losses and their weights (OpenPCDet's SECOND values)."""

    classes: tuple[AnchorClassConfig, ...]
    feature_map_stride: int = 8
    box_size: int = 7
    dir_offset: float = math.pi / 4
    dir_limit_offset: float = 0.0
    num_dir_bins: int = 2
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_beta: float = 1.0 / 9.0
    code_weights: tuple[float, ...] = field(default=(1.0,) * 7)
    cls_weight: float = 1.0
    loc_weight: float = 2.0
    dir_weight: float = 0.2

    def __post_init__(self) -> None:
        if not self.classes:
            raise ValueError("classes: expected at least one AnchorClassConfig, got ()")
        names = [c.name for c in self.classes]
        if len(set(names)) != len(names):
            raise ValueError(f"classes: expected distinct class names, got {names}")
        if not isinstance(self.feature_map_stride, int) or self.feature_map_stride < 1:
            raise ValueError(f"feature_map_stride: expected a positive int, got {self.feature_map_stride!r}")
        if not isinstance(self.box_size, int) or self.box_size < 7:
            raise ValueError(f"box_size: expected an int >= 7, got {self.box_size!r}")
        if len(self.code_weights) != self.box_size:
            raise ValueError(f"code_weights: expected {self.box_size} weights (one per box column), "
                             f"got {len(self.code_weights)}")
        if not isinstance(self.num_dir_bins, int) or self.num_dir_bins < 2:
            raise ValueError(f"num_dir_bins: expected an int >= 2, got {self.num_dir_bins!r}")

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.classes)


@dataclass(frozen=True)
class HeadPredictions:
    """Raw head outputs over ``N = H * W * A`` anchors (order: row, column, anchor slot).

    ``cls_logits`` (B, N, C); ``box_codes`` (B, N, code_size); ``dir_logits`` (B, N, num_dir_bins);
    ``anchors`` (N, 7); ``anchor_class`` (N,) int64.
    """

    cls_logits: Tensor
    box_codes: Tensor
    dir_logits: Tensor
    anchors: Tensor
    anchor_class: Tensor


class AnchorHead(nn.Module):
    """1x1 convs on the BEV features: ``conv_cls`` (A*C), ``conv_box`` (A*code), ``conv_dir_cls`` (A*bins).

    ``point_cloud_range`` and ``grid_size`` ``(nx, ny, nz)`` place the anchors; the BEV map must have
    ``ny / stride`` rows and ``nx / stride`` columns.
    """

    def __init__(self, input_channels: int, config: AnchorHeadConfig, point_cloud_range, grid_size) -> None:
        super().__init__()
        from apro3d.box_ops import ResidualCoder

        self.config = config
        nx, ny = int(grid_size[0]), int(grid_size[1])
        s = config.feature_map_stride
        if nx % s or ny % s:
            raise ValueError(f"grid_size: expected nx, ny divisible by feature_map_stride {s}, got {nx} x {ny}")
        self.map_size = (ny // s, nx // s)
        self.box_coder = ResidualCoder(box_size=config.box_size)
        self.anchor_generator = AnchorGenerator(point_cloud_range, config.classes)
        self.assigner = AnchorTargetAssigner(config.classes, self.box_coder)
        self.num_classes = len(config.classes)
        a = self.anchor_generator.anchors_per_location
        self.anchors_per_location = a
        code = self.box_coder.code_size
        self.conv_cls = nn.Conv2d(input_channels, a * self.num_classes, 1)
        self.conv_box = nn.Conv2d(input_channels, a * code, 1)
        self.conv_dir_cls = nn.Conv2d(input_channels, a * config.num_dir_bins, 1)
        self._anchor_cache: dict = {}
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """OpenPCDet's init: class prior 0.01 in the class bias, near-zero box weights."""
        prior = 0.01
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - prior) / prior))
        nn.init.normal_(self.conv_box.weight, mean=0.0, std=0.001)

    def anchors(self, device, dtype) -> tuple[Tensor, Tensor]:
        key = (str(device), dtype)
        hit = self._anchor_cache.get(key)
        if hit is None:
            h, w = self.map_size
            anchors = self.anchor_generator.generate(h, w, device=device, dtype=dtype).reshape(-1, 7)
            cls = self.anchor_generator.class_of_anchor(device).repeat(h * w)
            hit = (anchors, cls)
            self._anchor_cache[key] = hit
        return hit

    def forward(self, bev: Tensor) -> HeadPredictions:
        b, _, h, w = bev.shape
        if (h, w) != self.map_size:
            raise ValueError(f"bev: expected a {self.map_size[0]} x {self.map_size[1]} map (grid / stride "
                             f"{self.config.feature_map_stride}), got {h} x {w}")

        def flat(x: Tensor, k: int) -> Tensor:
            return x.permute(0, 2, 3, 1).reshape(b, h * w * self.anchors_per_location, k)

        anchors, anchor_class = self.anchors(bev.device, bev.dtype)
        return HeadPredictions(cls_logits=flat(self.conv_cls(bev), self.num_classes),
                               box_codes=flat(self.conv_box(bev), self.box_coder.code_size),
                               dir_logits=flat(self.conv_dir_cls(bev), self.config.num_dir_bins),
                               anchors=anchors, anchor_class=anchor_class)

    def assign_targets(self, preds: HeadPredictions, gt: GroundTruth) -> AnchorTargets:
        return self.assigner.assign(preds.anchors, preds.anchor_class, gt)

    def loss(self, preds: HeadPredictions, gt: GroundTruth) -> dict[str, Tensor]:
        """``rpn_cls``, ``rpn_loc``, ``rpn_dir`` (already weighted; their sum is the RPN loss)."""
        with torch.no_grad():
            targets = self.assign_targets(preds, gt)
        return self.loss_from_targets(preds, targets)

    def loss_from_targets(self, preds: HeadPredictions, targets: AnchorTargets) -> dict[str, Tensor]:
        c = self.config
        b = preds.cls_logits.shape[0]
        pos = targets.positive.to(preds.cls_logits.dtype)
        cared = (targets.positive | targets.negative).to(preds.cls_logits.dtype)
        # normalise every frame's losses by its number of positives (at least 1)
        normaliser = pos.sum(dim=1, keepdim=True).clamp(min=1.0)
        one_hot = torch.zeros_like(preds.cls_logits)
        one_hot.scatter_(-1, targets.labels.unsqueeze(-1), 1.0)
        one_hot = one_hot * pos.unsqueeze(-1)
        cls = L.sigmoid_focal_loss(preds.cls_logits, one_hot, c.focal_alpha, c.focal_gamma)
        cls_loss = (cls * (cared / normaliser).unsqueeze(-1)).sum() / b

        p_enc, t_enc = L.add_sin_difference(preds.box_codes, targets.box_targets)
        code_w = p_enc.new_tensor(c.code_weights)
        loc = L.smooth_l1((p_enc - t_enc) * code_w, c.smooth_l1_beta)
        loc_loss = (loc * (pos / normaliser).unsqueeze(-1)).sum() / b

        headings = targets.box_targets[..., 6] + preds.anchors[:, 6].unsqueeze(0)
        bins = L.direction_bins(headings, c.dir_offset, c.num_dir_bins)
        dir_loss = L.weighted_cross_entropy(preds.dir_logits, bins, pos / normaliser).sum() / b
        return {"rpn_cls": cls_loss * c.cls_weight, "rpn_loc": loc_loss * c.loc_weight,
                "rpn_dir": dir_loss * c.dir_weight}

    def decode(self, preds: HeadPredictions) -> Tensor:
        """Boxes (B, N, box_size) with the heading's half-turn chosen by the direction classifier."""
        c = self.config
        b, n, _ = preds.box_codes.shape
        anchors = preds.anchors.unsqueeze(0).expand(b, n, preds.anchors.shape[1])
        boxes = self.box_coder.decode(preds.box_codes, anchors)
        period = 2 * math.pi / c.num_dir_bins
        dir_labels = preds.dir_logits.argmax(dim=-1).to(boxes.dtype)
        shifted = boxes[..., 6] - c.dir_offset
        # limit_period(shifted, dir_limit_offset, period): shifted - floor(shifted / period + off) * period
        rot = shifted - torch.floor(shifted / period + c.dir_limit_offset) * period
        heading = rot + c.dir_offset + period * dir_labels
        return torch.cat([boxes[..., :6], heading.unsqueeze(-1), boxes[..., 7:]], dim=-1)
