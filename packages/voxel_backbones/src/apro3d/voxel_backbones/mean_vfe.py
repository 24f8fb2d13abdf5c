"""Mean voxel feature encoder: a voxel's feature is the mean of its points' features."""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["MeanVFE"]


class MeanVFE(nn.Module):
    """``(V, P, F)`` voxel points and ``(V,)`` counts -> ``(V, F)`` means (no parameters).

    Padded point slots must be zero (``Voxelizer`` guarantees it); they add nothing to the sum.
    """

    def __init__(self, num_point_features: int) -> None:
        super().__init__()
        self.num_point_features = num_point_features

    @property
    def output_channels(self) -> int:
        return self.num_point_features

    def forward(self, voxel_points: Tensor, num_points: Tensor) -> Tensor:
        if voxel_points.ndim != 3 or voxel_points.shape[2] != self.num_point_features:
            raise ValueError(f"voxel_points: expected shape (V, P, {self.num_point_features}), "
                             f"got {tuple(voxel_points.shape)}")
        if tuple(num_points.shape) != (voxel_points.shape[0],):
            raise ValueError(f"num_points: expected shape ({voxel_points.shape[0]},), got {tuple(num_points.shape)}")
        counts = num_points.clamp(min=1).to(voxel_points.dtype).unsqueeze(1)
        return voxel_points.sum(dim=1) / counts
