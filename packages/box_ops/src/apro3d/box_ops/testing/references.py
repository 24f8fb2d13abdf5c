"""Slow, obviously-correct references for every op of ``apro3d.box_ops``, in float64.

Each reference is a plain loop over boxes (or points) that anyone can read in a minute; none of them
is fast, none is differentiable. They take numpy arrays or torch tensors (read as float64 numpy)
with the same arguments as the op they mirror, so ``assert_matches(op, reference, *args)`` works,
and return numpy arrays. Only numpy is needed: no hypothesis, no numba.

The conventions they fix are the ones a port of ``box_ops`` must match:

- **Box layout**: ``(N, >=7)`` ``[x, y, z, dx, dy, dz, heading, ...]`` in the LiDAR frame; columns
  after the seventh are ignored.
- **Heading**: radians counter-clockwise from +x seen from above; ``dx`` lies along the heading.
  A point ``p`` has box-frame coordinates ``R(-heading) (p - centre)``:
  ``lx = dx cos h + dy sin h``, ``ly = dy cos h - dx sin h`` (``dx, dy`` the offsets from the centre).
- **Gravity centre**: ``z`` is the middle of the box's height; the box spans
  ``[z - dz/2, z + dz/2]`` (not ``[z, z + dz]`` as KITTI's bottom-centred camera labels).
- **Faces are inside**: a point is in a box when ``|l| <= (size + extra) / 2`` on every axis.
- **IoU**: intersection over union of the footprints (BEV) or of the volumes (3D, BEV intersection
  times the overlap of the z extents); boxes that only touch have IoU 0; an empty union gives 0.
- **NMS**: candidates by descending score, equal scores by ascending index; a candidate is
  suppressed when its IoU with a kept box is strictly greater than the threshold; the result lists
  the kept indices in that order.
- **Point ops**: squared distances are ``dx*dx + dy*dy + dz*dz`` in float64; ties go to the lower
  point index; ball query is strict (``d² < r²``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "reference_iou_bev",
    "reference_iou_3d",
    "reference_iou_2d",
    "reference_intersection_area",
    "reference_nms",
    "reference_multiclass_nms",
    "reference_points_to_box_frame",
    "reference_points_in_boxes_mask",
    "reference_points_in_boxes",
    "reference_face_distance",
    "reference_squared_distances",
    "reference_farthest_point_sample",
    "reference_ball_query",
    "reference_group_points",
    "reference_three_nn",
    "reference_three_interpolate",
]


# ------------------------------------------------------------------------------------------------
# argument handling
# ------------------------------------------------------------------------------------------------
def _numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch tensor, without importing torch
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _float64(x: Any, name: str, shape: str, ndim: int, min_cols: int | None = None) -> np.ndarray:
    a = _numpy(x)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name}: expected a real-valued array {shape}, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if a.ndim != ndim or (min_cols is not None and a.shape[-1] < min_cols):
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(a.shape)}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: expected finite values")
    return a


def _boxes(x: Any, name: str) -> np.ndarray:
    b = _float64(x, name, "(N, >=7)", 2, 7)
    if (b[:, 3:6] < 0).any():
        raise ValueError(f"{name}: expected sizes >= 0, got {b[:, 3:6][(b[:, 3:6] < 0).any(axis=1)][0].tolist()}")
    return b


def _extra(extra: Any) -> np.ndarray:
    e = np.asarray(_numpy(extra), dtype=np.float64)
    if e.shape not in ((), (3,)) or not np.isfinite(e).all():
        raise ValueError(f"extra: expected a finite scalar or (3,) sizes, got {extra!r}")
    return np.broadcast_to(e, (3,))


# ------------------------------------------------------------------------------------------------
# IoU
# ------------------------------------------------------------------------------------------------
def _clip(polygon: list[tuple[float, float]], axis: int, sign: float, bound: float) -> list[tuple[float, float]]:
    """Sutherland-Hodgman: the part of a convex polygon where ``sign * p[axis] <= bound``.

    The inside test is inclusive, so an edge lying on the clipping line is kept (touching
    footprints give a degenerate polygon of zero area, not a crash)."""
    out: list[tuple[float, float]] = []
    n = len(polygon)
    for k in range(n):
        s, e = polygon[k - 1], polygon[k]
        ds, de = bound - sign * s[axis], bound - sign * e[axis]  # >= 0 inside
        if de >= 0:
            if ds < 0:
                t = ds / (ds - de)
                out.append((s[0] + t * (e[0] - s[0]), s[1] + t * (e[1] - s[1])))
            out.append(e)
        elif ds >= 0:
            t = ds / (ds - de)
            out.append((s[0] + t * (e[0] - s[0]), s[1] + t * (e[1] - s[1])))
    return out


def _shoelace(polygon: list[tuple[float, float]]) -> float:
    area = 0.0
    for k in range(len(polygon)):
        (x0, y0), (x1, y1) = polygon[k - 1], polygon[k]
        area += x0 * y1 - x1 * y0
    return 0.5 * abs(area)


def _intersection(a: list[float], b: list[float]) -> float:
    # footprints further apart than their half-diagonals cannot meet (saves the clipping)
    if math.hypot(b[0] - a[0], b[1] - a[1]) > 0.5 * (math.hypot(a[3], a[4]) + math.hypot(b[3], b[4])):
        return 0.0
    ca, sa = math.cos(a[6]), math.sin(a[6])
    ox, oy = b[0] - a[0], b[1] - a[1]
    cx, cy = ox * ca + oy * sa, oy * ca - ox * sa  # b's centre in a's frame
    rel = b[6] - a[6]
    c, s = math.cos(rel), math.sin(rel)
    hx, hy = b[3] / 2, b[4] / 2
    # counter-clockwise: front-left, rear-left, rear-right, front-right
    polygon = [(cx + c * lx - s * ly, cy + s * lx + c * ly)
               for lx, ly in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
    for axis, half in ((0, a[3] / 2), (1, a[4] / 2)):
        for sign in (1.0, -1.0):
            polygon = _clip(polygon, axis, sign, half)
            if len(polygon) < 3:
                return 0.0
    # rounding may leave a few ulps more than the smaller footprint
    return min(_shoelace(polygon), a[3] * a[4], b[3] * b[4])


def reference_intersection_area(a: Any, b: Any) -> float:
    """Area of the intersection of the footprints of two boxes ``a, b: (>=7,)``, in float64.

    Box ``b``'s four corners are expressed in box ``a``'s frame (centre subtracted, rotated by
    ``-heading_a``; the relative heading ``heading_b - heading_a`` is formed first so that nearly
    parallel edges stay nearly parallel), then clipped against ``a``'s four sides
    ``|x| <= dx_a / 2``, ``|y| <= dy_a / 2``; the area of what remains is the shoelace formula.
    """
    a = _float64(a, "a", "(>=7,)", 1, 7)
    b = _float64(b, "b", "(>=7,)", 1, 7)
    return _intersection(a[:7].tolist(), b[:7].tolist())


def _pairwise(a: Any, b: Any, use_z: bool) -> np.ndarray:
    a, b = _boxes(a, "a"), _boxes(b, "b")
    out = np.zeros((len(a), len(b)), dtype=np.float64)
    rows_b = b[:, :7].tolist()
    for i, ba in enumerate(a[:, :7].tolist()):
        for j, bb in enumerate(rows_b):
            inter = _intersection(ba, bb)
            size_a, size_b = ba[3] * ba[4], bb[3] * bb[4]
            if use_z:
                top = min(ba[2] + ba[5] / 2, bb[2] + bb[5] / 2)
                bottom = max(ba[2] - ba[5] / 2, bb[2] - bb[5] / 2)
                inter *= max(0.0, top - bottom)
                size_a, size_b = size_a * ba[5], size_b * bb[5]
            union = size_a + size_b - inter
            out[i, j] = inter / union if union > 0 else 0.0
    return out


def reference_iou_bev(a: Any, b: Any) -> np.ndarray:
    """(N, M) float64 BEV IoU of boxes ``a: (N, >=7)`` and ``b: (M, >=7)``.

    ``area(A ∩ B) / (dx_a dy_a + dx_b dy_b - area(A ∩ B))`` with the intersection from
    :func:`reference_intersection_area`. Heading counter-clockwise from +x, ``dx`` along it;
    ``z`` and ``dz`` play no part. Touching footprints give 0; an empty union gives 0.
    """
    return _pairwise(a, b, use_z=False)


def reference_iou_3d(a: Any, b: Any) -> np.ndarray:
    """(N, M) float64 3D IoU: BEV intersection area times the overlap of ``[z - dz/2, z + dz/2]``
    (``z`` at the box's centre of gravity), over ``V_a + V_b - intersection``."""
    return _pairwise(a, b, use_z=True)


def reference_iou_2d(a: Any, b: Any) -> np.ndarray:
    """(N, M) float64 IoU of axis-aligned image boxes ``(N, 4)`` ``[x1, y1, x2, y2]``; areas are
    ``(x2 - x1)(y2 - y1)`` (no "+1 pixel")."""
    a = _float64(a, "a", "(N, 4)", 2, 4)
    b = _float64(b, "b", "(M, 4)", 2, 4)
    out = np.zeros((len(a), len(b)), dtype=np.float64)
    for i, (ax1, ay1, ax2, ay2) in enumerate(a[:, :4].tolist()):
        for j, (bx1, by1, bx2, by2) in enumerate(b[:, :4].tolist()):
            w = max(0.0, min(ax2, bx2) - max(ax1, bx1))
            h = max(0.0, min(ay2, by2) - max(ay1, by1))
            inter = w * h
            union = (ax2 - ax1) * (ay2 - ay1) + (bx2 - bx1) * (by2 - by1) - inter
            out[i, j] = inter / union if union > 0 else 0.0
    return out


# ------------------------------------------------------------------------------------------------
# NMS
# ------------------------------------------------------------------------------------------------
def _check_size(value: Any, name: str) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0):
        raise ValueError(f"{name}: expected None or a non-negative int, got {value!r}")


