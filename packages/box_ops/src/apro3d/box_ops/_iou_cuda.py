"""numba.cuda kernels for rotated-box IoU and the NMS overlap bitmask.

The launchers take numba device arrays (``numba.cuda.to_device`` or ``numba.cuda.as_cuda_array`` of
a torch tensor, zero-copy) and a numba stream, so the same code runs on a GPU and, for the tests,
under ``NUMBA_ENABLE_CUDASIM=1``; torch tensors reach them through ``cuda_launch.launch_torch``. The
clipping is the CPU module's ``rect_inter_area`` compiled as a device function from the same Python
source (``cuda_launch.device_twin``).

This module is imported only when a CUDA tensor (or the simulator test) needs it, never by
``import apro3d.box_ops``; the kernels compile when a launcher is first called. ``cuda`` is a
module global because the simulator swaps it in the kernels' globals.
"""

from __future__ import annotations

import functools
import math

import numba
from numba import cuda

from ._iou_cpu import SCRATCH, rect_inter_area
from .cuda_launch import device_twin

PAIR_BLOCK = 16  # 16 x 16 threads per block for the pairwise matrix
AL_BLOCK = 256  # threads per block for aligned IoU
MASK_BLOCK = 64  # NMS bitmask: one 64-bit word per thread, 64 columns per word


@functools.cache
def _kernels():
    f64 = numba.float64
    inter_area = device_twin(rect_inter_area, inline=False)

    @cuda.jit(device=True)
    def pair_iou(a, i, b, j, use_z, px, py):
        # The same float64 formulas as _iou_cpu.box_params / pair_iou.
        ax = f64(a[i, 0])
        ay = f64(a[i, 1])
        ahx = 0.5 * f64(a[i, 3])
        ahy = 0.5 * f64(a[i, 4])
        ha = f64(a[i, 6])
        bx = f64(b[j, 0])
        by = f64(b[j, 1])
        bhx = 0.5 * f64(b[j, 3])
        bhy = 0.5 * f64(b[j, 4])
        hb = f64(b[j, 6])
        area_a = 4.0 * ahx * ahy
        area_b = 4.0 * bhx * bhy
        hz = 0.0
        az0 = 0.0
        az1 = 0.0
        bz0 = 0.0
        bz1 = 0.0
        if use_z:
            az = f64(a[i, 2])
            ahz = 0.5 * f64(a[i, 5])
            bz = f64(b[j, 2])
            bhz = 0.5 * f64(b[j, 5])
            az0 = az - ahz
            az1 = az + ahz
            bz0 = bz - bhz
            bz1 = bz + bhz
            hz = min(az1, bz1) - max(az0, bz0)
            if hz <= 0.0:
                return 0.0
        ca = math.cos(ha)
        sa = math.sin(ha)
        cb = math.cos(hb)
        sb = math.sin(hb)
        dx = bx - ax
        dy = by - ay
        tx = ca * dx + sa * dy
        ty = ca * dy - sa * dx
        c = cb * ca + sb * sa
        s = sb * ca - cb * sa
        inter = inter_area(tx, ty, c, s, ahx, ahy, bhx, bhy, px, py)
        if use_z:
            inter = inter * hz
            union = area_a * (az1 - az0) + area_b * (bz1 - bz0) - inter
        else:
            union = area_a + area_b - inter
        if inter <= 0.0:
            return 0.0
        iou = inter / union
        if iou > 1.0:
            iou = 1.0
        return iou

    @cuda.jit
    def iou_matrix_kernel(a, b, out, use_z):
        j, i = cuda.grid(2)  # x runs along the row: neighbouring threads write neighbouring cells
        if i < a.shape[0] and j < b.shape[0]:
            px = cuda.local.array((2, SCRATCH), f64)
            py = cuda.local.array((2, SCRATCH), f64)
            out[i, j] = pair_iou(a, i, b, j, use_z, px, py)

    @cuda.jit
    def iou_aligned_kernel(a, b, out, use_z):
        i = cuda.grid(1)
        if i < a.shape[0]:
            px = cuda.local.array((2, SCRATCH), f64)
            py = cuda.local.array((2, SCRATCH), f64)
            out[i] = pair_iou(a, i, b, i, use_z, px, py)

    @cuda.jit
    def iou_2d_kernel(a, b, out):
        j, i = cuda.grid(2)  # x runs along the row: neighbouring threads write neighbouring cells
        if i < a.shape[0] and j < b.shape[0]:
            ax1 = f64(a[i, 0])
            ay1 = f64(a[i, 1])
            ax2 = f64(a[i, 2])
            ay2 = f64(a[i, 3])
            bx1 = f64(b[j, 0])
            by1 = f64(b[j, 1])
            bx2 = f64(b[j, 2])
            by2 = f64(b[j, 3])
            w = min(ax2, bx2) - max(ax1, bx1)
            h = min(ay2, by2) - max(ay1, by1)
            if w <= 0.0 or h <= 0.0:
                out[i, j] = 0.0
            else:
                inter = w * h
                union = (ax2 - ax1) * (ay2 - ay1) + (bx2 - bx1) * (by2 - by1) - inter
                out[i, j] = min(inter / union, 1.0)

    @cuda.jit
    def nms_mask_kernel(boxes, thr, mask):
        # Row i (earlier, higher score) against the 64 columns of word cb; only j > i count.
        n = boxes.shape[0]
        i = cuda.blockIdx.x * MASK_BLOCK + cuda.threadIdx.x
        cb = cuda.blockIdx.y
        if i >= n:
            return
        px = cuda.local.array((2, SCRATCH), f64)
        py = cuda.local.array((2, SCRATCH), f64)
        bits = numba.uint64(0)
        for jj in range(MASK_BLOCK):
            j = cb * MASK_BLOCK + jj
            if j > i and j < n:
                if pair_iou(boxes, i, boxes, j, False, px, py) > thr:
                    bits |= numba.uint64(1) << numba.uint64(jj)
        mask[i, cb] = bits

    @cuda.jit
    def nms_reduce_kernel(mask, max_keep, removed, keep, count):
        # One block walks the rows in score order; the decision for row i is the same in every
        # thread, and each thread owns the words w = tid (mod blockDim), so the only ordering
        # needed is a barrier after a kept row's bits were ORed in.
        tid = cuda.threadIdx.x
        nt = cuda.blockDim.x
        n = mask.shape[0]
        n_words = mask.shape[1]
        kept = 0
        for i in range(n):
            if kept >= max_keep:
                break
            w = i // MASK_BLOCK
            bit = numba.uint64(1) << numba.uint64(i % MASK_BLOCK)
            if (removed[w] & bit) == 0:
                if tid == 0:
                    keep[kept] = i
                kept += 1
                for ww in range(tid, n_words, nt):
                    removed[ww] |= mask[i, ww]
                cuda.syncthreads()
        if tid == 0:
            count[0] = kept

    return {
        "matrix": iou_matrix_kernel,
        "aligned": iou_aligned_kernel,
        "iou_2d": iou_2d_kernel,
        "nms_mask": nms_mask_kernel,
        "nms_reduce": nms_reduce_kernel,
    }


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def iou_matrix(a, b, out, use_z: bool, stream=0) -> None:
    """out (N, M) float device array <- IoU of every pair of (N, >=7) ``a`` and (M, >=7) ``b``."""
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        return
    grid = (_ceil_div(m, PAIR_BLOCK), _ceil_div(n, PAIR_BLOCK))
    _kernels()["matrix"][grid, (PAIR_BLOCK, PAIR_BLOCK), stream](a, b, out, use_z)


