"""numba kernels of the nuScenes metric: greedy centre-distance matching and the devkit's 2-vector norm.

Compiled on first use (``cache=True``), never at import of the package.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.core import types
from numba.extending import intrinsic

__all__ = ["greedy_match", "norm2"]


@intrinsic
def _fma(typingctx, a, b, c):
    """a * b + c rounded once (LLVM ``llvm.fma``; exact even where the CPU has no FMA unit)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@numba.njit(cache=True, inline="always")
def _hypot_like_numpy(dx: float, dy: float) -> float:
    # The devkit measures ``np.linalg.norm(v)`` = ``sqrt(v.dot(v))`` of a 2-vector; numpy's dot goes
    # to OpenBLAS, whose x86-64 kernel accumulates with a fused multiply-add: fma(dy, dy, dx * dx).
    # Mirroring that (rather than dx*dx + dy*dy) keeps exact distance ties and boundary cases identical.
    return math.sqrt(_fma(dy, dy, dx * dx))


@numba.njit(cache=True)
def norm2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) ||a_i - b_i|| of (n, >=2) float64 arrays over the first two columns (NaN propagates)."""
    n = a.shape[0]
    out = np.empty(n, dtype=np.float64)
    for i in range(n):
        out[i] = _hypot_like_numpy(a[i, 0] - b[i, 0], a[i, 1] - b[i, 1])
    return out


@numba.njit(cache=True)
def greedy_match(order: np.ndarray, pred_sample: np.ndarray, pred_xy: np.ndarray,
                 gt_start: np.ndarray, gt_end: np.ndarray, gt_xy: np.ndarray,
                 dist_th: float) -> np.ndarray:
    """The devkit's greedy matching for one class and one distance threshold.

    order:       (P,) prediction indices, highest score first (ties already broken).
    pred_sample: (P,) sample id of each prediction; gt_start/gt_end: (S,) each sample's GT range.
    pred_xy:     (P, 2); gt_xy: (G, 2) box centres, GT grouped by sample in list order.

    For each prediction in turn, the nearest GT of its sample that is not yet taken (the first one on
    equal distances) is matched when the distance is strictly below ``dist_th``. Returns (P,) the
    matched GT index per rank of ``order`` (-1: false positive).
    """
    n = order.shape[0]
    taken = np.zeros(gt_xy.shape[0], dtype=np.bool_)
    match = np.full(n, -1, dtype=np.int64)
    for r in range(n):
        p = order[r]
        s = pred_sample[p]
        best = np.inf
        best_g = -1
        for g in range(gt_start[s], gt_end[s]):
            if taken[g]:
                continue
            d = _hypot_like_numpy(pred_xy[p, 0] - gt_xy[g, 0], pred_xy[p, 1] - gt_xy[g, 1])
            if d < best:
                best = d
                best_g = g
        if best < dist_th:
            taken[best_g] = True
            match[r] = best_g
    return match
