"""Part-A²'s refinement stage (OpenPCDet's ``PartA2FCHead``): RoI-aware pooling, sparse convs, FC heads.

For every ROI, the RPN's stride-1 voxel features (``up_x1``, 16 ch) are max-pooled and its part
features (``point_parts``: 3 part locations + foreground score) avg-pooled into a ``g x g x g`` grid
(``roiaware_pool``); part locations of points scoring below ``seg_score_threshold`` are zeroed first and
the score is detached (as OpenPCDet). The non-empty voxels of all ROIs form two sparse tensors (batch =
ROI), each through two 3x3x3 submanifold conv + BN + ReLU blocks (``conv_rpn``, ``conv_part``, to
``num_features / 2`` channels each); their concatenation, densified to ``num_features x g^3`` per ROI,
feeds the shared FC layers and the classification / regression branches (``heads.RefinementHeads``).

Targets (``target_sampler``, PartA2.yaml: foreground and regression at IoU 0.65), box residuals
(``box_coding``) and losses (``losses``: ``refine_cls``, ``refine_reg``, ``refine_corner``) are the RFE's.

This head needs spconv, reached through ``apro3d.voxel_backbones.spconv_backend`` (which owns the
CPU conv algorithm and backward shim): install the optional extra ``apro3d-roi-refiners[parta2]``.
Both are imported when the head is built, never when this module is imported.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from apro3d.box_ops.structures import PointFeatures

from .extractors import RoiAwareExtractor
from .heads import RefinementHeads
from .losses import RefinementLossConfig
from .roi_head import RoiHead
from .target_sampler import RoiTargetConfig

__all__ = ["PARTA2_TARGETS", "PartA2FCHeadConfig", "PartA2FCHead", "parta2_head_from_openpcdet"]

#: PartA2.yaml's ROI_HEAD.TARGET_CONFIG: foreground at IoU >= 0.65 (min of REG_FG_THRESH and
#: CLS_FG_THRESH), hard background in [0.1, 0.65), regression at IoU > 0.65
PARTA2_TARGETS = RoiTargetConfig(rois_per_frame=128, fg_ratio=0.5, fg_iou=0.65, bg_iou=0.65, bg_iou_lo=0.1,
                                 hard_bg_ratio=0.8, cls_fg_iou=0.75, cls_bg_iou=0.25, reg_fg_iou=0.65)

_EXTRA_HINT = ("PartA2FCHead needs spconv and apro3d-voxel-backbones (its spconv_backend); install them with "
               "pip install 'apro3d-roi-refiners[parta2]'")


@dataclass(frozen=True)
class PartA2FCHeadConfig:
    """Defaults: OpenPCDet's ``PartA2.yaml`` ROI_HEAD (57,278,216 parameters)."""

    num_classes: int = 3
    rpn_features: str = "up_x1"
    rpn_channels: int = 16
    part_features: str = "point_parts"
    pool_size: int = 12
    #: channels after the two sparse branches together (each gives half)
    num_features: int = 128
    max_points_per_voxel: int = 128
    seg_score_threshold: float = 0.3
    shared_fc: tuple[int, ...] = (256, 256, 256)
    cls_fc: tuple[int, ...] = (256, 256)
    reg_fc: tuple[int, ...] = (256, 256)
    dropout: float = 0.3
    targets: RoiTargetConfig = field(default_factory=lambda: PARTA2_TARGETS)
    loss: RefinementLossConfig = field(default_factory=RefinementLossConfig)
    #: Part-A² trains its RPN through the pooling (OpenPCDet has a backward); True cuts that gradient
    detach_pooled_features: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.num_classes, int) or self.num_classes < 1:
            raise ValueError(f"num_classes: expected an int >= 1, got {self.num_classes!r}")
        for name in ("rpn_features", "part_features"):
            if not getattr(self, name):
                raise ValueError(f"{name}: expected a feature-map name, got {getattr(self, name)!r}")
        if self.rpn_features == self.part_features:
            raise ValueError(f"rpn_features, part_features: expected two different maps, got {self.rpn_features!r}")
        for name in ("rpn_channels", "pool_size", "max_points_per_voxel"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        if not isinstance(self.num_features, int) or self.num_features < 2 or self.num_features % 2:
            raise ValueError(f"num_features: expected a positive even int (two branches), got {self.num_features!r}")
        if not 0.0 <= self.seg_score_threshold <= 1.0:
            raise ValueError(f"seg_score_threshold: expected a number in [0, 1], got {self.seg_score_threshold!r}")
        if not self.shared_fc:
            raise ValueError("shared_fc: expected at least one layer width, got none")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: expected a probability in [0, 1), got {self.dropout!r}")


def _spconv_backend():
    try:
        import apro3d.voxel_backbones.spconv_backend as spconv_backend

        spconv_backend.spconv_module()
    except ImportError as exc:
        raise ImportError(f"{_EXTRA_HINT} ({exc})") from exc
    return spconv_backend


def _subm_block(sb, c_in: int, c_out: int, indice_key: str):
    """``[SubMConv3d 3x3x3 (no bias), BN, ReLU]``: OpenPCDet's ``post_act_block`` keys ``0.weight``, ``1.*``."""
    return sb.SparseSequential(sb.subm_conv3d(c_in, c_out, 3, padding=1, bias=False, indice_key=indice_key),
                               nn.BatchNorm1d(c_out, eps=1e-3, momentum=0.01), nn.ReLU())


class PartA2FCHead(RoiHead):
    """Part-A²'s refiner (``RoiHead`` parts: ``RoiAwareExtractor`` -> the two sparse branches ->
    ``RefinementHeads``; ``Refiner`` protocol), class-agnostic: one confidence and 7 residuals per ROI.

    ``forward(rpn_output, gt)`` is ``RoiHead``'s: eval (or no ``gt``) refines every valid proposal in
    the proposals' (B, K) layout; training with ``gt`` samples ``targets.rois_per_frame`` ROIs per frame
    (GT boxes added) and returns the (B, S) sampled ROIs refined, with ``refine_cls``, ``refine_reg``,
    ``refine_corner``. Score = sigmoid(logit); label = the ROI's label.
    """

    def __init__(self, config: PartA2FCHeadConfig | None = None) -> None:
        cfg = config or PartA2FCHeadConfig()
        super().__init__(cfg.num_classes, cfg.targets, cfg.loss)
        self.config = cfg
        self.extractor = RoiAwareExtractor(cfg.rpn_features, cfg.rpn_channels, cfg.part_features, cfg.pool_size,
                                           cfg.max_points_per_voxel, cfg.seg_score_threshold,
                                           cfg.detach_pooled_features)
        sb = _spconv_backend()
        half = cfg.num_features // 2
        self.conv_part = sb.SparseSequential(_subm_block(sb, 4, 64, "rcnn_subm1"),
                                             _subm_block(sb, 64, half, "rcnn_subm1_1"))
        self.conv_rpn = sb.SparseSequential(_subm_block(sb, cfg.rpn_channels, 64, "rcnn_subm2"),
                                            _subm_block(sb, 64, half, "rcnn_subm1_2"))
        g = cfg.pool_size
        self.heads = RefinementHeads(cfg.num_features * g * g * g, cfg.shared_fc, cfg.cls_fc, cfg.reg_fc,
                                     cfg.dropout, code_size=7)
        self.required_features = list(self.extractor.required_features)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """OpenPCDet's ``init_weights('xavier')``: Xavier-normal FC weights, zero biases, N(0, 0.001) for
        the last regression layer; spconv's own initialisation for the sparse convs."""
        for m in self.heads.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_normal_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.heads.reg.out.weight, mean=0.0, std=0.001)

    # ------------------------------------------------------------------------------------------
    def pool(self, rpn: PointFeatures, part: PointFeatures, rois: Tensor, roi_frame: Tensor,
             batch_size: int) -> tuple[Tensor, Tensor, Tensor]:
        """The extractor: RoI-aware pooling of R ROIs (R, 7): max-pooled RPN features (R, g, g, g, C),
        avg-pooled part features (R, g, g, g, 4), points per voxel (R, g, g, g)."""
        return self.extractor.pool(rpn, part, rois, roi_frame, batch_size)

    def encode(self, pooled_rpn: Tensor, pooled_part: Tensor, count: Tensor) -> Tensor:
        """Sparse convs over the non-empty voxels -> (R, num_features * g^3) (zero for empty voxels)."""
        cfg = self.config
        r, g = pooled_rpn.shape[0], cfg.pool_size
        dense = pooled_rpn.new_zeros((r, g, g, g, cfg.num_features))
        idx = (count > 0).nonzero()  # (M, 4) [roi, x, y, z]
        # BatchNorm needs two values per channel in training; a batch with fewer occupied voxels has
        # nothing for the convs to learn from, and its ROIs get zero features
        if idx.shape[0] >= (2 if self.training else 1):
            sb = _spconv_backend()
            sb.use_conv_algo_for(self, pooled_rpn.device)
            i, x, y, z = idx.unbind(1)
            shape = (g, g, g)
            x_rpn = self.conv_rpn(sb.sparse_tensor(pooled_rpn[i, x, y, z].contiguous(), idx, shape, r))
            x_part = self.conv_part(sb.sparse_tensor(pooled_part[i, x, y, z].contiguous(), idx, shape, r))
            if not (torch.equal(x_rpn.indices, x_part.indices) and torch.equal(x_rpn.indices.long(), idx)):
                raise RuntimeError("submanifold convolutions changed the voxel order")  # pragma: no cover
            dense = dense.index_put((i, x, y, z), torch.cat([x_rpn.features, x_part.features], dim=1))
        # channel-major flattening (c, x, y, z), as OpenPCDet's dense().view(R, -1)
        return dense.permute(0, 4, 1, 2, 3).reshape(r, -1)

    # -- RoiHead parts ---------------------------------------------------------------------------
    def encode_rois(self, extracted: tuple[Tensor, Tensor, Tensor], rois: Tensor, labels: Tensor) -> Tensor:
        return self.encode(*extracted)

    def run_heads(self, encoded: Tensor) -> tuple[Tensor, Tensor]:
        return self.heads(encoded)


