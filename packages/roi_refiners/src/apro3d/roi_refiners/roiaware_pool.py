"""RoI-aware point cloud pooling (Part-A², Shi et al. 2020): point features into a voxel grid per ROI.

Each ROI (an oriented box) is divided into ``gx x gy x gz`` equal voxels along its own axes (x along the
heading). A point of the ROI's frame lies in the ROI when ``|z - cz| <= dz / 2`` and, in the ROI's frame,
``|x| < dx / 2 + 1e-5`` and ``|y| < dy / 2 + 1e-5`` (OpenPCDet's test); its voxel index is
``floor((local + size / 2) / (size / g))``, clamped to the grid. A voxel keeps its first
``max_points_per_voxel`` points in point order (OpenPCDet's buffer of 128 slots holds 127 points, one
slot being the counter; here the number given is the number kept). Then, per voxel and channel:

* ``max``: the largest feature of the voxel's points (0 for an empty voxel); the gradient goes to the
  point that gave it (the first one on ties);
* ``avg``: the mean of the voxel's points' features (0 for an empty voxel); the gradient is spread
  evenly over those points.

Output ``(R, gx, gy, gz, C)``. The assignment (which point lands in which voxel) is computed once by a
numba kernel (``_roiaware_pool_cpu`` / ``_roiaware_pool_cuda``) and shared by both poolings; backward
passes are torch scatter operations on the same assignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["RoiVoxelAssignment", "assign_roi_voxels", "roiaware_max_pool", "roiaware_avg_pool", "roiaware_pool3d"]


@dataclass(frozen=True)
class RoiVoxelAssignment:
    """Which points each ROI voxel pools. ``E`` entries grouped by ROI (``roi_start`` (R + 1,) offsets),
    in point order within a ROI: ``point`` (E,) int64 index into the points, ``voxel`` (E,) int64 flat
    index ``r * G + (i * gy + j) * gz + k`` (``G = gx * gy * gz``); ``count`` (R, gx, gy, gz) int64 points
    per voxel; ``num_points``: N, the number of points indexed."""

    point: Tensor
    voxel: Tensor
    roi_start: Tensor
    count: Tensor
    out_size: tuple[int, int, int]
    num_points: int

    @property
    def num_rois(self) -> int:
        return int(self.count.shape[0])

    @property
    def voxels_per_roi(self) -> int:
        gx, gy, gz = self.out_size
        return gx * gy * gz


def _out_size(out_size) -> tuple[int, int, int]:
    size = (out_size,) * 3 if isinstance(out_size, int) else tuple(out_size)
    if len(size) != 3 or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in size):
        raise ValueError(f"out_size: expected a positive int or 3 positive ints, got {out_size!r}")
    return size  # type: ignore[return-value]


def assign_roi_voxels(xyz: Tensor, batch_index: Tensor, rois: Tensor, roi_frame: Tensor, batch_size: int,
                      out_size, max_points_per_voxel: int) -> RoiVoxelAssignment:
    """The voxel of every (ROI, point of the ROI's frame) pair, capped per voxel.

    xyz: (N, 3) float; batch_index: (N,) int64 frame of each point; rois: (R, 7+) float LiDAR boxes;
    roi_frame: (R,) int64; out_size: g or (gx, gy, gz); max_points_per_voxel >= 1.
    """
    size = _out_size(out_size)
    if not isinstance(max_points_per_voxel, int) or max_points_per_voxel < 1:
        raise ValueError(f"max_points_per_voxel: expected a positive int, got {max_points_per_voxel!r}")
    if not isinstance(xyz, Tensor) or xyz.ndim != 2 or xyz.shape[1] != 3 or not xyz.is_floating_point():
        raise ValueError(f"xyz: expected a float (N, 3) tensor, got "
                         f"{tuple(xyz.shape) if isinstance(xyz, Tensor) else type(xyz).__name__}")
    n = xyz.shape[0]
    if tuple(batch_index.shape) != (n,) or batch_index.dtype != torch.int64:
        raise ValueError(f"batch_index: expected an int64 ({n},) tensor, got shape {tuple(batch_index.shape)} "
                         f"dtype {batch_index.dtype}")
    if not isinstance(rois, Tensor) or rois.ndim != 2 or rois.shape[1] < 7 or not rois.is_floating_point():
        raise ValueError(f"rois: expected a float (R, >=7) tensor, got "
                         f"{tuple(rois.shape) if isinstance(rois, Tensor) else type(rois).__name__}")
    r = rois.shape[0]
    if tuple(roi_frame.shape) != (r,) or roi_frame.dtype != torch.int64:
        raise ValueError(f"roi_frame: expected an int64 ({r},) tensor, got shape {tuple(roi_frame.shape)} "
                         f"dtype {roi_frame.dtype}")
    dev = xyz.device
    for name, t in (("batch_index", batch_index), ("rois", rois), ("roi_frame", roi_frame)):
        if t.device != dev:
            raise ValueError(f"{name}: expected device {dev} like xyz, got {t.device}")
    for name, t in (("batch_index", batch_index), ("roi_frame", roi_frame)):
        if t.numel() and (int(t.min()) < 0 or int(t.max()) >= batch_size):
            raise ValueError(f"{name}: expected frame indices in [0, {batch_size}), got range "
                             f"[{int(t.min())}, {int(t.max())}]")
    if r and not bool(torch.isfinite(rois[:, :7]).all()):
        raise ValueError("rois: expected finite values, got NaN or inf")
    gx, gy, gz = size
    g = gx * gy * gz
    order = torch.argsort(batch_index, stable=True)
    counts = torch.bincount(batch_index, minlength=batch_size)
    frame_start = torch.zeros(batch_size + 1, dtype=torch.int64, device=dev)
    frame_start[1:] = torch.cumsum(counts, 0)
    xyz_s = xyz.detach()[order].contiguous()
    boxes = rois[:, :7].detach().contiguous()
    frames = roi_frame.contiguous()
    count = torch.zeros((r, g), dtype=torch.int64, device=dev)
    total = torch.zeros((r,), dtype=torch.int64, device=dev)
    if dev.type == "cpu":
        from ._roiaware_pool_cpu import count_cpu, fill_cpu

        count_cpu(xyz_s.numpy(), frame_start.numpy(), boxes.numpy(), frames.numpy(), gx, gy, gz,
                  max_points_per_voxel, count.numpy(), total.numpy())
    elif dev.type == "cuda":
        from apro3d.box_ops.cuda_launch import launch_torch

        from ._roiaware_pool_cuda import launch_codes, launch_count, launch_fill

        width = int(counts.max()) if counts.numel() else 0
        codes = torch.empty((r, width), dtype=torch.int64, device=dev)
        launch_torch(launch_codes, xyz_s, frame_start, boxes, frames, gx, gy, gz, codes)
        launch_torch(launch_count, frame_start, frames, codes, max_points_per_voxel, count, total)
    else:
        raise ValueError(f"xyz: expected a CPU or CUDA tensor, got device {dev}")
    roi_start = torch.zeros(r + 1, dtype=torch.int64, device=dev)
    roi_start[1:] = torch.cumsum(total, 0)
    e = int(roi_start[-1]) if r else 0
    point = torch.empty((e,), dtype=torch.int64, device=dev)
    voxel = torch.empty((e,), dtype=torch.int64, device=dev)
    fill = torch.zeros((r, g), dtype=torch.int64, device=dev)
    if dev.type == "cpu":
        fill_cpu(xyz_s.numpy(), frame_start.numpy(), boxes.numpy(), frames.numpy(), gx, gy, gz,
                 max_points_per_voxel, roi_start.numpy(), fill.numpy(), point.numpy(), voxel.numpy())
    else:
        launch_torch(launch_fill, frame_start, frames, codes, max_points_per_voxel, roi_start, g, fill, point,
                     voxel)
    return RoiVoxelAssignment(point=order[point], voxel=voxel, roi_start=roi_start,
                              count=count.view(r, gx, gy, gz), out_size=size, num_points=n)


def _check_features(features: Tensor, a: RoiVoxelAssignment) -> None:
    if not isinstance(features, Tensor) or features.ndim != 2 or features.shape[0] != a.num_points \
            or not features.is_floating_point():
        got = f"shape {tuple(features.shape)} dtype {features.dtype}" if isinstance(features, Tensor) \
            else type(features).__name__
        raise ValueError(f"features: expected a float ({a.num_points}, C) tensor like the assigned points, got {got}")
    if features.device != a.point.device:
        raise ValueError(f"features: expected device {a.point.device} like the assignment, got {features.device}")
    if features.device.type == "cuda" and features.shape[1] > 1024:
        raise ValueError(f"features: at most 1024 channels on CUDA (one thread per channel), got {features.shape[1]}")


class _MaxPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features, roi_start, point, voxel, rg: int):
        f = features.detach().contiguous()
        c = f.shape[1]
        pooled = f.new_zeros((rg, c))
        argmax = torch.full((rg, c), -1, dtype=torch.int64, device=f.device)
        if f.device.type == "cpu":
            from ._roiaware_pool_cpu import max_pool_cpu

            max_pool_cpu(f.numpy(), roi_start.numpy(), point.numpy(), voxel.numpy(), pooled.numpy(), argmax.numpy())
        else:
            from apro3d.box_ops.cuda_launch import launch_torch

            from ._roiaware_pool_cuda import launch_max

            launch_torch(launch_max, f, roi_start, point, voxel, pooled, argmax)
        ctx.save_for_backward(argmax)
        ctx.num_points = f.shape[0]
        ctx.mark_non_differentiable(argmax)
        return pooled, argmax

    @staticmethod
    def backward(ctx, grad_pooled, _grad_argmax):
        (argmax,) = ctx.saved_tensors
        grad = grad_pooled.new_zeros((ctx.num_points, grad_pooled.shape[1]))
        hit = argmax >= 0
        cols = torch.arange(grad_pooled.shape[1], device=grad.device).expand_as(argmax)
        grad.index_put_((argmax[hit], cols[hit]), grad_pooled[hit], accumulate=True)
        return grad, None, None, None, None


class _AvgPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features, roi_start, point, voxel, count, g: int):
        f = features.detach().contiguous()
        pooled = f.new_zeros((count.numel(), f.shape[1]))
        flat_count = count.reshape(-1).contiguous()
        if f.device.type == "cpu":
            from ._roiaware_pool_cpu import avg_pool_cpu

            avg_pool_cpu(f.numpy(), roi_start.numpy(), point.numpy(), voxel.numpy(), flat_count.numpy(),
                         pooled.numpy(), g)
        else:
            from apro3d.box_ops.cuda_launch import launch_torch

            from ._roiaware_pool_cuda import launch_avg

            launch_torch(launch_avg, f, roi_start, point, voxel, flat_count, pooled, g)
        ctx.save_for_backward(point, voxel, flat_count)
        ctx.num_points = f.shape[0]
        return pooled

    @staticmethod
    def backward(ctx, grad_pooled):
        point, voxel, flat_count = ctx.saved_tensors
        grad = grad_pooled.new_zeros((ctx.num_points, grad_pooled.shape[1]))
        share = grad_pooled[voxel] / flat_count[voxel].clamp(min=1).to(grad_pooled.dtype).unsqueeze(1)
        grad.index_add_(0, point, share)
        return grad, None, None, None, None, None


def roiaware_max_pool(features: Tensor, assignment: RoiVoxelAssignment) -> tuple[Tensor, Tensor]:
    """features (N, C) -> pooled (R, gx, gy, gz, C) (differentiable) and argmax (R, gx, gy, gz, C) int64
    (-1 for empty voxels)."""
    a = assignment
    _check_features(features, a)
    pooled, argmax = _MaxPool.apply(features, a.roi_start, a.point, a.voxel, a.num_rois * a.voxels_per_roi)
    shape = (a.num_rois, *a.out_size, features.shape[1])
    return pooled.view(shape), argmax.view(shape)


def roiaware_avg_pool(features: Tensor, assignment: RoiVoxelAssignment) -> Tensor:
    """features (N, C) -> pooled (R, gx, gy, gz, C) (differentiable)."""
    a = assignment
    _check_features(features, a)
    pooled = _AvgPool.apply(features, a.roi_start, a.point, a.voxel, a.count, a.voxels_per_roi)
    return pooled.view(a.num_rois, *a.out_size, features.shape[1])


def roiaware_pool3d(xyz: Tensor, features: Tensor, batch_index: Tensor, rois: Tensor, roi_frame: Tensor,
                    batch_size: int, out_size=12, max_points_per_voxel: int = 128, method: str = "max") -> Tensor:
    """One-call form: assign, then ``method`` = ``"max"`` or ``"avg"`` pooling -> (R, gx, gy, gz, C)."""
    if method not in ("max", "avg"):
        raise ValueError(f"method: expected 'max' or 'avg', got {method!r}")
    a = assign_roi_voxels(xyz, batch_index, rois, roi_frame, batch_size, out_size, max_points_per_voxel)
    return roiaware_max_pool(features, a)[0] if method == "max" else roiaware_avg_pool(features, a)
