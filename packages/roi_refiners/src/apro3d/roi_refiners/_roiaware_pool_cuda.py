"""numba.cuda kernels of RoI-aware point cloud pooling. Imported only when a CUDA tensor is pooled.

Same layout and results as ``_roiaware_pool_cpu`` (see there). The point-in-voxel test runs on a 2-D
grid (points x ROIs) into a code array; counting and filling then walk each ROI's codes in point order
with one thread per ROI (as OpenPCDet's collect kernel), so the entries — and therefore the max-pool
argmax among ties — equal the CPU kernels' exactly. Pooling: one thread per (ROI, channel).
The ``launch_*`` functions take numba device arrays (or host arrays under ``NUMBA_ENABLE_CUDASIM=1``)
and a stream; torch CUDA tensors reach them through ``apro3d.box_ops.cuda_launch.launch_torch``.
"""

from __future__ import annotations

import math

from numba import cuda, float64

from apro3d.box_ops.cuda_launch import device_twin

from ._roiaware_pool_cpu import voxel_of

_THREADS = 128


# the CPU kernels' voxel assignment (and its inside test), compiled from the same source
_voxel_of = device_twin(voxel_of)


@cuda.jit
def _codes_kernel(xyz, frame_start, rois, roi_frame, gx, gy, gz, codes):
    r = cuda.blockIdx.y
    j = cuda.blockIdx.x * cuda.blockDim.x + cuda.threadIdx.x
    if r >= rois.shape[0] or j >= codes.shape[1]:
        return
    b = roi_frame[r]
    start = frame_start[b]
    if j >= frame_start[b + 1] - start:
        codes[r, j] = -1
        return
    p = start + j
    codes[r, j] = _voxel_of(float64(xyz[p, 0]), float64(xyz[p, 1]), float64(xyz[p, 2]),
                            float64(rois[r, 0]), float64(rois[r, 1]), float64(rois[r, 2]),
                            float64(rois[r, 3]), float64(rois[r, 4]), float64(rois[r, 5]),
                            math.cos(float64(rois[r, 6])), math.sin(float64(rois[r, 6])), gx, gy, gz)


@cuda.jit
def _count_kernel(frame_start, roi_frame, codes, max_points, count, total):
    r = cuda.blockIdx.x * cuda.blockDim.x + cuda.threadIdx.x
    if r >= codes.shape[0]:
        return
    b = roi_frame[r]
    t = 0
    for j in range(frame_start[b + 1] - frame_start[b]):
        v = codes[r, j]
        if v >= 0 and count[r, v] < max_points:
            count[r, v] += 1
            t += 1
    total[r] = t


@cuda.jit
def _fill_kernel(frame_start, roi_frame, codes, max_points, roi_start, g, fill, out_point, out_voxel):
    r = cuda.blockIdx.x * cuda.blockDim.x + cuda.threadIdx.x
    if r >= codes.shape[0]:
        return
    b = roi_frame[r]
    start = frame_start[b]
    e = roi_start[r]
    for j in range(frame_start[b + 1] - start):
        v = codes[r, j]
        if v >= 0 and fill[r, v] < max_points:
            fill[r, v] += 1
            out_point[e] = start + j
            out_voxel[e] = r * g + v
            e += 1


@cuda.jit
def _max_kernel(features, roi_start, point, voxel, pooled, argmax):
    r = cuda.blockIdx.x
    c = cuda.threadIdx.x
    if r >= roi_start.shape[0] - 1 or c >= features.shape[1]:
        return
    for e in range(roi_start[r], roi_start[r + 1]):
        v = voxel[e]
        p = point[e]
        f = features[p, c]
        if argmax[v, c] < 0 or f > pooled[v, c]:
            pooled[v, c] = f
            argmax[v, c] = p


@cuda.jit
def _avg_kernel(features, roi_start, point, voxel, count, pooled, g):
    r = cuda.blockIdx.x
    c = cuda.threadIdx.x
    if r >= roi_start.shape[0] - 1 or c >= features.shape[1]:
        return
    for e in range(roi_start[r], roi_start[r + 1]):
        pooled[voxel[e], c] += features[point[e], c]
    for v in range(r * g, (r + 1) * g):
        if count[v] > 0:
            pooled[v, c] /= count[v]


def launch_codes(xyz, frame_start, rois, roi_frame, gx, gy, gz, codes, stream=0):
    """codes (R, M) int64, M >= the largest frame's point count: flat voxel of each frame point or -1."""
    r, m = codes.shape
    if r == 0 or m == 0:
        return
    grid = ((m + _THREADS - 1) // _THREADS, r)
    _codes_kernel[grid, _THREADS, stream](
        xyz, frame_start, rois, roi_frame, gx, gy, gz, codes)


def launch_count(frame_start, roi_frame, codes, max_points, count, total, stream=0):
    """count (R, G) zeroed, total (R,): as ``count_cpu``."""
    r = codes.shape[0]
    if r == 0:
        return
    _count_kernel[(r + 63) // 64, 64, stream](
        frame_start, roi_frame, codes, max_points, count, total)


def launch_fill(frame_start, roi_frame, codes, max_points, roi_start, g, fill, out_point, out_voxel, stream=0):
    """fill (R, G) zeroed scratch; the entries as ``fill_cpu``."""
    r = codes.shape[0]
    if r == 0:
        return
    _fill_kernel[(r + 63) // 64, 64, stream](
        frame_start, roi_frame, codes, max_points, roi_start, g, fill, out_point, out_voxel)


def launch_max(features, roi_start, point, voxel, pooled, argmax, stream=0):
    r, c = roi_start.shape[0] - 1, features.shape[1]
    if r == 0 or c == 0:
        return
    _max_kernel[r, c, stream](features, roi_start, point, voxel, pooled, argmax)


def launch_avg(features, roi_start, point, voxel, count, pooled, g, stream=0):
    r, c = roi_start.shape[0] - 1, features.shape[1]
    if r == 0 or c == 0:
        return
    _avg_kernel[r, c, stream](features, roi_start, point, voxel, count, pooled, g)
