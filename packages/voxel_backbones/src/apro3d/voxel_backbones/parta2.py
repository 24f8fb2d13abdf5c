"""Part-A² (anchor-based, OpenPCDet's ``PartA2.yaml``) as a region proposal network.

voxels -> ``MeanVFE`` -> ``PartA2UNet``; its encoder output -> ``HeightCompression`` -> BEV backbone ->
anchor head -> proposals, exactly as SECOND; its decoder's stride-1 features -> the point head
(foreground + intra-object part locations, ``PointIntraPartOffsetHead``), whose losses join the RPN's.

``PartA2RPN`` fulfils the ``RPN`` protocol. Feature maps offered (``PointFeatures``, voxel centres in
metres): the encoder's ``x_conv1..x_conv4`` (16/32/64/64 ch, strides 1/2/4/8), the decoder's ``up_x4``,
``up_x3``, ``up_x2``, ``up_x1`` (64/64/32/16 ch, strides 8/4/2/1) and ``point_parts`` (4 ch, stride 1, at
``up_x1``'s points): the sigmoid part locations (3) and foreground score (1), which Part-A²'s own
refinement head (``roi_refiners.parta2_head``) average-pools.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from apro3d.box_ops.structures import Detections, GroundTruth, PointBatch, PointFeatures, RPNOutput, packed_points

from .anchor_head import AnchorHead, AnchorHeadConfig, HeadPredictions
from .base_bev_backbone import BaseBEVBackbone, BEVBackboneConfig
from .height_compression import HeightCompression
from .mean_vfe import MeanVFE
from .parta2_unet import DECODER_CHANNELS, DECODER_STRIDES, PartA2UNet, UNetOutput
from .point_features import sparse_to_point_features
from .point_intra_part_head import PointIntraPartHeadConfig, PointIntraPartOffsetHead
from .post_processing import DetectionPostProcessor, PostProcessConfig, PredictAlone
from .presets import KITTI_CLASSES, SYNTHETIC
from .proposal_layer import NMSConfig, ProposalConfig, ProposalLayer
from .second import AnchorRPNConfigProperties, SECONDConfig, bev_depth_of
from .voxel_backbone_8x import FEATURE_STRIDES
from .voxelizer import Voxelizer, VoxelizerConfig

__all__ = ["PartA2Config", "PartA2Forward", "PartA2RPN", "parta2_rpn_from_openpcdet", "PART_FEATURES",
           "PARTA2_KITTI", "PARTA2_SYNTHETIC"]

#: name of the map holding the point head's outputs [part_x, part_y, part_z, foreground score]
PART_FEATURES = "point_parts"

_ENCODER_CHANNELS = {"x_conv1": 16, "x_conv2": 32, "x_conv3": 64, "x_conv4": 64}


@dataclass(frozen=True)
class PartA2Config(AnchorRPNConfigProperties):
    """Everything that defines a Part-A² RPN (the SECOND fields, the 3D backbone fixed to the U-Net,
    plus the point head). Presets: ``PARTA2_KITTI``, ``PARTA2_SYNTHETIC`` below."""

    voxelizer: VoxelizerConfig
    head: AnchorHeadConfig
    num_point_features: int = 4
    bev: BEVBackboneConfig = field(default_factory=BEVBackboneConfig)
    proposals: ProposalConfig = field(default_factory=ProposalConfig)
    post_processing: PostProcessConfig = field(default_factory=PostProcessConfig)
    point_head: PointIntraPartHeadConfig = field(default_factory=PointIntraPartHeadConfig)

    def __post_init__(self) -> None:
        # the encoder, BEV and anchor head are SECOND's: the same checks (grid depth, strides) apply
        SECONDConfig(voxelizer=self.voxelizer, head=self.head, num_point_features=self.num_point_features,
                     bev=self.bev, proposals=self.proposals, post_processing=self.post_processing)


@dataclass(frozen=True)
class PartA2Forward:
    """One dense forward: the U-Net's maps, head predictions, decoded boxes (B, N, 7+), the point head's
    logits on ``up_x1``'s points (cls (N,), part (N, 3)) and those points."""

    sparse: UNetOutput
    predictions: HeadPredictions
    boxes: Tensor
    point_cls_logits: Tensor
    point_part_logits: Tensor
    points: PointFeatures