def iou_aligned(a, b, out, use_z: bool, stream=0) -> None:
    """out (N,) float device array <- IoU(a[i], b[i])."""
    n = a.shape[0]
    if n == 0:
        return
    _kernels()["aligned"][_ceil_div(n, AL_BLOCK), AL_BLOCK, stream](a, b, out, use_z)


def iou_2d(a, b, out, stream=0) -> None:
    """out (N, M) <- IoU of axis-aligned (x1, y1, x2, y2) boxes."""
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        return
    grid = (_ceil_div(m, PAIR_BLOCK), _ceil_div(n, PAIR_BLOCK))
    _kernels()["iou_2d"][grid, (PAIR_BLOCK, PAIR_BLOCK), stream](a, b, out)


def nms_mask_words(n: int) -> int:
    return _ceil_div(n, MASK_BLOCK)


def nms_mask(boxes, iou_threshold: float, mask, stream=0) -> None:
    """mask (N, ceil(N/64)) uint64 <- bit j of row i set when j > i and IoU(box i, box j) > thr.

    ``boxes`` are sorted by descending score already.
    """
    n = boxes.shape[0]
    if n == 0:
        return
    words = nms_mask_words(n)
    _kernels()["nms_mask"][(words, words), MASK_BLOCK, stream](boxes, float(iou_threshold), mask)


def nms_reduce(mask, max_keep: int, removed, keep, count, stream=0, threads: int = 256) -> None:
    """Greedy pass over the bitmask on the device: ``keep[:count[0]]`` <- kept rows, in order.

    ``removed``: (ceil(N/64),) uint64 zero-filled scratch; ``keep``: (min(N, max_keep),) int64;
    ``count``: (1,) int64.
    """
    _kernels()["nms_reduce"][1, threads, stream](mask, int(max_keep), removed, keep, count)