def _greedy(iou: np.ndarray, scores: np.ndarray, threshold: float, pre: int | None, post: int | None) -> list[int]:
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    if pre is not None:
        order = order[:pre]
    keep: list[int] = []
    for i in order:
        if post is not None and len(keep) >= post:
            break
        if all(iou[k, i] <= threshold for k in keep):
            keep.append(i)
    return keep


def reference_nms(
    boxes: Any,
    scores: Any,
    iou_threshold: float,
    pre_max_size: int | None = None,
    post_max_size: int | None = None,
    *,
    iou: Any = None,
) -> np.ndarray:
    """Greedy BEV NMS: (K,) int64 kept indices.

    Candidates in descending score, equal scores by ascending index; only the first
    ``pre_max_size`` candidates take part; a candidate is dropped when its IoU with any box kept so
    far is ``> iou_threshold`` (strictly: IoU exactly at the threshold survives); stop after
    ``post_max_size`` kept. ``iou`` (N, N), if given, replaces :func:`reference_iou_bev` — to test
    the suppression logic apart from the IoU's rounding.
    """
    s = _float64(scores, "scores", "(N,)", 1)
    b = _boxes(boxes, "boxes")
    if len(b) != len(s):
        raise ValueError(f"scores: expected shape ({len(b)},), got {s.shape}")
    if not 0.0 <= float(iou_threshold) <= 1.0:
        raise ValueError(f"iou_threshold: expected a float in [0, 1], got {iou_threshold!r}")
    _check_size(pre_max_size, "pre_max_size")
    _check_size(post_max_size, "post_max_size")
    m = reference_iou_bev(b, b) if iou is None else _float64(iou, "iou", f"({len(b)}, {len(b)})", 2)
    return np.array(_greedy(m, s, float(iou_threshold), pre_max_size, post_max_size), dtype=np.int64)


