"""ROI point pooling: gather a fixed number of a feature map's points inside each (enlarged) ROI.

For each ROI, the points of its frame inside the ROI enlarged by ``extra_width`` (added to dx, dy,
dz) are found by a numba kernel (CPU: ``_pool_cpu``; CUDA: ``_pool_cuda``). With more than M inside,
the first M in point order are kept, after a random permutation of the points when ``shuffle`` is
on (training), so that they are then a uniform random subset; with fewer, they are repeated
cyclically; with none, the ROI is flagged empty and its pooled coordinates and features are zero.
The pooled coordinates are returned in the ROI's canonical frame (centre at the origin, x along the
heading of the *original* ROI).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from apro3d.box_ops import points_to_box_frame
from apro3d.box_ops.structures import PointFeatures

__all__ = ["PooledPoints", "pool_point_indices", "pool_points"]


@dataclass(frozen=True)
class PooledPoints:
    """Pooled points of R ROIs: xyz (R, M, 3) canonical, features (R, M, C), empty (R,) bool,
    count (R,) int64 number of distinct points inside the enlarged ROI.

    cyclic: the layout ``pool_points`` gives: for an ROI with ``0 < count < M``, slots ``count..M-1``
    repeat slots ``0..count-1`` cyclically, and all M slots of an empty ROI are equal (zero). Consumers
    may then compute on the distinct slots only; False promises nothing about repeats.
    """

    xyz: Tensor
    features: Tensor
    empty: Tensor
    count: Tensor
    cyclic: bool = False


def _check_boxes(boxes: Tensor, name: str) -> None:
    if (
        not isinstance(boxes, Tensor)
        or boxes.ndim != 2
        or boxes.shape[1] < 7
        or not boxes.is_floating_point()
    ):
        got = (
            f"shape {tuple(boxes.shape)} dtype {boxes.dtype}"
            if isinstance(boxes, Tensor)
            else type(boxes).__name__
        )
        raise ValueError(f"{name}: expected a float (R, >=7) tensor, got {got}")


def pool_point_indices(
    xyz: Tensor, frame_start: Tensor, boxes: Tensor, box_frame: Tensor, num_samples: int
) -> tuple[Tensor, Tensor]:
    """Low-level kernel call. Points must be sorted by frame.

    xyz: (N, 3) float; frame_start: (B + 1,) int64 offsets of each frame's points; boxes: (R, 7) the
    boxes to test (already enlarged); box_frame: (R,) int64 in [0, B); num_samples: M >= 1.
    Returns idx (R, M) int64 into ``xyz`` (0 for empty ROIs) and count (R,) int64.
    """
    if num_samples < 1:
        raise ValueError(f"num_samples: expected >= 1, got {num_samples}")
    _check_boxes(boxes, "boxes")
    n_frames = frame_start.shape[0] - 1
    if box_frame.numel() and (int(box_frame.min()) < 0 or int(box_frame.max()) >= n_frames):
        raise ValueError(
            f"box_frame: expected frame indices in [0, {n_frames}), got range "
            f"[{int(box_frame.min())}, {int(box_frame.max())}]"
        )
    r = boxes.shape[0]
    dev = xyz.device
    idx = torch.zeros((r, num_samples), dtype=torch.int64, device=dev)
    count = torch.zeros((r,), dtype=torch.int64, device=dev)
    if r == 0:
        return idx, count
    xyz_c = xyz.detach().contiguous()
    boxes_c = boxes[:, :7].detach().contiguous()
    start_c = frame_start.to(torch.int64).contiguous()
    frame_c = box_frame.to(torch.int64).contiguous()
    if dev.type == "cuda":
        from apro3d.box_ops.cuda_launch import launch_torch

        from ._pool_cuda import pool_indices_cuda

        launch_torch(pool_indices_cuda, xyz_c, start_c, boxes_c, frame_c, num_samples, idx, count)
    elif dev.type == "cpu":
        from ._pool_cpu import pool_indices_cpu

        pool_indices_cpu(
            xyz_c.numpy(),
            start_c.numpy(),
            boxes_c.numpy(),
            frame_c.numpy(),
            num_samples,
            idx.numpy(),
            count.numpy(),
        )
    else:
        raise ValueError(f"xyz: expected a CPU or CUDA tensor, got device {dev}")
    return idx, count


def pool_points(
    points: PointFeatures,
    rois: Tensor,
    roi_frame: Tensor,
    num_samples: int,
    extra_width: tuple[float, float, float],
    batch_size: int,
    *,
    shuffle: bool = False,
    detach: bool = True,
) -> PooledPoints:
    """Pool ``num_samples`` points of ``points`` for each ROI.

    rois: (R, 7+) LiDAR boxes; roi_frame: (R,) int64 frame of each ROI; batch_size: number of frames.
    shuffle: take a random subset when more than M points are inside (training).
    detach: cut the gradient to the feature map (the paper's refiner does not back-propagate into
    the backbone through pooling).
    """
    _check_boxes(rois, "rois")
    if tuple(roi_frame.shape) != (rois.shape[0],) or roi_frame.dtype != torch.int64:
        raise ValueError(
            f"roi_frame: expected an int64 ({rois.shape[0]},) tensor, got shape "
            f"{tuple(roi_frame.shape)} dtype {roi_frame.dtype}"
        )
    if len(extra_width) != 3 or min(extra_width) < 0:
        raise ValueError(f"extra_width: expected 3 non-negative floats, got {extra_width!r}")
    dev = rois.device
    if points.xyz.device != dev:
        raise ValueError(f"points: expected device {dev} like rois, got {points.xyz.device}")
    bi = points.batch_index
    if bi.numel() and (int(bi.min()) < 0 or int(bi.max()) >= batch_size):
        raise ValueError(
            f"points.batch_index: expected values in [0, {batch_size}), got range "
            f"[{int(bi.min())}, {int(bi.max())}]"
        )
    if shuffle:
        perm = torch.randperm(len(points), device=dev)
        order = perm[torch.argsort(bi[perm], stable=True)]
    else:
        order = torch.argsort(bi, stable=True)
    counts = torch.bincount(bi, minlength=batch_size)
    frame_start = torch.zeros(batch_size + 1, dtype=torch.int64, device=dev)
    frame_start[1:] = torch.cumsum(counts, 0)
    xyz_sorted = points.xyz.detach().index_select(0, order)
    enlarged = rois[:, :7].detach().clone()
    enlarged[:, 3:6] += torch.tensor(extra_width, dtype=rois.dtype, device=dev)
    idx, count = pool_point_indices(xyz_sorted, frame_start, enlarged, roi_frame, num_samples)
    src = order.index_select(0, idx.view(-1))  # (R * M,) indices into the original points
    r = rois.shape[0]
    feats = points.features.detach() if detach else points.features
    # index_select on flat indices: the same rows as advanced indexing, several times faster on CPU
    pooled_xyz = points.xyz.detach().index_select(0, src).view(r, num_samples, 3).to(rois.dtype)
    pooled_feat = feats.index_select(0, src).view(r, num_samples, feats.shape[1])
    empty = count == 0
    keep = (~empty).to(pooled_feat.dtype).view(-1, 1, 1)
    canon = points_to_box_frame(pooled_xyz, rois[:, :7].detach()) * keep.to(pooled_xyz.dtype)
    return PooledPoints(xyz=canon, features=pooled_feat * keep, empty=empty, count=count, cyclic=True)
