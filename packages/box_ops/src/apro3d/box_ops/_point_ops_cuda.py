"""numba.cuda kernels for ``point_ops``; imported on first CUDA use only (it imports numba.cuda).

The launchers take numba device arrays (``cuda.to_device`` or ``cuda.as_cuda_array`` of a torch
tensor, zero-copy) and a stream, so the same code runs on a GPU and, in the tests, under
``NUMBA_ENABLE_CUDASIM=1``. Distances are float64 ``dx*dx + dy*dy + dz*dz``, as on the CPU, so the
integer results agree bit for bit.

- FPS: one block per frame; every step, each thread lowers the min-distance of its strided share
  of the points and keeps its best (distance, lowest index); a shared-memory tree picks the block's
  best. The per-frame distances live in a (B, N) float64 scratch array.
- ball query / three-NN: one thread per centre / unknown point scanning the points in index order
  (the ball query stops at the K-th hit).
- grouping / interpolation: one thread per output element, the fastest index along the output's
  last axis so that writes coalesce.
"""

from __future__ import annotations

import functools
import math

import numba
from numba import cuda

FPS_THREADS = 512  # upper bound of the FPS block (a power of two)
THREADS = 256


@functools.cache
def _kernels():
    f64 = numba.float64

    @cuda.jit
    def fps(xyz, out, dist):
        b = cuda.blockIdx.x
        tid = cuda.threadIdx.x
        nt = cuda.blockDim.x
        n = xyz.shape[1]
        s = out.shape[1]
        best_d = cuda.shared.array(FPS_THREADS, numba.float64)
        best_i = cuda.shared.array(FPS_THREADS, numba.int64)
        for i in range(tid, n, nt):
            dist[b, i] = math.inf
        pick = 0
        for step in range(s):
            if tid == 0:
                out[b, step] = pick
            cx = f64(xyz[b, pick, 0])
            cy = f64(xyz[b, pick, 1])
            cz = f64(xyz[b, pick, 2])
            my_d = -1.0
            my_i = n
            for i in range(tid, n, nt):
                dx = f64(xyz[b, i, 0]) - cx
                dy = f64(xyz[b, i, 1]) - cy
                dz = f64(xyz[b, i, 2]) - cz
                d = dx * dx + dy * dy + dz * dz
                di = dist[b, i]
                if d < di:
                    di = d
                    dist[b, i] = d
                if di > my_d:  # indices ascend along the loop: ties keep the lower one
                    my_d = di
                    my_i = i
            best_d[tid] = my_d
            best_i[tid] = my_i
            cuda.syncthreads()
            half = nt // 2
            while half > 0:
                if tid < half:
                    od = best_d[tid + half]
                    oi = best_i[tid + half]
                    if od > best_d[tid] or (od == best_d[tid] and oi < best_i[tid]):
                        best_d[tid] = od
                        best_i[tid] = oi
                cuda.syncthreads()
                half //= 2
            pick = best_i[0]
            cuda.syncthreads()  # everyone has read the winner before the next step overwrites it

    @cuda.jit
    def ball_query(xyz, centers, radius, idx, count):
        t = cuda.grid(1)
        nb = centers.shape[0]
        s = centers.shape[1]
        if t >= nb * s:
            return
        b = t // s
        q = t - b * s
        k = idx.shape[2]
        r2 = radius * radius
        cx = f64(centers[b, q, 0])
        cy = f64(centers[b, q, 1])
        cz = f64(centers[b, q, 2])
        cnt = 0
        for j in range(xyz.shape[1]):
            dx = f64(xyz[b, j, 0]) - cx
            dy = f64(xyz[b, j, 1]) - cy
            dz = f64(xyz[b, j, 2]) - cz
            if dx * dx + dy * dy + dz * dz < r2:
                idx[b, q, cnt] = j
                cnt += 1
                if cnt == k:
                    break
        count[b, q] = cnt
        first = idx[b, q, 0] if cnt > 0 else 0
        for j in range(cnt, k):
            idx[b, q, j] = first

    @cuda.jit
    def group_points(features, idx, out):
        t = cuda.grid(1)
        nb, nc = features.shape[0], features.shape[1]
        s, k = idx.shape[1], idx.shape[2]
        if t >= nb * nc * s * k:
            return
        j = t % k
        r = t // k
        i = r % s
        r = r // s
        c = r % nc
        b = r // nc
        out[b, c, i, j] = features[b, c, idx[b, i, j]]

    @cuda.jit
    def three_nn(unknown, known, dist, idx):
        t = cuda.grid(1)
        nb, n = unknown.shape[0], unknown.shape[1]
        if t >= nb * n:
            return
        b = t // n
        i = t - b * n
        ux = f64(unknown[b, i, 0])
        uy = f64(unknown[b, i, 1])
        uz = f64(unknown[b, i, 2])
        b0 = math.inf
        b1 = math.inf
        b2 = math.inf
        i0 = 0
        i1 = 0
        i2 = 0
        for j in range(known.shape[1]):
            dx = f64(known[b, j, 0]) - ux
            dy = f64(known[b, j, 1]) - uy
            dz = f64(known[b, j, 2]) - uz
            d = dx * dx + dy * dy + dz * dz
            if d < b2:
                if d < b1:
                    b2 = b1
                    i2 = i1
                    if d < b0:
                        b1 = b0
                        i1 = i0
                        b0 = d
                        i0 = j
                    else:
                        b1 = d
                        i1 = j
                else:
                    b2 = d
                    i2 = j
        dist[b, i, 0] = math.sqrt(b0)
        dist[b, i, 1] = math.sqrt(b1)
        dist[b, i, 2] = math.sqrt(b2)
        idx[b, i, 0] = i0
        idx[b, i, 1] = i1
        idx[b, i, 2] = i2

    @cuda.jit
    def three_interpolate(features, idx, weight, out):
        t = cuda.grid(1)
        nb, nc = features.shape[0], features.shape[1]
        n = idx.shape[1]
        if t >= nb * nc * n:
            return
        i = t % n
        r = t // n
        c = r % nc
        b = r // nc
        out[b, c, i] = (weight[b, i, 0] * features[b, c, idx[b, i, 0]]
                        + weight[b, i, 1] * features[b, c, idx[b, i, 1]]
                        + weight[b, i, 2] * features[b, c, idx[b, i, 2]])

    return {"fps": fps, "ball_query": ball_query, "group_points": group_points, "three_nn": three_nn,
            "three_interpolate": three_interpolate}


