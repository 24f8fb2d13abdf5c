"""numba CPU kernels of RoI-aware point cloud pooling (compiled on first use, cached on disk).

Layout shared with ``_roiaware_pool_cuda``: ``G = gx * gy * gz`` voxels per ROI, voxel ``(i, j, k)`` of ROI
``r`` has the flat index ``r * G + (i * gy + j) * gz + k``. The assignment is a list of entries
(point, flat voxel), grouped by ROI (``roi_start`` offsets), in point order within a ROI; a voxel keeps
its first ``max_points`` points. Every kernel is parallel over ROIs and writes only its ROI's slots.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from apro3d.box_ops.inside import in_box_frame
from apro3d.box_ops.numba_threads import start_numba_threads

start_numba_threads()  # before any parallel kernel runs: keeps torch's thread count


@numba.njit(cache=True, inline="always")
def voxel_of(x, y, z, cx, cy, cz, dx, dy, dz, cosa, sina, gx, gy, gz):
    """Flat voxel (within the ROI) of a point, or -1 outside. Inside: |z - cz| <= dz / 2 and, in the
    ROI's frame, |x| < dx / 2 + 1e-5, |y| < dy / 2 + 1e-5 (OpenPCDet's test); indices clamped to the grid."""
    inside, lx, ly, lz = in_box_frame(x, y, z, cx, cy, cz, dx / 2.0 + 1e-5, dy / 2.0 + 1e-5, dz / 2.0,
                                      cosa, sina, True)
    if not inside:
        return -1
    xi = min(max(int((lx + dx / 2.0) / (dx / gx)), 0), gx - 1)
    yi = min(max(int((ly + dy / 2.0) / (dy / gy)), 0), gy - 1)
    zi = min(max(int((lz + dz / 2.0) / (dz / gz)), 0), gz - 1)
    return (xi * gy + yi) * gz + zi


@numba.njit(cache=True, inline="always")
def _box(rois, r):
    return (np.float64(rois[r, 0]), np.float64(rois[r, 1]), np.float64(rois[r, 2]), np.float64(rois[r, 3]),
            np.float64(rois[r, 4]), np.float64(rois[r, 5]), math.cos(np.float64(rois[r, 6])),
            math.sin(np.float64(rois[r, 6])))


@numba.njit(parallel=True, cache=True)
def count_cpu(xyz, frame_start, rois, roi_frame, gx, gy, gz, max_points, count, total):
    """count (R, G) int64 zeroed: points kept per voxel; total (R,) int64: entries per ROI."""
    for r in numba.prange(rois.shape[0]):
        cx, cy, cz, dx, dy, dz, cosa, sina = _box(rois, r)
        b = roi_frame[r]
        t = 0
        for j in range(frame_start[b], frame_start[b + 1]):
            v = voxel_of(np.float64(xyz[j, 0]), np.float64(xyz[j, 1]), np.float64(xyz[j, 2]),
                         cx, cy, cz, dx, dy, dz, cosa, sina, gx, gy, gz)
            if v >= 0 and count[r, v] < max_points:
                count[r, v] += 1
                t += 1
        total[r] = t


@numba.njit(parallel=True, cache=True)
def fill_cpu(xyz, frame_start, rois, roi_frame, gx, gy, gz, max_points, roi_start, fill, out_point, out_voxel):
    """fill (R, G) int64 zeroed (scratch); out_point / out_voxel (E,) int64: the entries."""
    g = gx * gy * gz
    for r in numba.prange(rois.shape[0]):
        cx, cy, cz, dx, dy, dz, cosa, sina = _box(rois, r)
        b = roi_frame[r]
        e = roi_start[r]
        for j in range(frame_start[b], frame_start[b + 1]):
            v = voxel_of(np.float64(xyz[j, 0]), np.float64(xyz[j, 1]), np.float64(xyz[j, 2]),
                         cx, cy, cz, dx, dy, dz, cosa, sina, gx, gy, gz)
            if v >= 0 and fill[r, v] < max_points:
                fill[r, v] += 1
                out_point[e] = j
                out_voxel[e] = r * g + v
                e += 1


@numba.njit(parallel=True, cache=True)
def max_pool_cpu(features, roi_start, point, voxel, pooled, argmax):
    """pooled (R * G, C) zeroed, argmax (R * G, C) int64 set to -1: the channel-wise max over a voxel's
    points and the first point (in entry order) reaching it; empty voxels stay 0 / -1."""
    c_n = features.shape[1]
    for r in numba.prange(roi_start.shape[0] - 1):
        for e in range(roi_start[r], roi_start[r + 1]):
            v = voxel[e]
            p = point[e]
            for c in range(c_n):
                f = features[p, c]
                if argmax[v, c] < 0 or f > pooled[v, c]:
                    pooled[v, c] = f
                    argmax[v, c] = p


@numba.njit(parallel=True, cache=True)
def avg_pool_cpu(features, roi_start, point, voxel, count, pooled, g):
    """pooled (R * G, C) zeroed: the mean over a voxel's points (0 when empty); count (R * G,) int64."""
    c_n = features.shape[1]
    for r in numba.prange(roi_start.shape[0] - 1):
        for e in range(roi_start[r], roi_start[r + 1]):
            v = voxel[e]
            p = point[e]
            for c in range(c_n):
                pooled[v, c] += features[p, c]
        for v in range(r * g, (r + 1) * g):
            n = count[v]
            if n > 0:
                for c in range(c_n):
                    pooled[v, c] /= n