def reference_multiclass_nms(
    boxes: Any,
    scores: Any,
    labels: Any,
    iou_threshold: float | Sequence[float],
    pre_max_size: int | None = None,
    post_max_size: int | None = None,
    score_threshold: float | None = None,
    *,
    iou: Any = None,
) -> np.ndarray:
    """Per-class greedy NMS: boxes of different labels never suppress each other.

    For each label: the boxes with ``score >= score_threshold`` (all when None), then
    :func:`reference_nms` with that class's threshold (``iou_threshold[label]`` for a sequence) and
    ``pre_max_size`` / ``post_max_size`` per class. The kept indices of all classes are listed by
    descending score, equal scores by ascending index.
    """
    b = _boxes(boxes, "boxes")
    s = _float64(scores, "scores", "(N,)", 1)
    lab = _numpy(labels)
    if lab.dtype.kind not in "iu" or lab.shape != s.shape:
        raise ValueError(f"labels: expected an integer array of shape {s.shape}, got {lab.dtype} {lab.shape}")
    m = reference_iou_bev(b, b) if iou is None else _float64(iou, "iou", f"({len(b)}, {len(b)})", 2)
    keep: list[int] = []
    for cls in np.unique(lab):
        chosen = (lab == cls) & ((s >= score_threshold) if score_threshold is not None else True)
        idx = np.nonzero(chosen)[0]
        t = float(iou_threshold) if np.isscalar(iou_threshold) else float(iou_threshold[int(cls)])
        local = _greedy(m[np.ix_(idx, idx)], s[idx], t, pre_max_size, post_max_size)
        keep.extend(idx[local].tolist())
    return np.array(sorted(keep, key=lambda i: (-s[i], i)), dtype=np.int64)


