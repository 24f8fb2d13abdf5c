"""numba.cuda kernels for ``points.py``; imported on first CUDA use only (it imports numba.cuda).

``first``: one thread per point tests every box in index order (the first hit is the lowest
index, as on the CPU); ``mask``: one thread per (point, box) pair. Tests run in float64, from the
per-box parameter table
``(M, 8) = [cx, cy, cz, half_dx, half_dy, half_dz, cos(heading), sin(heading)]``.
"""

from __future__ import annotations

import numba
from numba import cuda

_THREADS = 256


@cuda.jit(device=True, inline=True)
def _inside(px, py, pz, params, j):
    dz = pz - params[j, 2]
    if abs(dz) > params[j, 5]:
        return False
    dx = px - params[j, 0]
    dy = py - params[j, 1]
    c = params[j, 6]
    s = params[j, 7]
    lx = dx * c + dy * s
    if abs(lx) > params[j, 3]:
        return False
    ly = dy * c - dx * s
    return abs(ly) <= params[j, 4]


@cuda.jit
def _first_box(points, params, out):
    i = cuda.grid(1)
    if i >= points.shape[0]:
        return
    px = numba.float64(points[i, 0])
    py = numba.float64(points[i, 1])
    pz = numba.float64(points[i, 2])
    found = -1
    for j in range(params.shape[0]):
        if _inside(px, py, pz, params, j):
            found = j
            break
    out[i] = found


@cuda.jit
def _mask(points, params, out):
    # one thread per (point, box) pair, box index fastest, so a warp writes contiguous bytes
    t = cuda.grid(1)
    m = params.shape[0]
    if t >= points.shape[0] * m:
        return
    i = t // m
    j = t - i * m
    px = numba.float64(points[i, 0])
    py = numba.float64(points[i, 1])
    pz = numba.float64(points[i, 2])
    out[i, j] = 1 if _inside(px, py, pz, params, j) else 0


def launch(points, params, out, *, mask: bool, stream=0) -> None:
    n = points.shape[0]
    if n == 0:
        return
    if mask:
        work = n * params.shape[0]
        if work == 0:
            return
        _mask[(work + _THREADS - 1) // _THREADS, _THREADS, stream](points, params, out)
    else:
        _first_box[(n + _THREADS - 1) // _THREADS, _THREADS, stream](points, params, out)
