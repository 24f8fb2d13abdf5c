"""The ROI Feature Encoder (RFE): APRO3D-Net's refinement stage (paper §III-B).

For every ROI: pool points of several feature maps (``pooling``), project each source to d_a,
start from a learnt embedding of the ROI's class, update it with Attention Modules over the pooled
points (``multi_scale``), and read a confidence and 7 box residuals off it (``heads``). In training
the ROIs are first re-sampled against the ground truth (``target_sampler``) and the losses
(``losses``, optionally the auxiliary point head's) are returned in ``RefinerOutput.losses``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import Tensor, nn

from apro3d.box_ops.structures import FeatureSpec, GroundTruth, PointFeatures

from .attention import ATTENTION_TYPES
from .attention_module import AttentionModule
from .extractors import PointPoolExtractor
from .heads import RefinementHeads
from .losses import RefinementLossConfig
from .multi_scale import SCHEMES, AllAtOnceScheme, SequentialScheme
from .point_head import AuxiliaryPointHead, AuxiliaryPointHeadConfig
from .point_rows import PointRows, dense_rows
from .pooling import PooledPoints
from .position_encoding import POSITION_ENCODINGS, position_input_dim, position_mlp_terms
from .roi_head import RoiHead
from .target_sampler import RoiTargetConfig

__all__ = ["PoolSource", "RoiFeatureEncoderConfig", "RoiFeatureEncoder"]


@dataclass(frozen=True)
class PoolSource:
    """One pooled feature map: its name in ``RPNOutput.features``, channels, points per ROI."""

    name: str
    channels: int
    num_points: int

    def __post_init__(self) -> None:
        if not self.name or "." in self.name:
            raise ValueError(f"PoolSource.name: expected a non-empty name without '.', got {self.name!r}")
        if self.channels < 1:
            raise ValueError(f"PoolSource.channels: expected >= 1, got {self.channels}")
        if self.num_points < 1:
            raise ValueError(f"PoolSource.num_points: expected >= 1, got {self.num_points}")


@dataclass(frozen=True)
class RoiFeatureEncoderConfig:
    """Defaults are the official ``swh_kitti.yaml`` (SECONDAttnHead) values."""

    num_classes: int = 3
    sources: tuple[PoolSource, ...] = (
        PoolSource("x_conv4", 64, 64),
        PoolSource("x_conv3", 64, 128),
        PoolSource("x_conv1", 16, 256),
    )
    pool_extra_width: tuple[float, float, float] = (0.5, 0.5, 0.5)
    #: the paper's refiner does not back-propagate into the backbone through pooling
    detach_pooled_features: bool = True
    attention_dim: int = 128
    hidden_dim: int = 256
    attention: str = "vector"  # or "multihead"
    heads: int = 4  # multihead only
    position_encoding: str = "center_and_vertices"  # none | center | center_and_vertices | vertices
    scheme: str = "sequential"  # or "all_at_once"
    repetitions: int = 3  # sequential: sweeps over all sources
    depth: int = 4  # all_at_once: modules in the stack
    max_drop_path: float = 0.3
    shared_fc: tuple[int, ...] = (256, 256)
    cls_fc: tuple[int, ...] = (256, 256)
    reg_fc: tuple[int, ...] = (256, 256)
    dropout: float = 0.3
    targets: RoiTargetConfig = field(default_factory=RoiTargetConfig)
    loss: RefinementLossConfig = field(default_factory=RefinementLossConfig)
    #: the auxiliary point head on F3/F4 (Eq. 10); None switches it off
    auxiliary: AuxiliaryPointHeadConfig | None = field(default_factory=AuxiliaryPointHeadConfig)

    def __post_init__(self) -> None:
        if self.num_classes < 1:
            raise ValueError(f"num_classes: expected >= 1, got {self.num_classes}")
        if not self.sources:
            raise ValueError("sources: expected at least one PoolSource, got none")
        names = [s.name for s in self.sources]
        if len(set(names)) != len(names):
            raise ValueError(f"sources: expected distinct names, got {names}")
        if self.attention not in ATTENTION_TYPES:
            raise ValueError(f"attention: expected one of {ATTENTION_TYPES}, got {self.attention!r}")
        if self.position_encoding not in POSITION_ENCODINGS:
            raise ValueError(
                f"position_encoding: expected one of {POSITION_ENCODINGS}, got {self.position_encoding!r}"
            )
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme: expected one of {SCHEMES}, got {self.scheme!r}")
        if self.attention == "multihead" and (self.heads < 1 or self.attention_dim % self.heads):
            raise ValueError(
                f"heads: expected a positive divisor of attention_dim {self.attention_dim}, got {self.heads}"
            )
        if not 0.0 <= self.max_drop_path < 1.0:
            raise ValueError(f"max_drop_path: expected a probability in [0, 1), got {self.max_drop_path}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: expected a probability in [0, 1), got {self.dropout}")
        if len(self.pool_extra_width) != 3 or min(self.pool_extra_width) < 0:
            raise ValueError(f"pool_extra_width: expected 3 non-negative floats, got {self.pool_extra_width}")
        if not self.shared_fc:
            raise ValueError("shared_fc: expected at least one layer width, got none")


def distinct_rows(
    pooled: PooledPoints,
    position: Tensor | tuple[Tensor, int, Tensor | None] | None,
    projection: Tensor | None,
) -> PointRows:
    """The pooled points as rows: with the cyclic layout of ``pool_points``, only the distinct slots
    of each ROI (``min(count, M)``, one for an empty ROI), weighted by how often they occur.

    position: the position MLP input, (R, M, D), or its terms ``(per_point (R, M, D'), tile, per_roi
    (R, D) or None)`` as ``position_mlp_terms`` gives them, or None; projection: (d, C) source
    projection weight.
    """
    feats = pooled.features
    r, m, _ = feats.shape
    tile, pos_roi = 1, None
    if isinstance(position, tuple):
        position, tile, pos_roi = position
    distinct = pooled.count.clamp(1, m)
    if not pooled.cyclic or r == 0 or bool((distinct == m).all()):
        return replace(dense_rows(feats, position, projection), position_tile=tile, position_roi=pos_roi)
    roi = torch.repeat_interleave(torch.arange(r, device=feats.device), distinct)
    first = torch.cumsum(distinct, 0) - distinct
    slot = torch.arange(roi.shape[0], device=feats.device) - first.index_select(0, roi)
    period = distinct.index_select(0, roi)
    weight = torch.div(m - 1 - slot, period, rounding_mode="floor") + 1
    flat = roi * m + slot  # flat index_select: the rows of feats[roi, slot], several times faster on CPU
    return PointRows(
        features=feats.reshape(r * m, -1).index_select(0, flat),
        position=None if position is None else position.reshape(r * m, -1).index_select(0, flat),
        roi=roi,
        weight=weight.to(feats.dtype),
        num_rois=r,
        num_dense=r * m,
        uniform=None,
        projection=projection,
        position_tile=tile,
        position_roi=pos_roi,
    )


class RoiFeatureEncoder(RoiHead):
    """The RFE refiner (``RoiHead`` parts: ``PointPoolExtractor`` -> source projections, class
    embedding and attention scheme -> ``RefinementHeads``); the ``Refiner`` protocol of
    ``apro3d.box_ops.structures``.

    ``forward(rpn_output, gt)`` is ``RoiHead``'s: eval (or no ``gt``) refines every valid proposal
    in the proposals' (B, K) layout; training with ``gt`` re-samples the ROIs per frame
    (``targets.rois_per_frame``, GT boxes added to the candidates) and returns the losses
    ``refine_cls``, ``refine_reg``, ``refine_corner`` and, with the auxiliary head on, ``aux_cls``,
    ``aux_part``, ``aux_center``.
    """

    def __init__(self, config: RoiFeatureEncoderConfig | None = None):
        cfg = config or RoiFeatureEncoderConfig()
        super().__init__(cfg.num_classes, cfg.targets, cfg.loss)
        self.config = cfg
        self.extractor = PointPoolExtractor(cfg.sources, cfg.pool_extra_width, cfg.detach_pooled_features)
        d = cfg.attention_dim
        self.source_projections = nn.ModuleList(nn.Linear(s.channels, d, bias=False) for s in cfg.sources)
        self.class_embedding = nn.Embedding(cfg.num_classes, d)
        pos_dim = position_input_dim(cfg.position_encoding)

        def make_module(p: float) -> AttentionModule:
            return AttentionModule(d, cfg.hidden_dim, pos_dim, p, cfg.attention, cfg.heads)

        names = [s.name for s in cfg.sources]
        if cfg.scheme == "sequential":
            self.scheme = SequentialScheme(names, cfg.repetitions, cfg.max_drop_path, make_module)
        else:
            self.scheme = AllAtOnceScheme(names, cfg.depth, cfg.max_drop_path, make_module)
        self.heads = RefinementHeads(d, cfg.shared_fc, cfg.cls_fc, cfg.reg_fc, cfg.dropout, code_size=7)
        self.auxiliary = AuxiliaryPointHead(cfg.auxiliary) if cfg.auxiliary is not None else None
        self.required_features: list[FeatureSpec] = list(self.extractor.required_features)
        if self.auxiliary is not None:
            have = {s.name: s.channels for s in cfg.sources}
            for spec in self.auxiliary.required_features:
                if spec.name in have and have[spec.name] != spec.channels:
                    raise ValueError(
                        f"auxiliary: feature map {spec.name!r} has {spec.channels} channels "
                        f"there but {have[spec.name]} in sources"
                    )
                if spec.name not in have:
                    self.required_features.append(spec)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The official initialisation: Xavier-normal for the 1x1 (conv) layers, i.e. the heads, γ and
        the position MLPs, zero biases; N(0, 0.001) for the last regression layer; torch defaults
        for the rest."""
        conv_like = [self.heads]
        for m in self.scheme.modules():
            if isinstance(m, AttentionModule):
                if hasattr(m.attention, "weight_mlp"):
                    conv_like.append(m.attention.weight_mlp)
                if m.position_mlp is not None:
                    conv_like.append(m.position_mlp)
        for part in conv_like:
            for m in part.modules():
                if isinstance(m, nn.Linear):
                    nn.init.xavier_normal_(m.weight)
                    if m.bias is not None:
                        nn.init.zeros_(m.bias)
        nn.init.normal_(self.heads.reg.out.weight, mean=0.0, std=0.001)
        nn.init.zeros_(self.heads.reg.out.bias)

    # ------------------------------------------------------------------------------------------
    def encode(self, pooled: dict[str, PooledPoints], roi_sizes: Tensor, roi_labels: Tensor) -> Tensor:
        """ROI features (R, d_a) from pooled points (canonical xyz, features, empty flags).

        roi_sizes: (R, 3) dx, dy, dz of the (not enlarged) ROIs; roi_labels: (R,) int64 0-based.
        """
        cfg = self.config
        if roi_labels.numel() and (int(roi_labels.min()) < 0 or int(roi_labels.max()) >= cfg.num_classes):
            raise ValueError(
                f"roi_labels: expected 0-based labels in [0, {cfg.num_classes}), got range "
                f"[{int(roi_labels.min())}, {int(roi_labels.max())}]"
            )
        inputs = {}
        for src, proj in zip(cfg.sources, self.source_projections, strict=True):
            p = pooled[src.name]
            pos = position_mlp_terms(p.xyz, roi_sizes, p.empty, cfg.position_encoding)
            inputs[src.name] = distinct_rows(p, pos, proj.weight)
        roi = self.class_embedding(roi_labels)
        return self.scheme(roi, inputs)

    def pool(
        self, features: dict[str, PointFeatures], rois: Tensor, roi_frame: Tensor, batch_size: int
    ) -> dict[str, PooledPoints]:
        """The extractor: every source's pooled points of R ROIs (R, 7) of frames ``roi_frame``."""
        return self.extractor(features, rois, roi_frame, batch_size)

    # -- RoiHead parts ---------------------------------------------------------------------------
    def encode_rois(self, extracted: dict[str, PooledPoints], rois: Tensor, labels: Tensor) -> Tensor:
        return self.encode(extracted, rois[:, 3:6], labels)

    def run_heads(self, encoded: Tensor) -> tuple[Tensor, Tensor]:
        return self.heads(encoded)

    def auxiliary_losses(self, features, gt: GroundTruth) -> dict[str, Tensor]:
        return self.auxiliary(features, gt) if self.auxiliary is not None else {}