# ------------------------------------------------------------------------------------------------
# points in boxes
# ------------------------------------------------------------------------------------------------
def reference_points_to_box_frame(points: Any, boxes: Any) -> np.ndarray:
    """(P, M, 3) float64 coordinates of every point in every box's frame: centre subtracted, then
    ``lx = dx cos h + dy sin h``, ``ly = dy cos h - dx sin h``, ``lz = dz``."""
    p = _float64(points, "points", "(P, >=3)", 2, 3)[:, :3]
    b = _boxes(boxes, "boxes")
    out = np.empty((len(p), len(b), 3), dtype=np.float64)
    for j, box in enumerate(b):
        c, s = np.cos(box[6]), np.sin(box[6])
        d = p - box[:3]
        out[:, j, 0] = d[:, 0] * c + d[:, 1] * s
        out[:, j, 1] = d[:, 1] * c - d[:, 0] * s
        out[:, j, 2] = d[:, 2]
    return out


def reference_points_in_boxes_mask(points: Any, boxes: Any, extra: Any = 0.0) -> np.ndarray:
    """(P, M) bool: point ``p`` lies in box ``m`` — ``|local| <= (size + extra) / 2`` on every axis
    of the box frame (:func:`reference_points_to_box_frame`). Faces, edges and corners are inside.
    ``extra`` (scalar or (3,)) is added to the size, so each face moves out by ``extra / 2``."""
    local = reference_points_to_box_frame(points, boxes)
    b = _boxes(boxes, "boxes")
    half = (b[:, 3:6] + _extra(extra)) / 2
    if (half < 0).any():
        raise ValueError(f"extra: a margin of {_extra(extra).tolist()} makes a box size negative")
    return (np.abs(local) <= half[None]).all(axis=-1)


def reference_points_in_boxes(points: Any, boxes: Any, extra: Any = 0.0) -> np.ndarray:
    """(P,) int64: the lowest index of the boxes holding each point, -1 for none
    (:func:`reference_points_in_boxes_mask`'s convention)."""
    mask = reference_points_in_boxes_mask(points, boxes, extra)
    out = np.full(mask.shape[0], -1, dtype=np.int64)
    for p in range(mask.shape[0]):
        hits = np.nonzero(mask[p])[0]
        if len(hits):
            out[p] = hits[0]
    return out


def reference_face_distance(points: Any, boxes: Any, extra: Any = 0.0) -> np.ndarray:
    """(P, M) float64: how far each point lies from the nearest face *plane* of each box,
    ``min over axes of | |local| - half |``. Tests whose transform rounds use it to leave out the
    points within rounding of a face."""
    local = reference_points_to_box_frame(points, boxes)
    half = (_boxes(boxes, "boxes")[:, 3:6] + _extra(extra)) / 2
    return np.abs(np.abs(local) - half[None]).min(axis=-1) if local.size else np.zeros(local.shape[:2])


# ------------------------------------------------------------------------------------------------
# point-cloud operators (batched: xyz (B, N, 3), features (B, C, N))
# ------------------------------------------------------------------------------------------------
def reference_squared_distances(points: Any, p: Any) -> np.ndarray:
    """(N,) float64 ``dx*dx + dy*dy + dz*dz`` from each of ``points (N, 3)`` to ``p (3,)`` — the
    formula every point op uses, so that integer results (indices, counts) compare exactly."""
    q = _numpy(points).astype(np.float64)[:, :3] - _numpy(p).astype(np.float64)[:3]
    return q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]