# ----------------------------------------------------------------------------------------------
# OpenPCDet checkpoints
# ----------------------------------------------------------------------------------------------

_SPARSE_KEY = re.compile(r"^(conv_part|conv_rpn)\.[01]\.[01]\."
                         r"(weight|bias|running_mean|running_var|num_batches_tracked)$")


def parta2_head_from_openpcdet(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """A whole OpenPCDet Part-A² ``model_state`` (its ``roi_head.*`` keys; the others are the RPN's and are
    left out) -> ``PartA2FCHead`` state dict.

    ``conv_part.*`` / ``conv_rpn.*`` keep their names; 5-D sparse-conv weights in spconv 1.x layout
    ``(3, 3, 3, in, out)`` become ``(out, 3, 3, 3, in)``. The 1x1 ``Conv1d`` FC stacks (``shared_fc_layer``,
    ``cls_layers``, ``reg_layers``) become ``heads.shared`` / ``heads.cls`` / ``heads.reg`` ``Linear`` layers,
    mapped by the order of their conv and BatchNorm layers. Unknown ``roi_head`` keys are a ``ValueError``.
    """
    from .convert import _convert_fc

    try:
        from apro3d.voxel_backbones.spconv_backend import spconv1_to_spconv2
    except ImportError as exc:
        raise ImportError(f"{_EXTRA_HINT} ({exc})") from exc
    if not isinstance(state_dict, Mapping) or not all(isinstance(v, Tensor) for v in state_dict.values()):
        raise ValueError("state_dict: expected a mapping of parameter names to tensors (for an OpenPCDet "
                         "checkpoint file pass checkpoint['model_state'])")
    roi = {k[len("roi_head."):]: v for k, v in state_dict.items() if k.startswith("roi_head.")}
    if not roi:
        raise ValueError("state_dict: expected roi_head.* keys (a whole OpenPCDet Part-A² model_state), got none")
    out: dict[str, Tensor] = {}
    fc: dict[str, dict[str, Tensor]] = {"shared_fc_layer": {}, "cls_layers": {}, "reg_layers": {}}
    layouts = set()
    for key, v in roi.items():
        head = key.split(".", 1)[0]
        if head in fc:
            fc[head][key] = v
            continue
        if not _SPARSE_KEY.match(key):
            raise ValueError(f"state_dict: unknown Part-A² ROI-head key 'roi_head.{key}'")
        if v.ndim == 5:
            v2, v1 = tuple(v.shape[1:4]) == (3, 3, 3), tuple(v.shape[0:3]) == (3, 3, 3)
            if v1 == v2:
                raise ValueError(f"roi_head.{key}: cannot tell the spconv layout of shape {tuple(v.shape)}")
            layouts.add(2 if v2 else 1)
            if v1:
                v = spconv1_to_spconv2(v)
        out[key] = v
    if len(layouts) > 1:
        raise ValueError("state_dict: the roi_head sparse-conv weights mix spconv 1.x and 2.x layouts")
    _convert_fc("shared_fc_layer", "heads.shared", fc["shared_fc_layer"], out, has_out=False)
    _convert_fc("cls_layers", "heads.cls", fc["cls_layers"], out, has_out=True)
    _convert_fc("reg_layers", "heads.reg", fc["reg_layers"], out, has_out=True)
    return out
