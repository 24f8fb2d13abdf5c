"""numba.cuda kernel of ROI point pooling. Imported only when a CUDA tensor is pooled.

One thread block per ROI walks the points of the ROI's frame in chunks of ``_THREADS``; a block-wide
prefix sum over the in-box flags keeps the found points in point order, so the result equals the CPU
kernel's exactly (first ``num_samples`` in order, cyclic repetition when fewer).
"""

from __future__ import annotations

import math

from numba import cuda, float64, int32

from apro3d.box_ops.cuda_launch import device_twin

from ._pool_cpu import _inside as _cpu_inside

_THREADS = 128


# the CPU kernel's test, compiled from the same source
_inside = device_twin(_cpu_inside)


@cuda.jit
def _pool_indices_kernel(xyz, frame_start, boxes, box_frame, num_samples, out_idx, out_count):
    r = cuda.blockIdx.x
    t = cuda.threadIdx.x
    flags = cuda.shared.array(_THREADS, int32)
    base = cuda.shared.array(1, int32)
    if r >= boxes.shape[0]:
        return
    b = box_frame[r]
    cx = float64(boxes[r, 0])
    cy = float64(boxes[r, 1])
    cz = float64(boxes[r, 2])
    hx = float64(boxes[r, 3]) / 2.0
    hy = float64(boxes[r, 4]) / 2.0
    hz = float64(boxes[r, 5]) / 2.0
    cosa = math.cos(float64(boxes[r, 6]))
    sina = math.sin(float64(boxes[r, 6]))
    start = frame_start[b]
    stop = frame_start[b + 1]
    if t == 0:
        base[0] = 0
    cuda.syncthreads()
    chunk = start
    while chunk < stop:
        j = chunk + t
        inside = 0
        if j < stop:
            if _inside(
                float64(xyz[j, 0]), float64(xyz[j, 1]), float64(xyz[j, 2]), cx, cy, cz, hx, hy, hz, cosa, sina
            ):
                inside = 1
        flags[t] = inside
        cuda.syncthreads()
        # Hillis-Steele inclusive scan of the flags
        offset = 1
        while offset < _THREADS:
            v = 0
            if t >= offset:
                v = flags[t - offset]
            cuda.syncthreads()
            flags[t] += v
            cuda.syncthreads()
            offset *= 2
        if inside == 1:
            pos = base[0] + flags[t] - 1
            if pos < num_samples:
                out_idx[r, pos] = j
        cuda.syncthreads()
        if t == 0:
            base[0] += flags[_THREADS - 1]
        cuda.syncthreads()
        chunk += _THREADS
    cnt = base[0]
    if t == 0:
        out_count[r] = cnt
    # cyclic fill; entries < min(cnt, num_samples) are final and only read here
    s = t
    while s < num_samples:
        if cnt == 0:
            out_idx[r, s] = 0
        elif s >= cnt:
            out_idx[r, s] = out_idx[r, s % cnt]
        s += _THREADS


def pool_indices_cuda(xyz, frame_start, boxes, box_frame, num_samples, out_idx, out_count, stream=0):
    """Same contract as ``_pool_cpu.pool_indices_cpu``; arguments are numba device arrays (torch CUDA
    tensors go through ``apro3d.box_ops.cuda_launch.launch_torch``, which picks the stream)."""
    n = boxes.shape[0]
    if n == 0:
        return
    _pool_indices_kernel[n, _THREADS, stream](
        xyz, frame_start, boxes, box_frame, num_samples, out_idx, out_count
    )
