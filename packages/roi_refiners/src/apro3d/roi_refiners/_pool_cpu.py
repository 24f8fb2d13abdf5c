"""numba CPU kernel of ROI point pooling (compiled on first use, cached on disk)."""

from __future__ import annotations

import math

import numba
import numpy as np

from apro3d.box_ops.inside import in_box_frame
from apro3d.box_ops.numba_threads import start_numba_threads

start_numba_threads()  # before any parallel kernel runs: keeps torch's thread count


@numba.njit(cache=True, inline="always")
def _inside(x, y, z, cx, cy, cz, hx, hy, hz, cosa, sina):
    # strict in x/y, inclusive in z, as the official roipoint_pool3d
    return in_box_frame(x, y, z, cx, cy, cz, hx, hy, hz, cosa, sina, True)[0]


@numba.njit(parallel=True, cache=True)
def pool_indices_cpu(xyz, frame_start, boxes, box_frame, num_samples, out_idx, out_count):
    """For every box, the indices of the first ``num_samples`` points inside it (in point order),
    repeated cyclically when fewer; the number of points inside.

    xyz: (N, 3) points sorted by frame; frame_start: (B + 1,) offsets; boxes: (R, 7) enlarged boxes;
    box_frame: (R,) frame of each box; out_idx: (R, num_samples) int64; out_count: (R,) int64.
    """
    n_boxes = boxes.shape[0]
    for r in numba.prange(n_boxes):
        b = box_frame[r]
        cx = np.float64(boxes[r, 0])
        cy = np.float64(boxes[r, 1])
        cz = np.float64(boxes[r, 2])
        hx = np.float64(boxes[r, 3]) / 2.0
        hy = np.float64(boxes[r, 4]) / 2.0
        hz = np.float64(boxes[r, 5]) / 2.0
        cosa = math.cos(np.float64(boxes[r, 6]))
        sina = math.sin(np.float64(boxes[r, 6]))
        # a point inside has |lx| < hx and |ly| < hy, so its BEV distance to the centre is below the
        # half diagonal (the rotation keeps lengths); points beyond it, padded far past rounding,
        # skip the exact test. Same result, most points of a frame rejected in 2 multiply-adds.
        reach2 = (hx * hx + hy * hy) * (1.0 + 1e-9) + 1e-12
        cnt = 0
        for j in range(frame_start[b], frame_start[b + 1]):
            dx = np.float64(xyz[j, 0]) - cx
            dy = np.float64(xyz[j, 1]) - cy
            if dx * dx + dy * dy > reach2:
                continue
            if _inside(
                np.float64(xyz[j, 0]),
                np.float64(xyz[j, 1]),
                np.float64(xyz[j, 2]),
                cx,
                cy,
                cz,
                hx,
                hy,
                hz,
                cosa,
                sina,
            ):
                if cnt < num_samples:
                    out_idx[r, cnt] = j
                cnt += 1
        out_count[r] = cnt
        if cnt == 0:
            for s in range(num_samples):
                out_idx[r, s] = 0
        else:
            for s in range(cnt, num_samples):
                out_idx[r, s] = out_idx[r, s % cnt]
