"""Benchmark of apro3d.box_ops against shapely and plain numpy, on realistic KITTI-like scenes.

    .venv/bin/python benchmarks/box_ops.py [--runs 7] [--seed 0]

Scenes: 25 car-sized ground-truth boxes in the KITTI range x in [0, 70.4], y in [-40, 40];
proposals are the GT boxes with noise (centre sigma 0.6 m, sizes ±15 %, heading sigma 0.3 rad)
plus 10 % uniform background proposals; scores fall with the amount of noise. Each entry is the
median wall time of ``--runs`` calls (after one warm-up call that also compiles the numba kernels);
baselines whose single call takes over a second are timed over 3 calls.
"ours (1 thread)" runs with ``numba.set_num_threads(1)``, "ours (all cores)" with every core.

Before timing, every result of ours is checked against the slow baselines (shapely / numpy):
IoU within 1e-6, NMS and points-in-boxes exactly equal; a mismatch aborts the benchmark.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
import shapely
from _timing import median_ms, one_and_all_threads

from apro3d.box_ops import iou_3d, iou_bev, nms_bev, points_in_boxes

X_RANGE = (0.0, 70.4)
Y_RANGE = (-40.0, 40.0)


# ------------------------------------------------------------------------------------------------
# scenes
# ------------------------------------------------------------------------------------------------
def gt_boxes(rng: np.random.Generator, n: int = 25) -> np.ndarray:
    b = np.zeros((n, 7))
    b[:, 0] = rng.uniform(*X_RANGE, n)
    b[:, 1] = rng.uniform(*Y_RANGE, n)
    b[:, 2] = rng.normal(-1.0, 0.2, n)
    b[:, 3] = rng.normal(3.9, 0.3, n)
    b[:, 4] = rng.normal(1.6, 0.1, n)
    b[:, 5] = rng.normal(1.56, 0.1, n)
    b[:, 6] = rng.uniform(-np.pi, np.pi, n)
    return b


def proposals(rng: np.random.Generator, gt: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    n_bg = n // 10
    n_fg = n - n_bg
    src = gt[rng.integers(0, len(gt), n_fg)]
    noise = rng.normal(size=(n_fg, 4))
    fg = src.copy()
    fg[:, 0:2] += 0.6 * noise[:, 0:2]
    fg[:, 2] += 0.2 * rng.normal(size=n_fg)
    fg[:, 3:6] *= rng.uniform(0.85, 1.15, (n_fg, 3))
    fg[:, 6] += 0.3 * noise[:, 3]
    bg = gt_boxes(rng, n_bg)
    boxes = np.concatenate([fg, bg])
    dist = np.concatenate([np.linalg.norm(noise, axis=1), rng.uniform(2.0, 4.0, n_bg)])
    scores = 1.0 / (1.0 + dist) + 0.01 * rng.uniform(size=n)
    return boxes, scores


def scene_points(rng: np.random.Generator, gt: np.ndarray, n: int = 120_000) -> np.ndarray:
    """A ground plane over the range plus ~30 % of the points on the GT boxes."""
    n_obj = int(0.3 * n)
    pts = np.empty((n, 4))
    pts[: n - n_obj, 0] = rng.uniform(*X_RANGE, n - n_obj)
    pts[: n - n_obj, 1] = rng.uniform(*Y_RANGE, n - n_obj)
    pts[: n - n_obj, 2] = rng.normal(-1.7, 0.1, n - n_obj)
    k = rng.integers(0, len(gt), n_obj)
    local = rng.uniform(-0.55, 0.55, (n_obj, 3)) * gt[k, 3:6]
    c, s = np.cos(gt[k, 6]), np.sin(gt[k, 6])
    pts[n - n_obj:, 0] = gt[k, 0] + c * local[:, 0] - s * local[:, 1]
    pts[n - n_obj:, 1] = gt[k, 1] + s * local[:, 0] + c * local[:, 1]
    pts[n - n_obj:, 2] = gt[k, 2] + local[:, 2]
    pts[:, 3] = rng.uniform(size=n)
    return pts


# ------------------------------------------------------------------------------------------------
# baselines
# ------------------------------------------------------------------------------------------------
def bev_corners_np(b: np.ndarray) -> np.ndarray:
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    hx, hy = b[:, 3] / 2, b[:, 4] / 2
    sx = np.array([1, -1, -1, 1])
    sy = np.array([1, 1, -1, -1])
    lx = sx[None] * hx[:, None]
    ly = sy[None] * hy[:, None]
    x = b[:, 0, None] + c[:, None] * lx - s[:, None] * ly
    y = b[:, 1, None] + s[:, None] * lx + c[:, None] * ly
    return np.stack([x, y], axis=-1)  # (N, 4, 2), counter-clockwise


def polygons(b: np.ndarray) -> np.ndarray:
    return shapely.polygons(bev_corners_np(b))


def shapely_inter_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection areas with shapely used well: an STRtree finds the candidate pairs."""
    pa, pb = polygons(a), polygons(b)
    tree = shapely.STRtree(pb)
    ia, ib = tree.query(pa, predicate="intersects")
    inter = np.zeros((len(a), len(b)))
    inter[ia, ib] = shapely.area(shapely.intersection(pa[ia], pb[ib]))
    return inter