def _clouds(x: Any, name: str) -> np.ndarray:
    return _float64(x, name, "(B, N, 3)", 3, 3)


def reference_farthest_point_sample(xyz: Any, num_samples: int) -> np.ndarray:
    """(B, S) int64 greedy farthest point sampling: the first pick is index 0; each next pick has
    the largest squared distance to its nearest earlier pick, the lowest index among equals (so
    after every distinct location is taken, the picks are index 0)."""
    clouds = _clouds(xyz, "xyz")
    out = np.zeros((clouds.shape[0], num_samples), dtype=np.int64)
    for f, cloud in enumerate(clouds):
        dist = np.full(len(cloud), np.inf)
        pick = 0
        for t in range(num_samples):
            out[f, t] = pick
            dist = np.minimum(dist, reference_squared_distances(cloud, cloud[pick]))
            pick = int(np.argmax(dist))  # argmax returns the first of equal maxima
    return out


def reference_ball_query(xyz: Any, centers: Any, radius: float, num_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """``idx (B, S, K)`` int64 and ``count (B, S)`` int64: for each centre, the first ``K`` points
    in index order with squared distance ``< radius**2`` (strict); slots after ``count`` repeat the
    first hit; rows with no hit are all 0."""
    clouds, cs = _clouds(xyz, "xyz"), _clouds(centers, "centers")
    k = num_samples
    idx = np.zeros((cs.shape[0], cs.shape[1], k), dtype=np.int64)
    count = np.zeros(cs.shape[:2], dtype=np.int64)
    r2 = np.float64(radius) ** 2
    for f in range(cs.shape[0]):
        for q, c in enumerate(cs[f]):
            hits = np.nonzero(reference_squared_distances(clouds[f], c) < r2)[0][:k]
            count[f, q] = len(hits)
            if len(hits):
                idx[f, q, :] = hits[0]
                idx[f, q, : len(hits)] = hits
    return idx, count


def reference_group_points(features: Any, idx: Any) -> np.ndarray:
    """(B, C, S, K): ``features[b, :, idx[b, s, k]]``, one gather at a time, in the features' dtype."""
    f, i = _numpy(features), _numpy(idx)
    out = np.zeros((f.shape[0], f.shape[1], *i.shape[1:]), dtype=f.dtype)
    for b in range(i.shape[0]):
        for s in range(i.shape[1]):
            for k in range(i.shape[2]):
                out[b, :, s, k] = f[b, :, int(i[b, s, k])]
    return out


def reference_three_nn(unknown: Any, known: Any) -> tuple[np.ndarray, np.ndarray]:
    """``dist (B, n, 3)``, ``idx (B, n, 3)`` int64: the three nearest known points of each unknown
    point, ascending squared distance, equal distances by ascending index; ``dist`` is the float64
    square root rounded once to the input dtype."""
    u_in = _numpy(unknown)
    u, k = _clouds(unknown, "unknown"), _clouds(known, "known")
    if k.shape[1] < 3:
        raise ValueError(f"known: expected at least 3 points, got {k.shape[1]}")
    dist = np.zeros((*u.shape[:2], 3), dtype=np.float64)
    idx = np.zeros((*u.shape[:2], 3), dtype=np.int64)
    for b in range(u.shape[0]):
        for q, p in enumerate(u[b]):
            d2 = reference_squared_distances(k[b], p)
            order = np.argsort(d2, kind="stable")[:3]  # stable: equal distances by index
            idx[b, q] = order
            dist[b, q] = np.sqrt(d2[order])
    out_dtype = u_in.dtype if u_in.dtype.kind == "f" else np.float64
    return dist.astype(out_dtype), idx


def reference_three_interpolate(features: Any, idx: Any, weight: Any) -> np.ndarray:
    """(B, C, n) float64 ``sum_j weight[b, i, j] * features[b, :, idx[b, i, j]]``."""
    f = _numpy(features).astype(np.float64)
    i, w = _numpy(idx), _numpy(weight).astype(np.float64)
    out = np.zeros((f.shape[0], f.shape[1], i.shape[1]), dtype=np.float64)
    for b in range(i.shape[0]):
        for q in range(i.shape[1]):
            for j in range(i.shape[2]):
                out[b, :, q] += w[b, q, j] * f[b, :, int(i[b, q, j])]
    return out
