"""Batched voxelisation of a flat point batch (spconv's ``PointToVoxel`` per frame)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["VoxelizerConfig", "VoxelBatch", "Voxelizer", "grid_size_of"]


def grid_size_of(point_cloud_range, voxel_size) -> tuple[int, int, int]:
    """Voxel counts ``(nx, ny, nz)`` of a range; ``ValueError`` unless the range is a whole number of voxels."""
    out = []
    for axis, (lo, hi, v) in enumerate(zip(point_cloud_range[:3], point_cloud_range[3:], voxel_size,
                                           strict=True)):
        n = (hi - lo) / v
        if abs(n - round(n)) > 1e-4 or round(n) < 1:
            raise ValueError(f"point_cloud_range/voxel_size: expected a whole positive number of voxels "
                             f"along axis {'xyz'[axis]}, got ({hi} - {lo}) / {v} = {n}")
        out.append(int(round(n)))
    return tuple(out)  # type: ignore[return-value]


@dataclass(frozen=True)
class VoxelizerConfig:
    """Where and how finely points are voxelised.

    ``point_cloud_range``: ``[x_min, y_min, z_min, x_max, y_max, z_max]`` metres; points outside it
    (upper bounds exclusive) are outside the grid by definition. Per frame at most
    ``max_voxels_train`` / ``max_voxels_test`` voxels and ``max_points_per_voxel`` points per voxel
    are kept, first come first served (shuffle points upstream in training, as OpenPCDet does);
    ``VoxelBatch.dropped_points`` counts the in-range points that those caps left out.
    """

    point_cloud_range: tuple[float, float, float, float, float, float]
    voxel_size: tuple[float, float, float]
    max_points_per_voxel: int = 5
    max_voxels_train: int = 16000
    max_voxels_test: int = 40000

    def __post_init__(self) -> None:
        r, v = tuple(self.point_cloud_range), tuple(self.voxel_size)
        if len(r) != 6 or not all(math.isfinite(x) for x in r) or not all(r[i] < r[i + 3] for i in range(3)):
            raise ValueError(f"point_cloud_range: expected 6 finite numbers [x_min, y_min, z_min, x_max, "
                             f"y_max, z_max] with min < max, got {self.point_cloud_range!r}")
        if len(v) != 3 or not all(math.isfinite(x) and x > 0 for x in v):
            raise ValueError(f"voxel_size: expected 3 positive numbers, got {self.voxel_size!r}")
        for name in ("max_points_per_voxel", "max_voxels_train", "max_voxels_test"):
            val = getattr(self, name)
            if not isinstance(val, int) or val < 1:
                raise ValueError(f"{name}: expected a positive int, got {val!r}")
        grid_size_of(r, v)

    @property
    def grid_size(self) -> tuple[int, int, int]:
        """``(nx, ny, nz)``."""
        return grid_size_of(self.point_cloud_range, self.voxel_size)


@dataclass(frozen=True)
class VoxelBatch:
    """Voxels of a batch. ``V`` voxels, ``P`` = max points per voxel, ``F`` point features (x, y, z, ...).

    ``points``: (V, P, F) float, zero rows past ``num_points``; ``num_points``: (V,) int64 >= 1;
    ``coords``: (V, 4) int32 ``[batch, z, y, x]`` voxel indices; ``dropped_points``: (B,) int64.
    """

    points: Tensor
    num_points: Tensor
    coords: Tensor
    batch_size: int
    dropped_points: Tensor


class Voxelizer(nn.Module):
    """Turns ``(N, 1 + F)`` points ``[batch, x, y, z, features...]`` into a ``VoxelBatch``.

    The train or test voxel cap follows ``self.training``.
    """

    def __init__(self, config: VoxelizerConfig, num_point_features: int) -> None:
        super().__init__()
        if not isinstance(num_point_features, int) or num_point_features < 3:
            raise ValueError(f"num_point_features: expected an int >= 3 (x, y, z, ...), got {num_point_features!r}")
        self.config = config
        self.num_point_features = num_point_features
        self._generators: dict[tuple[str, int], object] = {}

    def _generator(self, device: torch.device, max_voxels: int):
        key = (str(device), max_voxels)
        gen = self._generators.get(key)
        if gen is None:
            from . import spconv_backend

            spconv_backend.spconv_module()
            from spconv.pytorch.utils import PointToVoxel

            c = self.config
            gen = PointToVoxel(vsize_xyz=list(c.voxel_size), coors_range_xyz=list(c.point_cloud_range),
                               num_point_features=self.num_point_features, max_num_voxels=max_voxels,
                               max_num_points_per_voxel=c.max_points_per_voxel, device=device)
            self._generators[key] = gen
        return gen

    def forward(self, points: Tensor, batch_size: int) -> VoxelBatch:
        check_points(points, batch_size, self.num_point_features)
        c = self.config
        max_voxels = c.max_voxels_train if self.training else c.max_voxels_test
        gen = self._generator(points.device, max_voxels)
        lo = torch.tensor(c.point_cloud_range[:3], device=points.device, dtype=points.dtype)
        hi = torch.tensor(c.point_cloud_range[3:], device=points.device, dtype=points.dtype)
        frame = points[:, 0].long()
        all_vox, all_num, all_coords, dropped = [], [], [], []
        pts = points[:, 1:].float()
        for b in range(batch_size):
            cur = pts[frame == b].contiguous()
            vox, coords, num = gen(cur)
            in_range = ((cur[:, :3] >= lo) & (cur[:, :3] < hi)).all(dim=1)
            dropped.append(int(in_range.sum()) - int(num.sum()))
            all_vox.append(vox.clone())
            all_num.append(num.long())
            all_coords.append(torch.cat([coords.new_full((coords.shape[0], 1), b), coords], dim=1))
        return VoxelBatch(points=torch.cat(all_vox), num_points=torch.cat(all_num),
                          coords=torch.cat(all_coords).int(), batch_size=batch_size,
                          dropped_points=torch.tensor(dropped, dtype=torch.int64, device=points.device))


def check_points(points: Tensor, batch_size: int, num_point_features: int) -> None:
    """``ValueError`` unless ``points`` is a finite float (N, 1 + F) tensor with frame ids in [0, batch_size)."""
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size: expected a positive int, got {batch_size!r}")
    want = 1 + num_point_features
    if not isinstance(points, Tensor):
        raise ValueError(f"points: expected a float torch tensor of shape (N, {want}), got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] != want or not points.is_floating_point():
        raise ValueError(f"points: expected a float tensor of shape (N, {want}) [batch, x, y, z, features...], "
                         f"got shape {tuple(points.shape)} dtype {points.dtype}")
    if points.shape[0] and not bool(torch.isfinite(points).all()):
        raise ValueError("points: expected finite values, got NaN or inf")
    if points.shape[0]:
        frame = points[:, 0]
        if bool((frame != frame.round()).any()) or float(frame.min()) < 0 or float(frame.max()) >= batch_size:
            raise ValueError(f"points[:, 0]: expected integer frame indices in [0, {batch_size}), got values in "
                             f"[{float(frame.min())}, {float(frame.max())}]")
