"""The point-in-rotated-box test every kernel uses (``points_in_boxes``, ROI point pooling,
RoI-aware voxel pooling), on the CPU and — through ``cuda_launch.device_twin`` — on the GPU.

It is a scalar ``njit`` function inlined into the kernels, so it costs nothing over a hand copy.
The callers differ only in what they pass: the half sizes (``points_in_boxes`` grows them by a
margin, the RoI-aware pooling by OpenPCDet's 1e-5), and whether the x/y faces count as inside
(``strict_xy=False``: ``points_in_boxes``) or not (the official ROI poolings). The z faces always
count as inside.
"""

from __future__ import annotations

import numba

__all__ = ["in_box_frame"]


@numba.njit(cache=True, inline="always")
def in_box_frame(x, y, z, cx, cy, cz, hx, hy, hz, cosa, sina, strict_xy):
    """Whether point ``(x, y, z)`` lies in the box, and its coordinates in the box's frame.

    The box: centre ``(cx, cy, cz)``, half sizes ``(hx, hy, hz)``, heading given by its cosine and
    sine. Returns ``(inside, lx, ly, lz)``; ``lx, ly`` are 0 when the z test already failed. Call it
    with float64 scalars (the kernels widen their inputs first).
    """
    lz = z - cz
    if abs(lz) > hz:  # z first: the cheapest rejection
        return False, 0.0, 0.0, lz
    sx = x - cx
    sy = y - cy
    lx = sx * cosa + sy * sina
    ly = sy * cosa - sx * sina
    if strict_xy:
        return abs(lx) < hx and abs(ly) < hy, lx, ly, lz
    return abs(lx) <= hx and abs(ly) <= hy, lx, ly, lz