class PartA2RPN(PredictAlone, nn.Module):
    """Part-A² region proposal network (``RPN`` protocol).

    ``forward(points (N, 1 + F) [batch, x, y, z, feats...], batch_size, gt=None) -> RPNOutput``; with
    ``gt``, ``losses`` holds ``rpn_cls``, ``rpn_loc``, ``rpn_dir`` (anchor head) and ``point_cls``,
    ``point_part`` (point head). Submodule names are OpenPCDet's (``backbone_3d``, ``backbone_2d``,
    ``dense_head``, ``point_head``), so its ``model_state`` keys load unchanged
    (``parta2_rpn_from_openpcdet``).
    """

    def __init__(self, config: PartA2Config) -> None:
        super().__init__()
        self.config = config
        vc = config.voxelizer
        grid = vc.grid_size
        self.voxelizer = Voxelizer(vc, config.num_point_features)
        self.vfe = MeanVFE(config.num_point_features)
        self.backbone_3d = PartA2UNet(config.num_point_features, grid)
        self.map_to_bev = HeightCompression(self.backbone_3d.output_channels * bev_depth_of(grid[2]))
        self.backbone_2d = BaseBEVBackbone(self.map_to_bev.num_bev_features, config.bev)
        self.dense_head = AnchorHead(self.backbone_2d.output_channels, config.head, vc.point_cloud_range, grid)
        self.point_head = PointIntraPartOffsetHead(self.backbone_3d.num_point_features, config.point_head)
        self.proposal_layer = ProposalLayer(config.proposals)

    @property
    def feature_channels(self) -> dict[str, int]:
        return {**_ENCODER_CHANNELS, **DECODER_CHANNELS, PART_FEATURES: 4}

    @property
    def feature_strides(self) -> dict[str, int]:
        return {**FEATURE_STRIDES, **DECODER_STRIDES, PART_FEATURES: 1}

    def _to_points(self, x, stride: int) -> PointFeatures:
        vc = self.config.voxelizer
        return sparse_to_point_features(x, stride, vc.voxel_size, vc.point_cloud_range[:3])

    def run(self, points: Tensor | PointBatch, batch_size: int | None = None) -> PartA2Forward:
        """The dense forward shared by ``forward`` and ``predict``."""
        points, batch_size = packed_points(points, batch_size)
        voxels = self.voxelizer(points, batch_size)
        if voxels.coords.shape[0] == 0:
            raise ValueError("points: no point of the batch lies inside point_cloud_range "
                             f"{list(self.config.voxelizer.point_cloud_range)}")
        feats = self.vfe(voxels.points, voxels.num_points)
        sparse = self.backbone_3d(feats, voxels.coords, batch_size)
        bev = self.backbone_2d(self.map_to_bev(sparse.encoded))
        preds = self.dense_head(bev)
        pts = self._to_points(sparse.decoder["up_x1"], 1)
        cls, part = self.point_head(pts)
        return PartA2Forward(sparse=sparse, predictions=preds, boxes=self.dense_head.decode(preds),
                             point_cls_logits=cls, point_part_logits=part, points=pts)

    def point_features(self, out: PartA2Forward) -> dict[str, PointFeatures]:
        maps = {name: self._to_points(x, FEATURE_STRIDES[name]) for name, x in out.sparse.maps.items()}
        maps.update({name: self._to_points(x, DECODER_STRIDES[name]) for name, x in out.sparse.decoder.items()})
        p = out.points
        parts = torch.cat([torch.sigmoid(out.point_part_logits), torch.sigmoid(out.point_cls_logits)[:, None]], 1)
        maps[PART_FEATURES] = PointFeatures(xyz=p.xyz, features=parts, batch_index=p.batch_index, stride=1)
        return maps

    def losses(self, out: PartA2Forward, gt: GroundTruth, batch_size: int) -> dict[str, Tensor]:
        if gt.boxes.shape[0] != batch_size:
            raise ValueError(f"gt: expected {batch_size} frames like batch_size, got {gt.boxes.shape[0]}")
        losses = self.dense_head.loss(out.predictions, gt)
        targets = self.point_head.targets(out.points.xyz.detach(), out.points.batch_index, gt)
        losses.update(self.point_head.loss(out.point_cls_logits, out.point_part_logits, targets))
        return losses

    def forward(self, points: Tensor | PointBatch, batch_size: int | None = None,
                gt: GroundTruth | None = None) -> RPNOutput:
        points, batch_size = packed_points(points, batch_size)
        out = self.run(points, batch_size)
        losses = self.losses(out, gt, batch_size) if gt is not None else {}
        proposals = self.proposal_layer(out.boxes, out.predictions.cls_logits)
        return RPNOutput(proposals=proposals, features=self.point_features(out), losses=losses)

    def detections(self, out) -> list[Detections]:
        """A forward's dense boxes through ``config.post_processing`` (score threshold + NMS)."""
        return DetectionPostProcessor(self.config.post_processing)(out.boxes, out.predictions.cls_logits)

    def load_openpcdet(self, state_dict: Mapping[str, Tensor]) -> None:
        """Load an OpenPCDet Part-A² ``model_state`` (``roi_head.*`` ignored); strict, with every missing,
        unexpected or mis-shaped key listed in a ``ValueError``."""
        converted = parta2_rpn_from_openpcdet(state_dict)
        own = self.state_dict()
        missing = sorted(set(own) - set(converted))
        unexpected = sorted(set(converted) - set(own))
        shapes = {k: (tuple(converted[k].shape), tuple(own[k].shape)) for k in set(own) & set(converted)
                  if tuple(converted[k].shape) != tuple(own[k].shape)}
        if missing or unexpected or shapes:
            raise ValueError(f"state_dict does not fit this model: missing {missing}, unexpected {unexpected}, "
                             f"shape (checkpoint, model) mismatches {shapes}")
        with torch.no_grad():
            self.load_state_dict(converted, strict=True)


