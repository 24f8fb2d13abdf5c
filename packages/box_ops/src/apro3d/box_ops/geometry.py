"""Elementwise box geometry: corners, rotations, the canonical box frame, angle wrapping.

Every function here is written once against the operations numpy and torch share, so numpy in
gives numpy out and torch in gives torch out on the same device, differentiable through autograd
(the refiner's corner loss and canonical transform back-propagate through ``corners`` and
``points_to_box_frame``). No numba: these are a handful of vectorised multiply-adds.

Box layout: ``(N, 7+)`` ``[x, y, z, dx, dy, dz, heading]``, LiDAR frame (x forward, y left, z up),
``(x, y, z)`` the box centre, ``dx`` the length along the heading, ``heading`` in radians
counter-clockwise from +x seen from above. Columns after the seventh (e.g. velocity) are carried.

Corner order (``corners``), in the box's own frame (x along the heading, y to its left, z up),
corner ``k`` sits at ``(sx, sy, sz) * (dx, dy, dz) / 2`` with::

    k    0   1   2   3   4   5   6   7
    sx  +1  +1  -1  -1  +1  +1  -1  -1
    sy  +1  -1  -1  +1  +1  -1  -1  +1
    sz  -1  -1  -1  -1  +1  +1  +1  +1

          7 -------- 4              front = +x (heading direction)
         /|         /|
        6 -------- 5 .              0-3: bottom face, 4-7: top face
        | |        | |              corner k + 4 is straight above corner k
        . 3 -------- 0
        |/         |/
        2 -------- 1

This is OpenPCDet's ``boxes_to_corners_3d`` order. The bottom face 0, 1, 2, 3 runs *clockwise*
seen from above; ``bev_corners`` instead returns the footprint counter-clockwise (0, 3, 2, 1 of
the above, i.e. front-left, rear-left, rear-right, front-right), the orientation polygon clipping
expects.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ._arrays import (
    check_array,
    check_boxes,
    check_same_kind,
    check_scalar_or_array,
    const_like,
    describe,
    is_torch,
    namespace,
)

__all__ = [
    "CORNER_SIGNS",
    "BEV_CORNER_SIGNS",
    "corners",
    "bev_corners",
    "rotate_points_z",
    "points_to_box_frame",
    "limit_period",
    "enlarge",
]

#: (8, 3) sign pattern of ``corners``: corner k = CORNER_SIGNS[k] * size / 2 in the box frame.
CORNER_SIGNS = np.array(
    [[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
     [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]],
    dtype=np.float64,
)
#: (4, 2) sign pattern of ``bev_corners``, counter-clockwise from the front-left corner.
BEV_CORNER_SIGNS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)


def _rotate_xy(x: Any, y: Any, cos: Any, sin: Any) -> tuple[Any, Any]:
    """Counter-clockwise rotation of (x, y) by the angle whose cosine/sine are given."""
    return x * cos - y * sin, x * sin + y * cos


def corners(boxes: Any) -> Any:
    """The 8 corners of each box, in the order of the module docstring.

    boxes: (N, 7+) float. Returns (N, 8, 3), same kind, dtype and device.
    """
    check_boxes(boxes, "boxes")
    xp = namespace(boxes)
    signs = const_like(CORNER_SIGNS * 0.5, boxes)  # (8, 3)
    local = boxes[:, None, 3:6] * signs[None]  # (N, 8, 3)
    heading = boxes[:, 6:7]
    x, y = _rotate_xy(local[..., 0], local[..., 1], xp.cos(heading), xp.sin(heading))
    return xp.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, 0:3]


def bev_corners(boxes: Any) -> Any:
    """The 4 bird's-eye-view footprint corners of each box, counter-clockwise seen from above.

    Order: front-left, rear-left, rear-right, front-right (``BEV_CORNER_SIGNS``), where front is
    +dx/2 along the heading and left is +dy/2. boxes: (N, 7+) float. Returns (N, 4, 2).
    """
    check_boxes(boxes, "boxes")
    xp = namespace(boxes)
    signs = const_like(BEV_CORNER_SIGNS * 0.5, boxes)  # (4, 2)
    local = boxes[:, None, 3:5] * signs[None]  # (N, 4, 2)
    heading = boxes[:, 6:7]
    x, y = _rotate_xy(local[..., 0], local[..., 1], xp.cos(heading), xp.sin(heading))
    return xp.stack([x, y], axis=-1) + boxes[:, None, 0:2]


def _angle_cos_sin(angles: Any, ref: Any, name: str, batch: int | None) -> tuple[Any, Any]:
    """cos/sin of ``angles`` shaped to broadcast over (batch, P) or (P,) points."""
    if isinstance(angles, (int, float, np.integer, np.floating)) and not isinstance(angles, bool):
        check_scalar_or_array(angles, name)
        if batch is not None:
            raise ValueError(f"{name}: expected an array of shape ({batch},) for points of shape "
                             f"({batch}, P, C), got the scalar {angles!r}")
        return math.cos(float(angles)), math.sin(float(angles))
    want = (batch,) if batch is not None else ()
    check_array(angles, name, want)
    check_same_kind(points=ref, **{name: angles})
    xp = namespace(angles)
    if batch is not None:
        angles = angles[:, None]
    return xp.cos(angles), xp.sin(angles)


def rotate_points_z(points: Any, angles: Any) -> Any:
    """Rotate points counter-clockwise about the z axis (through the origin).

    points (N, P, 3+) with angles (N,): group n rotated by angles[n];
    points (P, 3+) with a scalar angle (python float or 0-d array/tensor).
    Columns after the third are carried unchanged. Returns the shape of ``points``.
    """
    if getattr(points, "ndim", None) == 3:
        check_array(points, "points", (None, None, ">=3"))
        cos, sin = _angle_cos_sin(angles, points, "angles", points.shape[0])
    else:
        check_array(points, "points", (None, ">=3"))
        cos, sin = _angle_cos_sin(angles, points, "angles", None)
    xp = namespace(points)
    x, y = _rotate_xy(points[..., 0], points[..., 1], cos, sin)
    return xp.concatenate([xp.stack([x, y], axis=-1), points[..., 2:]], axis=-1)


def points_to_box_frame(points: Any, boxes: Any) -> Any:
    """Express points in boxes' canonical frames: subtract the centre, then rotate by −heading.

    In the result the box is axis-aligned at the origin, its length along +x: a point is inside
    iff ``|x| <= dx/2, |y| <= dy/2, |z| <= dz/2``. Broadcasting:

    - points (K, P, 3+), boxes (K, 7+)  -> (K, P, 3+): group k in box k's frame (pooled ROI points);
    - points (P, 3+),    boxes (M, 7+)  -> (M, P, 3+): every point in every box's frame;
    - points (P, 3+),    boxes (7+,)    -> (P, 3+): one box.

    Columns after the third are carried unchanged.
    """
    if getattr(boxes, "ndim", None) == 1:
        check_array(boxes, "boxes", (">=7",))
        check_boxes(boxes[None], "boxes")
        check_array(points, "points", (None, ">=3"))
        check_same_kind(points=points, boxes=boxes)
        return _to_frame(points[None], boxes[None])[0]
    check_boxes(boxes, "boxes")
    if getattr(points, "ndim", None) == 3:
        check_array(points, "points", (boxes.shape[0], None, ">=3"))
        check_same_kind(points=points, boxes=boxes)
        return _to_frame(points, boxes)
    if getattr(points, "ndim", None) == 2:
        check_array(points, "points", (None, ">=3"))
        check_same_kind(points=points, boxes=boxes)
        return _to_frame(points[None], boxes)
    raise ValueError(f"points: expected shape (K, P, >=3) or (P, >=3), got {describe(points)}")


def _to_frame(points: Any, boxes: Any) -> Any:
    """points (1 or K, P, C), boxes (K, 7+) -> (K, P, C)."""
    xp = namespace(points)
    heading = boxes[:, 6:7]
    shifted = points[..., 0:3] - boxes[:, None, 0:3]
    # rotating by −heading: cos(−h) = cos h, sin(−h) = −sin h
    x, y = _rotate_xy(shifted[..., 0], shifted[..., 1], xp.cos(heading), -xp.sin(heading))
    rest = points[..., 3:]
    if rest.shape[0] != shifted.shape[0]:
        rest = rest.expand(shifted.shape[0], *rest.shape[1:]) if is_torch(rest) else \
            np.broadcast_to(rest, (shifted.shape[0], *rest.shape[1:]))
    return xp.concatenate([xp.stack([x, y, shifted[..., 2]], axis=-1), rest], axis=-1)


def limit_period(val: Any, offset: float = 0.5, period: float = 2 * math.pi) -> Any:
    """Wrap angles into ``[-offset * period, (1 - offset) * period)``.

    ``val - floor(val / period + offset) * period`` (OpenPCDet's semantics): offset 0.5 gives
    ``[-period/2, period/2)``, offset 0 gives ``[0, period)``. val: any shape (or a python float).
    """
    check_scalar_or_array(val, "val")
    if not (isinstance(period, (int, float)) and period > 0 and math.isfinite(period)):
        raise ValueError(f"period: expected a positive finite number, got {period!r}")
    if not (isinstance(offset, (int, float)) and math.isfinite(offset)):
        raise ValueError(f"offset: expected a finite number, got {offset!r}")
    if isinstance(val, (int, float, np.integer, np.floating)):
        return float(val) - math.floor(float(val) / period + offset) * period
    xp = namespace(val)
    return val - xp.floor(val / period + offset) * period


def enlarge(boxes: Any, extra_xyz: Any) -> Any:
    """Grow each box's sizes by ``extra_xyz`` (added to dx, dy, dz, i.e. extra/2 per face).

    boxes: (N, 7+) float; extra_xyz: a scalar, (3,) per axis, or (N, 3) per box, same kind as
    boxes when an array. Centre, heading and extra columns are unchanged; the result's sizes must
    stay positive. Returns (N, 7+).
    """
    check_boxes(boxes, "boxes")
    xp = namespace(boxes)
    if isinstance(extra_xyz, (int, float, np.integer, np.floating)) and not isinstance(extra_xyz, bool):
        check_scalar_or_array(extra_xyz, "extra_xyz")
        sizes = boxes[:, 3:6] + float(extra_xyz)
    else:
        if getattr(extra_xyz, "ndim", None) == 2:
            check_array(extra_xyz, "extra_xyz", (boxes.shape[0], 3))
        else:
            check_array(extra_xyz, "extra_xyz", (3,))
        check_same_kind(boxes=boxes, extra_xyz=extra_xyz)
        sizes = boxes[:, 3:6] + (extra_xyz.to(boxes.dtype) if is_torch(extra_xyz)
                                 else extra_xyz.astype(boxes.dtype))
    out = xp.concatenate([boxes[:, 0:3], sizes, boxes[:, 6:]], axis=-1)
    if out.shape[0] and bool((sizes <= 0).any()):
        raise ValueError(f"extra_xyz: enlarging by {extra_xyz!r} makes a box size non-positive")
    return out
