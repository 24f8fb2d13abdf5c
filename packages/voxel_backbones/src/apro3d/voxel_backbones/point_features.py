"""Sparse feature maps read as point sets (the RPN -> refiner contract's ``PointFeatures``)."""

from __future__ import annotations

import torch
from torch import Tensor

from apro3d.box_ops.structures import PointFeatures

__all__ = ["voxel_centres", "sparse_to_point_features"]


def voxel_centres(indices: Tensor, stride: int, voxel_size, range_min) -> Tensor:
    """``indices`` (N, 4) ``[batch, z, y, x]`` of a map ``stride`` times coarser than the voxel grid ->
    (N, 3) float32 centres ``((x, y, z) + 0.5) * voxel_size * stride + range_min`` in metres."""
    if indices.ndim != 2 or indices.shape[1] != 4:
        raise ValueError(f"indices: expected shape (N, 4) [batch, z, y, x], got {tuple(indices.shape)}")
    xyz_index = indices[:, [3, 2, 1]].to(torch.float32)
    size = torch.tensor([float(v) for v in voxel_size], dtype=torch.float32, device=indices.device)
    lo = torch.tensor([float(v) for v in range_min], dtype=torch.float32, device=indices.device)
    return (xyz_index + 0.5) * size * stride + lo


def sparse_to_point_features(x, stride: int, voxel_size, range_min) -> PointFeatures:
    """A ``spconv.SparseConvTensor`` -> ``PointFeatures`` (features keep their autograd graph)."""
    return PointFeatures(xyz=voxel_centres(x.indices, stride, voxel_size, range_min), features=x.features,
                         batch_index=x.indices[:, 0].long(), stride=int(stride))
