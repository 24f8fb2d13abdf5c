"""SECOND's sparse 3D backbone, OpenPCDet's ``VoxelBackBone8x`` layer for layer."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from . import spconv_backend as sb
from ._sparse_blocks import conv_bn_relu, norm1d

__all__ = ["SparseBackboneOutput", "VoxelBackBone8x", "FEATURE_STRIDES"]

#: down-sampling of each map relative to the voxel grid
FEATURE_STRIDES = {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}


@dataclass(frozen=True)
class SparseBackboneOutput:
    """``maps``: name -> ``spconv.SparseConvTensor`` (indices ``[batch, z, y, x]``); ``encoded``: the
    z-down-sampled output (``conv_out``) that ``HeightCompression`` flattens to BEV."""

    maps: dict
    encoded: object


class VoxelBackBone8x(nn.Module):
    """Submanifold/strided sparse conv stack: 16 ch (stride 1), 32 (2), 64 (4), 64 (8), then 128 ch with
    z-stride 2.

    ``grid_size``: ``(nx, ny, nz)`` of the voxel grid. The sparse shape is ``(nz + 1, ny, nx)``, as in
    OpenPCDet, so that 40 z-voxels end as 2 BEV slices (2 x 128 = 256 BEV channels).
    """

    feature_strides = FEATURE_STRIDES

    def __init__(self, input_channels: int, grid_size: tuple[int, int, int]) -> None:
        super().__init__()
        nx, ny, nz = grid_size
        self.sparse_shape = (nz + 1, ny, nx)
        self.input_channels = input_channels
        self.conv_input = sb.SparseSequential(
            sb.subm_conv3d(input_channels, 16, 3, padding=1, bias=False, indice_key="subm1"),
            norm1d(16), nn.ReLU())
        self.conv1 = sb.SparseSequential(conv_bn_relu(16, 16, 3, padding=1, indice_key="subm1"))
        self.conv2 = sb.SparseSequential(
            conv_bn_relu(16, 32, 3, stride=2, padding=1, indice_key="spconv2", conv_type="spconv"),
            conv_bn_relu(32, 32, 3, padding=1, indice_key="subm2"),
            conv_bn_relu(32, 32, 3, padding=1, indice_key="subm2"))
        self.conv3 = sb.SparseSequential(
            conv_bn_relu(32, 64, 3, stride=2, padding=1, indice_key="spconv3", conv_type="spconv"),
            conv_bn_relu(64, 64, 3, padding=1, indice_key="subm3"),
            conv_bn_relu(64, 64, 3, padding=1, indice_key="subm3"))
        self.conv4 = sb.SparseSequential(
            conv_bn_relu(64, 64, 3, stride=2, padding=(0, 1, 1), indice_key="spconv4", conv_type="spconv"),
            conv_bn_relu(64, 64, 3, padding=1, indice_key="subm4"),
            conv_bn_relu(64, 64, 3, padding=1, indice_key="subm4"))
        self.conv_out = sb.SparseSequential(
            sb.sparse_conv3d(64, 128, (3, 1, 1), stride=(2, 1, 1), padding=0, bias=False,
                             indice_key="spconv_down2"),
            norm1d(128), nn.ReLU())
        self.feature_channels = {"x_conv1": 16, "x_conv2": 32, "x_conv3": 64, "x_conv4": 64}
        self.output_channels = 128

    def forward(self, voxel_features: Tensor, coords: Tensor, batch_size: int) -> SparseBackboneOutput:
        return run_8x_backbone(self, voxel_features, coords, batch_size)


def run_8x_backbone(net: nn.Module, voxel_features: Tensor, coords: Tensor, batch_size: int) -> SparseBackboneOutput:
    """The forward shared by the plain and residual 8x backbones."""
    if voxel_features.ndim != 2 or voxel_features.shape[1] != net.input_channels:
        raise ValueError(f"voxel_features: expected shape (V, {net.input_channels}), "
                         f"got {tuple(voxel_features.shape)}")
    if coords.ndim != 2 or coords.shape != (voxel_features.shape[0], 4):
        raise ValueError(f"coords: expected shape ({voxel_features.shape[0]}, 4) [batch, z, y, x], "
                         f"got {tuple(coords.shape)}")
    sb.use_conv_algo_for(net, voxel_features.device)
    x = sb.sparse_tensor(voxel_features, coords, net.sparse_shape, batch_size)
    x = net.conv_input(x)
    x1 = net.conv1(x)
    x2 = net.conv2(x1)
    x3 = net.conv3(x2)
    x4 = net.conv4(x3)
    out = net.conv_out(x4)
    return SparseBackboneOutput(maps={"x_conv1": x1, "x_conv2": x2, "x_conv3": x3, "x_conv4": x4}, encoded=out)