def _blocks(work: int) -> int:
    return (work + THREADS - 1) // THREADS


def fps_threads(n: int) -> int:
    """Block size of the FPS kernel: the power of two covering N, between 32 and FPS_THREADS."""
    t = 32
    while t < n and t < FPS_THREADS:
        t *= 2
    return t


def launch(name: str, *args, stream=0) -> None:
    """Run kernel ``name`` on device arrays. Arguments (outputs written in place):

    - ``fps(xyz (B, N, 3), out (B, S) int64[, scratch (B, N) float64])``
    - ``ball_query(xyz (B, N, 3), centers (B, S, 3), radius: float, k: int, idx (B, S, K) int64, count (B, S) int64)``
    - ``group_points(features (B, C, N), idx (B, S, K) int64, out (B, C, S, K))``
    - ``three_nn(unknown (B, n, 3), known (B, m, 3), dist (B, n, 3), idx (B, n, 3) int64)``
    - ``three_interpolate(features (B, C, m), idx (B, n, 3) int64, weight (B, n, 3), out (B, C, n))``
    """
    k = _kernels()
    if name == "fps":
        xyz, out, *scratch = args
        nb, n = xyz.shape[0], xyz.shape[1]
        if nb == 0 or out.shape[1] == 0:
            return
        # the torch entry point passes a (B, N) float64 scratch from torch's allocator, which
        # orders its reuse on the stream; direct callers may leave it to numba
        dist = scratch[0] if scratch else cuda.device_array((nb, n), dtype="float64", stream=stream)
        k["fps"][nb, fps_threads(n), stream](xyz, out, dist)
    elif name == "ball_query":
        xyz, centers, radius, _, idx, count = args
        work = centers.shape[0] * centers.shape[1]
        if work:
            k["ball_query"][_blocks(work), THREADS, stream](xyz, centers, float(radius), idx, count)
    elif name == "group_points":
        features, idx, out = args
        work = out.size
        if work:
            k["group_points"][_blocks(work), THREADS, stream](features, idx, out)
    elif name == "three_nn":
        unknown, known, dist, idx = args
        work = unknown.shape[0] * unknown.shape[1]
        if work:
            k["three_nn"][_blocks(work), THREADS, stream](unknown, known, dist, idx)
    elif name == "three_interpolate":
        features, idx, weight, out = args
        work = out.size
        if work:
            k["three_interpolate"][_blocks(work), THREADS, stream](features, idx, weight, out)
    else:
        raise ValueError(f"name: expected one of {sorted(k)}, got {name!r}")
