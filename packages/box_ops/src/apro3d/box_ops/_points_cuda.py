"""numba.cuda kernels for ``points.py``; imported on first CUDA use only (it imports numba.cuda).

``first``: one thread per point tests every box in index order (the first hit is the lowest
index, as on the CPU); ``mask``: one thread per (point, box) pair. Tests run in float64, from the
per-box parameter table
``(M, 8) = [cx, cy, cz, half_dx, half_dy, half_dz, cos(heading), sin(heading)]``, by the CPU
kernels' own ``_inside`` (``inside.in_box_frame``) compiled as a device function.
"""

from __future__ import annotations

import numba
from numba import cuda

from .cuda_launch import device_twin
from .points import _inside as _cpu_inside

_THREADS = 256


# the CPU kernels' test, compiled from the same source
_inside = device_twin(_cpu_inside)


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