_UNET_MODULES = ("conv_input|conv1|conv2|conv3|conv4|conv_out|conv5|conv_up_t[1-4]|conv_up_m[1-4]|inv_conv[2-4]")
_KNOWN = [
    re.compile(rf"^backbone_3d\.({_UNET_MODULES})\.[0-9A-Za-z_.]+$"),
    re.compile(r"^backbone_2d\.(blocks|deblocks)\.\d+\.\d+\."
               r"(weight|bias|running_mean|running_var|num_batches_tracked)$"),
    re.compile(r"^dense_head\.(conv_cls|conv_box|conv_dir_cls)\.(weight|bias)$"),
    re.compile(r"^point_head\.(cls_layers|part_reg_layers)\.0\.(weight|bias)$"),
]


def parta2_rpn_from_openpcdet(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """A whole OpenPCDet Part-A² ``model_state`` -> ``PartA2RPN`` state dict (spconv 2.x layout).

    Keys map one to one (the module names are OpenPCDet's); ``roi_head.*`` is left out (it belongs to
    ``roi_refiners.parta2_head.parta2_head_from_openpcdet``); any other key the RPN does not have is a
    ``ValueError``. Sparse-conv weights in spconv 1.x layout ``(k0, k1, k2, in, out)`` are transposed to
    ``(out, k0, k1, k2, in)`` (the layout is detected as for SECOND, ``convert.detect_spconv_layout``).
    """
    from .convert import detect_spconv_layout
    from .spconv_backend import spconv1_to_spconv2

    if not isinstance(state_dict, Mapping) or not all(isinstance(v, Tensor) for v in state_dict.values()):
        raise ValueError("state_dict: expected a mapping of parameter names to tensors (for an OpenPCDet "
                         "checkpoint file pass checkpoint['model_state'])")
    kept = {k: v for k, v in state_dict.items() if not k.startswith("roi_head.")}
    unknown = sorted(k for k in kept if not any(p.match(k) for p in _KNOWN))
    if unknown:
        raise ValueError(f"state_dict: {len(unknown)} keys that the Part-A² RPN does not have: {unknown[:20]}"
                         f"{' ...' if len(unknown) > 20 else ''}")
    layout = detect_spconv_layout(kept)
    return {k: (spconv1_to_spconv2(v) if layout == 1 and k.startswith("backbone_3d.") and v.ndim == 5 else v)
            for k, v in kept.items()}


# PartA2.yaml places every class's anchors at bottom height -1.78 (SECOND's configs: -0.6 for Ped / Cyc)
_PARTA2_CLASSES = tuple(dataclasses.replace(c, bottom_height=-1.78) for c in KITTI_CLASSES)

#: OpenPCDet's PartA2.yaml (KITTI, 3 classes); final NMS at IoU 0.1 (SECOND: 0.01)
PARTA2_KITTI = PartA2Config(
    voxelizer=VoxelizerConfig(point_cloud_range=(0.0, -40.0, -3.0, 70.4, 40.0, 1.0), voxel_size=(0.05, 0.05, 0.1),
                              max_points_per_voxel=5, max_voxels_train=16000, max_voxels_test=40000),
    head=AnchorHeadConfig(classes=_PARTA2_CLASSES),
    post_processing=PostProcessConfig(score_threshold=0.1, nms=NMSConfig(4096, 500, 0.1)),
)

#: the synthetic world's grid (as ``presets.SYNTHETIC``) with Part-A²'s head settings
PARTA2_SYNTHETIC = dataclasses.replace(PARTA2_KITTI, voxelizer=SYNTHETIC.voxelizer)
