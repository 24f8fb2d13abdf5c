"""The residual variant of SECOND's sparse backbone, OpenPCDet's ``VoxelResBackBone8x`` (used for nuScenes)."""

from __future__ import annotations

from torch import Tensor, nn

from . import spconv_backend as sb
from ._sparse_blocks import SparseBasicBlock, conv_bn_relu, norm1d
from .voxel_backbone_8x import FEATURE_STRIDES, SparseBackboneOutput, run_8x_backbone

__all__ = ["VoxelResBackBone8x"]


class VoxelResBackBone8x(nn.Module):
    """Like ``VoxelBackBone8x`` but each stage is a strided conv followed by two residual blocks, and
    the last stage has 128 channels: maps 16 (stride 1), 32 (2), 64 (4), 128 (8); output 128 ch."""

    feature_strides = FEATURE_STRIDES

    def __init__(self, input_channels: int, grid_size: tuple[int, int, int]) -> None:
        super().__init__()
        nx, ny, nz = grid_size
        self.sparse_shape = (nz + 1, ny, nx)
        self.input_channels = input_channels
        self.conv_input = sb.SparseSequential(
            sb.subm_conv3d(input_channels, 16, 3, padding=1, bias=False, indice_key="subm1"),
            norm1d(16), nn.ReLU())
        self.conv1 = sb.SparseSequential(SparseBasicBlock(16, indice_key="res1"),
                                         SparseBasicBlock(16, indice_key="res1"))
        self.conv2 = sb.SparseSequential(
            conv_bn_relu(16, 32, 3, stride=2, padding=1, indice_key="spconv2", conv_type="spconv"),
            SparseBasicBlock(32, indice_key="res2"), SparseBasicBlock(32, indice_key="res2"))
        self.conv3 = sb.SparseSequential(
            conv_bn_relu(32, 64, 3, stride=2, padding=1, indice_key="spconv3", conv_type="spconv"),
            SparseBasicBlock(64, indice_key="res3"), SparseBasicBlock(64, indice_key="res3"))
        self.conv4 = sb.SparseSequential(
            conv_bn_relu(64, 128, 3, stride=2, padding=(0, 1, 1), indice_key="spconv4", conv_type="spconv"),
            SparseBasicBlock(128, indice_key="res4"), SparseBasicBlock(128, indice_key="res4"))
        self.conv_out = sb.SparseSequential(
            sb.sparse_conv3d(128, 128, (3, 1, 1), stride=(2, 1, 1), padding=0, bias=False,
                             indice_key="spconv_down2"),
            norm1d(128), nn.ReLU())
        self.feature_channels = {"x_conv1": 16, "x_conv2": 32, "x_conv3": 64, "x_conv4": 128}
        self.output_channels = 128

    def forward(self, voxel_features: Tensor, coords: Tensor, batch_size: int) -> SparseBackboneOutput:
        return run_8x_backbone(self, voxel_features, coords, batch_size)