def shapely_iou_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = shapely_inter_bev(a, b)
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    return inter / (area_a[:, None] + area_b[None, :] - inter)


def shapely_iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = shapely_inter_bev(a, b)
    top = np.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
    bot = np.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2)
    inter = inter * np.clip(top - bot, 0, None)
    va, vb = a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5]
    return inter / (va[:, None] + vb[None, :] - inter)


def _clipped_edge_integral(p0, p1, q_corners):
    """Green's-theorem contribution of segments p0->p1 clipped to convex CCW quads (Cyrus-Beck).

    p0, p1: (P, 2); q_corners: (P, 4, 2). Returns (P,) sum of 0.5 * (start x end) of the inside part.
    """
    t0 = np.zeros(len(p0))
    t1 = np.ones(len(p0))
    d = p1 - p0
    empty = np.zeros(len(p0), dtype=bool)
    for k in range(4):
        e0 = q_corners[:, k]
        e1 = q_corners[:, (k + 1) % 4]
        nrm = np.stack([e1[:, 1] - e0[:, 1], e0[:, 0] - e1[:, 0]], axis=1)  # outward for CCW
        num = np.einsum("pi,pi->p", nrm, e0 - p0)
        den = np.einsum("pi,pi->p", nrm, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        t1 = np.where(den > 0, np.minimum(t1, t), t1)
        t0 = np.where(den < 0, np.maximum(t0, t), t0)
        empty |= (den == 0) & (num < 0)
    ok = (~empty) & (t1 > t0)
    s = p0 + t0[:, None] * d
    e = p0 + t1[:, None] * d
    return np.where(ok, 0.5 * (s[:, 0] * e[:, 1] - s[:, 1] * e[:, 0]), 0.0)


def numpy_inter_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vectorised numpy: bounding-circle pruning, then the boundary integral of A ∩ B."""
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    d2 = (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2
    ii, jj = np.nonzero(d2 < (ra[:, None] + rb[None, :]) ** 2)
    out = np.zeros((len(a), len(b)))
    if len(ii) == 0:
        return out
    # Work relative to a's centre so that the integrals keep their digits.
    ca = bev_corners_np(a)[ii] - a[ii, None, 0:2]
    cb = bev_corners_np(b)[jj] - a[ii, None, 0:2]
    total = np.zeros(len(ii))
    for k in range(4):
        total += _clipped_edge_integral(ca[:, k], ca[:, (k + 1) % 4], cb)
        total += _clipped_edge_integral(cb[:, k], cb[:, (k + 1) % 4], ca)
    out[ii, jj] = np.clip(total, 0, None)
    return out


def numpy_iou_bev(a, b):
    inter = numpy_inter_bev(a, b)
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    return inter / (area_a[:, None] + area_b[None, :] - inter)


def numpy_iou_3d(a, b):
    inter = numpy_inter_bev(a, b)
    top = np.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
    bot = np.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2)
    inter = inter * np.clip(top - bot, 0, None)
    va, vb = a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5]
    return inter / (va[:, None] + vb[None, :] - inter)


def greedy_nms(iou_row, boxes, scores, thr, pre, post):
    """Greedy NMS where ``iou_row(box, rest)`` gives the IoU of one box with the remaining ones."""
    order = np.argsort(-scores, kind="stable")[:pre]
    sb = boxes[order]
    alive = np.arange(len(order))
    keep = []
    while len(alive) and len(keep) < post:
        i = alive[0]
        keep.append(i)
        rest = alive[1:]
        if len(rest) == 0:
            break
        iou = iou_row(sb[i : i + 1], sb[rest])[0]
        alive = rest[iou <= thr]
    return order[np.array(keep, dtype=np.int64)]


def shapely_nms(boxes, scores, thr, pre, post):
    """Greedy NMS with an STRtree over the candidates: each kept box is intersected only with the
    still-alive candidates whose polygons touch it."""
    order = np.argsort(-scores, kind="stable")[:pre]
    sb = boxes[order]
    polys = polygons(sb)
    area = sb[:, 3] * sb[:, 4]
    tree = shapely.STRtree(polys)
    alive = np.ones(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if not alive[i]:
            continue
        keep.append(i)
        if len(keep) == post:
            break
        cand = tree.query(polys[i], predicate="intersects")
        cand = cand[(cand > i) & alive[cand]]
        inter = shapely.area(shapely.intersection(polys[i], polys[cand]))
        alive[cand[inter / (area[i] + area[cand] - inter) > thr]] = False
    return order[np.array(keep, dtype=np.int64)]


def numpy_points_in_boxes(points, boxes):
    """Brute force: every point in every box's frame, first containing box wins."""
    out = np.full(len(points), -1, dtype=np.int64)
    for j in range(len(boxes) - 1, -1, -1):
        b = boxes[j]
        dx = points[:, 0] - b[0]
        dy = points[:, 1] - b[1]
        c, s = np.cos(b[6]), np.sin(b[6])
        lx = c * dx + s * dy
        ly = -s * dx + c * dy
        inside = (np.abs(lx) <= b[3] / 2) & (np.abs(ly) <= b[4] / 2)
        inside &= np.abs(points[:, 2] - b[2]) <= b[5] / 2
        out[inside] = j
    return out


def shapely_points_in_boxes(points, boxes):
    out = np.full(len(points), -1, dtype=np.int64)
    polys = polygons(boxes)
    shapely.prepare(polys)
    for j in range(len(boxes) - 1, -1, -1):
        b = boxes[j]
        inside = shapely.intersects_xy(polys[j], points[:, 0], points[:, 1])
        inside &= np.abs(points[:, 2] - b[2]) <= b[5] / 2
        out[inside] = j
    return out


# ------------------------------------------------------------------------------------------------
# timing
# ------------------------------------------------------------------------------------------------
def fmt(ms: float | None) -> str:
    if ms is None:
        return "–"
    return f"{ms:.3f}" if ms < 1 else f"{ms:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    runs = max(args.runs, 1)
    rng = np.random.default_rng(args.seed)
    gt = gt_boxes(rng)
    rows = []

    def add(name, ours, shapely_fn, numpy_fn, target):
        one, allc = one_and_all_threads(ours, runs)
        base = []
        for fn in (shapely_fn, numpy_fn):
            t = time.perf_counter()
            fn()
            slow = time.perf_counter() - t > 1.0
            base.append(median_ms(fn, min(runs, 3) if slow else runs))
        rows.append((name, one, allc, base[0], base[1], target))

    # IoU ------------------------------------------------------------------------------------------
    for n, m, target in ((512, 30, "≤ 0.3"), (2000, 2000, "≤ 20")):
        a, _ = proposals(rng, gt, n)
        # 512 x 30: proposals against the frame's GT boxes; 2000 x 2000: proposals against proposals
        b = np.concatenate([gt, gt_boxes(rng, m - len(gt))]) if m < 100 else proposals(rng, gt, m)[0]
        ref = shapely_iou_bev(a, b)
        np.testing.assert_allclose(iou_bev(a, b), ref, atol=1e-6)
        np.testing.assert_allclose(numpy_iou_bev(a, b), ref, atol=1e-6)
        add(f"iou_bev {n}×{m}", lambda a=a, b=b: iou_bev(a, b), lambda a=a, b=b: shapely_iou_bev(a, b),
            lambda a=a, b=b: numpy_iou_bev(a, b), target)
    a, _ = proposals(rng, gt, 512)
    b = np.concatenate([gt, gt_boxes(rng, 5)])
    np.testing.assert_allclose(iou_3d(a, b), shapely_iou_3d(a, b), atol=1e-6)
    add("iou_3d 512×30", lambda: iou_3d(a, b), lambda: shapely_iou_3d(a, b), lambda: numpy_iou_3d(a, b), "–")

    # NMS ------------------------------------------------------------------------------------------
    for n, post, thr, target in ((9000, 512, 0.8, "≤ 20"), (1024, 100, 0.7, "≤ 1")):
        boxes, scores = proposals(rng, gt, n)
        ours = nms_bev(boxes, scores, thr, post_max_size=post)
        ref = greedy_nms(numpy_iou_bev, boxes, scores, thr, n, post)
        ref_s = shapely_nms(boxes, scores, thr, n, post)
        if not (np.array_equal(ours, ref) and np.array_equal(ours, ref_s)):
            raise SystemExit(f"nms {n}->{post}: ours and the baselines disagree")
        add(f"nms_bev {n}→{post} @ {thr}",
            lambda b=boxes, s=scores, t=thr, p=post: nms_bev(b, s, t, post_max_size=p),
            lambda b=boxes, s=scores, t=thr, p=post, n=n: shapely_nms(b, s, t, n, p),
            lambda b=boxes, s=scores, t=thr, p=post, n=n: greedy_nms(numpy_iou_bev, b, s, t, n, p), target)

    # points in boxes ------------------------------------------------------------------------------
    pts = scene_points(rng, gt)
    for m, target in ((100, "≤ 8"), (512, "≤ 30")):
        boxes, _ = proposals(rng, gt, m)
        ours = points_in_boxes(pts, boxes)
        ref = numpy_points_in_boxes(pts, boxes)
        if not np.array_equal(ours, ref):
            raise SystemExit(f"points_in_boxes 120k×{m}: ours and the numpy baseline disagree")
        add(f"points_in_boxes 120k×{m}", lambda b=boxes: points_in_boxes(pts, b),
            lambda b=boxes: shapely_points_in_boxes(pts, b), lambda b=boxes: numpy_points_in_boxes(pts, b),
            target)

    cores = numba.config.NUMBA_NUM_THREADS
    print(f"median of {runs} runs (baselines slower than 1 s: 3 runs), milliseconds; "
          f"all cores = {cores} numba threads\n")
    print(f"| op | ours (1 thread) | ours ({cores} threads) | shapely | numpy | target (all cores) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, one, allc, shp, npy, target in rows:
        print(f"| {name} | {fmt(one)} | {fmt(allc)} | {fmt(shp)} | {fmt(npy)} | {target} |")


if __name__ == "__main__":
    main()
