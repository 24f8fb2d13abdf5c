"""SECOND as a region proposal network: voxels -> sparse 3D backbone -> BEV -> anchor head -> proposals.

``SECONDRPN`` fulfils the ``RPN`` protocol of ``apro3d.box_ops.structures``: besides its proposals it
exposes the sparse backbone's four maps ``x_conv1`` ... ``x_conv4`` as ``PointFeatures`` in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction

from torch import Tensor, nn

from apro3d.box_ops.structures import Detections, GroundTruth, PointBatch, PointFeatures, RPNOutput, packed_points

from .anchor_head import AnchorHead, AnchorHeadConfig, HeadPredictions
from .base_bev_backbone import BaseBEVBackbone, BEVBackboneConfig
from .height_compression import HeightCompression
from .mean_vfe import MeanVFE
from .point_features import sparse_to_point_features
from .post_processing import DetectionPostProcessor, PostProcessConfig, PredictAlone
from .proposal_layer import ProposalConfig, ProposalLayer
from .voxel_backbone_8x import SparseBackboneOutput, VoxelBackBone8x
from .voxel_res_backbone_8x import VoxelResBackBone8x
from .voxelizer import Voxelizer, VoxelizerConfig

__all__ = ["BACKBONES_3D", "SECONDConfig", "SECONDForward", "SECONDRPN", "bev_depth_of"]

#: name -> class of the sparse 3D backbones (an explicit table, no registry)
BACKBONES_3D = {"VoxelBackBone8x": VoxelBackBone8x, "VoxelResBackBone8x": VoxelResBackBone8x}


def bev_depth_of(nz: int) -> int:
    """z slices left after an 8x backbone on ``nz`` voxels (sparse depth ``nz + 1``; 40 -> 2)."""
    d = nz + 1
    d = (d - 1) // 2 + 1  # conv2: k3 s2 p1
    d = (d - 1) // 2 + 1  # conv3: k3 s2 p1
    d = (d - 3) // 2 + 1  # conv4: k3 s2 p0 in z
    d = (d - 3) // 2 + 1  # conv_out: k3 s2 p0 in z
    return d


class AnchorRPNConfigProperties:
    """The RPN-protocol properties of a config with an anchor ``head`` and a ``voxelizer`` (SECOND's,
    Part-A²'s)."""

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.head.class_names

    @property
    def point_cloud_range(self) -> tuple[float, ...]:
        return tuple(self.voxelizer.point_cloud_range)

    @property
    def box_size(self) -> int:
        return self.head.box_size


@dataclass(frozen=True)
class SECONDConfig(AnchorRPNConfigProperties):
    """Everything that defines a SECOND model. Presets: ``apro3d.voxel_backbones.presets``."""

    voxelizer: VoxelizerConfig
    head: AnchorHeadConfig
    num_point_features: int = 4
    backbone_3d: str = "VoxelBackBone8x"
    bev: BEVBackboneConfig = field(default_factory=BEVBackboneConfig)
    proposals: ProposalConfig = field(default_factory=ProposalConfig)
    post_processing: PostProcessConfig = field(default_factory=PostProcessConfig)

    def __post_init__(self) -> None:
        if self.backbone_3d not in BACKBONES_3D:
            raise ValueError(f"backbone_3d: expected one of {sorted(BACKBONES_3D)}, got {self.backbone_3d!r}")
        if not isinstance(self.num_point_features, int) or self.num_point_features < 3:
            raise ValueError(f"num_point_features: expected an int >= 3, got {self.num_point_features!r}")
        nx, ny, nz = self.voxelizer.grid_size
        if bev_depth_of(nz) < 1:
            raise ValueError(f"voxelizer: expected at least 16 voxels along z for an 8x backbone, got {nz}")
        stride = 8 * self.bev.cumulative_strides[-1]
        if nx % stride or ny % stride:
            raise ValueError(f"voxelizer: expected nx, ny divisible by {stride} (the 8x backbone x BEV strides), "
                             f"got {nx} x {ny}")
        expected = Fraction(8) / self.bev.output_scale
        if self.head.feature_map_stride != expected:
            raise ValueError(f"head.feature_map_stride: an 8x backbone with a BEV output scale of "
                             f"{self.bev.output_scale} gives stride {expected}, got {self.head.feature_map_stride}")


@dataclass(frozen=True)
class SECONDForward:
    """Everything one forward computes: sparse maps, dense head predictions, decoded boxes (B, N, 7+)."""

    sparse: SparseBackboneOutput
    predictions: HeadPredictions
    boxes: Tensor


class SECONDRPN(PredictAlone, nn.Module):
    """SECOND region proposal network (``RPN`` protocol).

    ``forward(points (N, 1 + F) [batch, x, y, z, feats...], batch_size, gt=None) -> RPNOutput``.
    With ``gt``, ``losses`` holds ``rpn_cls``, ``rpn_loc``, ``rpn_dir``; proposals follow
    ``config.proposals.train`` in training mode and ``.test`` in eval mode.
    Submodule names (``backbone_3d``, ``backbone_2d``, ``dense_head``) are OpenPCDet's, so its
    state-dict keys load unchanged (``apro3d.voxel_backbones.convert``).
    """

    def __init__(self, config: SECONDConfig) -> None:
        super().__init__()
        self.config = config
        vc = config.voxelizer
        grid = vc.grid_size
        self.voxelizer = Voxelizer(vc, config.num_point_features)
        self.vfe = MeanVFE(config.num_point_features)
        self.backbone_3d = BACKBONES_3D[config.backbone_3d](config.num_point_features, grid)
        self.map_to_bev = HeightCompression(self.backbone_3d.output_channels * bev_depth_of(grid[2]))
        self.backbone_2d = BaseBEVBackbone(self.map_to_bev.num_bev_features, config.bev)
        self.dense_head = AnchorHead(self.backbone_2d.output_channels, config.head, vc.point_cloud_range, grid)
        self.proposal_layer = ProposalLayer(config.proposals)

    @property
    def feature_channels(self) -> dict[str, int]:
        return dict(self.backbone_3d.feature_channels)

    @property
    def feature_strides(self) -> dict[str, int]:
        return dict(self.backbone_3d.feature_strides)

    def run(self, points: Tensor | PointBatch, batch_size: int | None = None) -> SECONDForward:
        """The dense forward shared by the RPN and the single-stage detector."""
        points, batch_size = packed_points(points, batch_size)
        voxels = self.voxelizer(points, batch_size)
        if voxels.coords.shape[0] == 0:
            raise ValueError("points: no point of the batch lies inside point_cloud_range "
                             f"{list(self.config.voxelizer.point_cloud_range)}")
        feats = self.vfe(voxels.points, voxels.num_points)
        sparse = self.backbone_3d(feats, voxels.coords, batch_size)
        bev = self.backbone_2d(self.map_to_bev(sparse.encoded))
        preds = self.dense_head(bev)
        return SECONDForward(sparse=sparse, predictions=preds, boxes=self.dense_head.decode(preds))

    def point_features(self, sparse: SparseBackboneOutput) -> dict[str, PointFeatures]:
        vc = self.config.voxelizer
        strides = self.backbone_3d.feature_strides
        return {name: sparse_to_point_features(x, strides[name], vc.voxel_size, vc.point_cloud_range[:3])
                for name, x in sparse.maps.items()}

    def losses(self, out: SECONDForward, gt: GroundTruth, batch_size: int) -> dict[str, Tensor]:
        if gt.boxes.shape[0] != batch_size:
            raise ValueError(f"gt: expected {batch_size} frames like batch_size, got {gt.boxes.shape[0]}")
        return self.dense_head.loss(out.predictions, gt)

    def forward(self, points: Tensor | PointBatch, batch_size: int | None = None,
                gt: GroundTruth | None = None) -> RPNOutput:
        points, batch_size = packed_points(points, batch_size)
        out = self.run(points, batch_size)
        losses = self.losses(out, gt, batch_size) if gt is not None else {}
        proposals = self.proposal_layer(out.boxes, out.predictions.cls_logits)
        return RPNOutput(proposals=proposals, features=self.point_features(out.sparse), losses=losses)

    def detections(self, out) -> list[Detections]:
        """A forward's dense boxes through ``config.post_processing`` (score threshold + NMS)."""
        return DetectionPostProcessor(self.config.post_processing)(out.boxes, out.predictions.cls_logits)

    def load_openpcdet(self, state_dict, *, skip_prefixes: tuple[str, ...] = ()) -> None:
        """Load an OpenPCDet / APRO3D-Net state dict (see ``convert.from_openpcdet``); strict."""
        from .convert import load_converted

        load_converted(self, state_dict, skip_prefixes=skip_prefixes)
