"""apro3d.box_ops.testing itself: each reference against an independent one, the strategies keep
their promises, wrong ops are caught within hypothesis' default budget, and the import stays clean.

Independent oracles: shapely polygons in float64 (BEV), trimesh box meshes intersected as
half-spaces with scipy (3D; trimesh's own boolean needs an engine we do not ship), the face planes
of trimesh boxes (points in boxes), scipy's KD-tree and distance matrices (point ops).
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
import trimesh
from hypothesis import HealthCheck, Phase, example, find, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection, cKDTree
from scipy.spatial.distance import cdist

from apro3d.box_ops import iou_3d, iou_bev, points_in_boxes_mask
from apro3d.box_ops.testing import (
    DEGENERATE_CASES,
    assert_matches,
    box_pairs,
    boxes,
    point_clouds,
    reference_ball_query,
    reference_face_distance,
    reference_farthest_point_sample,
    reference_group_points,
    reference_iou_3d,
    reference_iou_bev,
    reference_nms,
    reference_points_in_boxes,
    reference_points_in_boxes_mask,
    reference_points_to_box_frame,
    reference_three_interpolate,
    reference_three_nn,
    scenes,
)

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
README = Path(__file__).resolve().parents[1] / "README.md"


# ------------------------------------------------------------------------------------------------
# independent oracles
# ------------------------------------------------------------------------------------------------
def shapely_polygon(box, origin) -> shapely.Polygon:
    """Footprint as a shapely polygon, expressed relative to ``origin`` (a translation)."""
    x, y, _, dx, dy, _, h = (float(v) for v in box[:7])
    c, s = math.cos(h), math.sin(h)
    pts = []
    for lx, ly in ((dx / 2, dy / 2), (-dx / 2, dy / 2), (-dx / 2, -dy / 2), (dx / 2, -dy / 2)):
        pts.append((x - origin[0] + c * lx - s * ly, y - origin[1] + s * lx + c * ly))
    return shapely.Polygon(pts)


def shapely_iou_bev(a, b) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    out = np.zeros((len(a), len(b)))
    for i, ba in enumerate(a):
        pa = shapely_polygon(ba, ba[:2])
        for j, bb in enumerate(b):
            pb = shapely_polygon(bb, ba[:2])
            inter = pa.intersection(pb).area
            out[i, j] = inter / (pa.area + pb.area - inter)
    return out


def box_mesh(box, origin=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    x, y, z, dx, dy, dz, h = (float(v) for v in box[:7])
    transform = trimesh.transformations.rotation_matrix(h, (0, 0, 1))
    transform[:3, 3] = (x - origin[0], y - origin[1], z - origin[2])
    return trimesh.creation.box(extents=(dx, dy, dz), transform=transform)


def convex_intersection_volume(m1: trimesh.Trimesh, m2: trimesh.Trimesh) -> float:
    """Volume of the intersection of two convex meshes: their face planes as half-spaces."""
    planes = []
    for m in (m1, m2):
        for normal, origin in zip(m.facets_normal, m.facets_origin, strict=True):
            planes.append(np.concatenate([normal, [-normal @ origin]]))
    hs = np.array(planes)  # A x + b <= 0
    norms = np.linalg.norm(hs[:, :3], axis=1)
    # Chebyshev centre: the deepest interior point (max r with A x + r |A| <= -b).
    res = linprog(c=[0, 0, 0, -1], A_ub=np.c_[hs[:, :3], norms], b_ub=-hs[:, 3],
                  bounds=[(None, None)] * 3 + [(0, None)], method="highs")
    if res.status != 0 or res.x[3] < 1e-7:
        return 0.0
    inter = HalfspaceIntersection(hs, res.x[:3])
    return ConvexHull(inter.intersections).volume


def mesh_iou_3d(a, b) -> np.ndarray:
    out = np.zeros((len(a), len(b)))
    for i, ba in enumerate(a):
        ma = box_mesh(ba, ba[:3])
        for j, bb in enumerate(b):
            mb = box_mesh(bb, ba[:3])
            inter = convex_intersection_volume(ma, mb)
            out[i, j] = inter / (ma.volume + mb.volume - inter)
    return out


def face_plane_mask(points, boxes) -> tuple[np.ndarray, np.ndarray]:
    """(P, M) containment from the twelve triangles of each trimesh box (their planes by cross
    products of the transformed vertices: n . (p - v0) <= 0), and the distance to the nearest plane,
    so that points within rounding of a face can be left out. (trimesh's ``facets_normal`` snaps
    nearly axis-aligned normals, hence the planes from the vertices.)"""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    inside = np.zeros((len(p), len(boxes)), dtype=bool)
    margin = np.zeros((len(p), len(boxes)))
    for j, b in enumerate(np.asarray(boxes, dtype=np.float64)):
        tri = box_mesh(b, b[:3]).triangles  # about the box centre, then the points moved alike
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        side = np.einsum("ptk,tk->pt", (p - b[:3])[:, None, :] - tri[None, :, 0], n)
        inside[:, j] = (side <= 0).all(axis=1)
        margin[:, j] = np.abs(side).min(axis=1)
    return inside, margin


# ------------------------------------------------------------------------------------------------
# the references against the oracles
# ------------------------------------------------------------------------------------------------
def test_reference_iou_bev_matches_shapely_random_scene():
    rng = np.random.default_rng(0)
    a = np.c_[rng.uniform(-8, 8, (40, 2)), rng.uniform(-1, 1, 40), rng.uniform(0.5, 5, (40, 3)),
              rng.uniform(-4, 4, 40)]
    ref = reference_iou_bev(a, a[::-1])
    assert (ref > 0).mean() > 0.1
    np.testing.assert_allclose(ref, shapely_iou_bev(a, a[::-1]), rtol=0, atol=1e-12)


@SETTINGS
@given(b=boxes(count=(1, 6), degenerate=True), layout=st.sampled_from(["scattered", "clustered"]))
def test_reference_iou_bev_matches_shapely_degenerate_boxes(b, layout):
    np.testing.assert_allclose(reference_iou_bev(b, b), shapely_iou_bev(b, b), rtol=0, atol=1e-9)


@SETTINGS
@given(pair=box_pairs(degenerate=True))
def test_reference_iou_bev_matches_shapely_pairs(pair):
    a, b = pair[0][None], pair[1][None]
    np.testing.assert_allclose(reference_iou_bev(a, b), shapely_iou_bev(a, b), rtol=0, atol=1e-9)


def test_reference_iou_by_hand():
    a = np.array([[0, 0, 0, 3, 1, 1, 0]], float)
    b = np.array([[1, 0, 0, 3, 1, 1, 0]], float)  # overlap 2 of union 4
    assert reference_iou_bev(a, b)[0, 0] == pytest.approx(0.5, abs=1e-15)
    sq = np.array([[0, 0, 0, 2, 2, 1, 0]], float)
    turned = np.array([[0, 0, 0, 2, 2, 1, math.pi / 4]], float)
    inter = 8 * (math.sqrt(2) - 1)  # the regular octagon
    assert reference_iou_bev(sq, turned)[0, 0] == pytest.approx(inter / (8 - inter), abs=1e-15)
    up = np.array([[0, 0, 1, 2, 2, 2, 0]], float)  # half the height: 4 / (8 + 8 - 4)
    assert reference_iou_3d(np.array([[0, 0, 0, 2, 2, 2, 0.0]]), up)[0, 0] == pytest.approx(1 / 3, abs=1e-15)
    touching = np.array([[2, 0, 0, 2, 2, 1, 0]], float)
    assert reference_iou_bev(sq, touching)[0, 0] == 0.0
    flat = np.array([[0, 0, 0, 0, 0, 1, 0]], float)  # an empty union gives 0, not NaN
    assert reference_iou_bev(flat, flat)[0, 0] == 0.0


def test_oracle_box_mesh_volume():
    box = np.array([1, 2, 3, 4, 2, 1.5, 0.7])
    assert box_mesh(box).volume == pytest.approx(12.0)
    assert convex_intersection_volume(box_mesh(box), box_mesh(box)) == pytest.approx(12.0)


@settings(max_examples=25, deadline=None)
@given(pair=box_pairs(degenerate=["touching", "nested", "identical", "near_parallel", "wrap_heading"]))
def test_reference_iou_3d_matches_mesh_half_spaces(pair):
    a, b = pair[0][None], pair[1][None]
    if min(a[0, 3:6].min(), b[0, 3:6].min()) / max(a[0, 3:6].max(), b[0, 3:6].max()) < 1e-3:
        # the half-space solver's own tolerance is too coarse for 1 cm against 50 m
        b[0, 3:6] = np.maximum(b[0, 3:6], 0.05 * a[0, 3:6].max())
    np.testing.assert_allclose(reference_iou_3d(a, b), mesh_iou_3d(a, b), rtol=0, atol=1e-6)


@SETTINGS
@given(scene=scenes())
def test_reference_points_in_boxes_matches_face_planes(scene):
    ref = reference_points_in_boxes_mask(scene.points, scene.boxes)
    planes, margin = face_plane_mask(scene.points, scene.boxes)
    clear = margin > 1e-9 * (1 + np.abs(scene.points[:, None, :3]).max(axis=-1))
    np.testing.assert_array_equal(ref[clear], planes[clear])
    first = reference_points_in_boxes(scene.points, scene.boxes)
    np.testing.assert_array_equal(first, [row.argmax() if row.any() else -1 for row in ref])


def test_reference_points_on_faces_edges_corners_are_inside():
    # dyadic axis-aligned boxes: every coordinate below is exact
    boxes_ = np.array([[1.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.0], [-3.25, 0.5, 0.25, 0.5, 1.0, 2.0, 0.0]])
    for extra in (0.0, 0.5, (0.5, 0.25, 1.0)):
        for j, b in enumerate(boxes_):
            half = (b[3:6] + np.asarray(extra)) / 2
            signs = np.stack(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij"), -1).reshape(-1, 3)
            on = b[:3] + signs * half
            out = on + (signs != 0) * np.sign(signs) * 2.0**-40  # a hair outside every face it is on
            assert reference_points_in_boxes_mask(on, boxes_, extra)[:, j].all()
            assert not reference_points_in_boxes_mask(out[(signs != 0).any(1)], boxes_[j:j + 1], extra).any()
    # faces exactly at the distance the face-distance helper reports
    assert reference_face_distance(np.array([[3.0, 2.0, -1.0]]), boxes_[:1])[0, 0] == 0.0


@SETTINGS
@given(b=boxes(count=(0, 25), layout="clustered", size=(0.5, 5.0), degenerate=True),
       coarse=st.integers(1, 5), thr=st.sampled_from([0.0, 0.1, 0.5, 0.7, 1.0]) | st.floats(0, 1),
       pre=st.none() | st.integers(0, 30), post=st.none() | st.integers(0, 30), seed=st.integers(0, 2**32 - 1))
def test_reference_nms_is_greedy_nms(b, coarse, thr, pre, post, seed):
    """Greedy NMS is the one list where every candidate, in rank order, is kept exactly when no
    earlier kept box overlaps it above the threshold; checked on shapely's IoU."""
    scores = np.random.default_rng(seed).integers(0, coarse, len(b)).astype(np.float64)  # ties common
    kept = reference_nms(b, scores, thr, pre, post)
    iou = shapely_iou_bev(b, b) if len(b) else np.zeros((0, 0))
    if np.any(np.abs(iou - thr) < 1e-9):
        return  # rounding decides; the two IoUs may fall on either side
    rank = sorted(range(len(b)), key=lambda i: (scores[i], -i), reverse=True)[: pre if pre is not None else None]
    assert list(kept) == [i for i in rank if i in set(kept.tolist())]  # in rank order
    if post is not None:
        assert len(kept) <= post
    for pos, i in enumerate(rank):
        earlier = [k for k in kept.tolist() if rank.index(k) < pos]
        if post is not None and len(earlier) >= post:
            assert i not in kept
            continue
        assert (i in kept) == all(iou[k, i] <= thr for k in earlier)


def test_reference_nms_by_hand():
    a, b = [0, 0, 0, 3, 1, 1, 0], [1, 0, 0, 3, 1, 1, 0]  # IoU exactly 0.5
    boxes_ = np.array([a, b, a], dtype=np.float64)
    scores = np.array([0.5, 0.9, 0.5])
    assert reference_nms(boxes_, scores, 0.5).tolist() == [1, 0]  # 0.5 is not > 0.5; 2 ties 0, goes
    assert reference_nms(boxes_, scores, 0.49).tolist() == [1]
    assert reference_nms(boxes_, scores, 1.0, pre_max_size=2).tolist() == [1, 0]
    assert reference_nms(boxes_, scores, 1.0, post_max_size=1).tolist() == [1]


@settings(max_examples=30, deadline=None)
@given(xyz=point_clouds(batch=2, count=(3, 60), extent=(-5.0, 5.0)), s=st.integers(1, 70))
def test_reference_fps_matches_distance_matrix(xyz, s):
    # independent: scipy's full distance matrix, each pick maximising the min over earlier picks
    for f in range(2):
        d = cdist(xyz[f], xyz[f], "sqeuclidean")
        picks = [0]
        for _ in range(s - 1):
            mind = d[:, picks].min(axis=1)
            best = mind.max()
            picks.append(int(np.nonzero(mind >= best - 1e-9 * max(best, 1))[0][0]))
        ref = reference_farthest_point_sample(xyz[f:f + 1], s)[0]
        mind_ref = [d[ref[t], ref[:t]].min() for t in range(1, s)]
        mind_kd = [d[picks[t], picks[:t]].min() for t in range(1, s)]
        np.testing.assert_allclose(mind_ref, mind_kd, rtol=0, atol=1e-9)  # equally far picks
        np.testing.assert_array_equal(ref[: _first_near_tie(d, picks)], picks[: _first_near_tie(d, picks)])


def _first_near_tie(d, picks) -> int:
    """How many picks come before the first one that a rounding-sized tie could decide."""
    for t in range(1, len(picks)):
        mind = np.sort(d[:, picks[:t]].min(axis=1))[::-1]
        if len(mind) > 1 and mind[0] - mind[1] < 1e-9 * max(mind[0], 1):
            return t
    return len(picks)


@settings(max_examples=30, deadline=None)
@given(xyz=point_clouds(batch=1, count=(1, 80), extent=(-3.0, 3.0)), radius=st.floats(0.1, 3.0),
       k=st.integers(1, 20))
def test_reference_ball_query_matches_kd_tree(xyz, radius, k):
    centers = xyz[:, : max(1, xyz.shape[1] // 2)]
    idx, count = reference_ball_query(xyz, centers, radius, k)
    tree = cKDTree(xyz[0])
    d = cdist(centers[0], xyz[0])
    for q, c in enumerate(centers[0]):
        if np.any(np.abs(d[q] - radius) < 1e-9):
            continue  # the strict boundary is the reference's own convention, tested by hand below
        hits = sorted(tree.query_ball_point(c, radius))[:k]
        assert count[0, q] == len(hits)
        assert idx[0, q, : len(hits)].tolist() == hits
        assert (idx[0, q, len(hits):] == (hits[0] if hits else 0)).all()
    on_sphere = np.array([[[0.0, 0, 0], [1.0, 0, 0], [0.5, 0, 0]]])
    idx, count = reference_ball_query(on_sphere, on_sphere[:, :1], 1.0, 3)
    assert count.tolist() == [[2]] and idx.tolist() == [[[0, 2, 0]]]  # d == r is outside


@settings(max_examples=30, deadline=None)
@given(known=point_clouds(batch=1, count=(3, 50), extent=(-4.0, 4.0)),
       unknown=point_clouds(batch=1, count=(0, 30), extent=(-6.0, 6.0)))
def test_reference_three_nn_matches_kd_tree(known, unknown):
    dist, idx = reference_three_nn(unknown, known)
    kd_dist, kd_idx = cKDTree(known[0]).query(unknown[0], k=3) if unknown.shape[1] else (np.zeros((0, 3)),) * 2
    np.testing.assert_allclose(dist[0], np.asarray(kd_dist).reshape(-1, 3), rtol=1e-12, atol=1e-12)
    d = cdist(unknown[0], known[0])
    for q in range(unknown.shape[1]):
        row = np.sort(d[q])
        if len(row) > 3 and np.min(np.diff(row[:4])) < 1e-9:
            continue  # tied within rounding: the index order is the reference's convention
        assert set(idx[0, q].tolist()) == set(np.asarray(kd_idx[q]).tolist())
    # exact ties go to the lower index
    square = np.array([[[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]]])
    assert reference_three_nn(np.zeros((1, 1, 3)), square)[1].tolist() == [[[0, 1, 2]]]


def test_reference_grouping_and_interpolation_match_numpy():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(2, 5, 30))
    idx = rng.integers(0, 30, (2, 7, 4))
    want = np.stack([f[b][:, idx[b]] for b in range(2)])  # numpy's fancy indexing
    np.testing.assert_array_equal(reference_group_points(f, idx), want)
    nn = rng.integers(0, 30, (2, 11, 3))
    w = rng.uniform(size=(2, 11, 3))
    dense = np.einsum("bcnj,bnj->bcn", np.stack([f[b][:, nn[b]] for b in range(2)]), w)
    np.testing.assert_allclose(reference_three_interpolate(f, nn, w), dense, rtol=1e-13, atol=1e-13)


def test_reference_errors_name_the_argument():
    with pytest.raises(ValueError, match=r"a: expected shape \(N, >=7\)"):
        reference_iou_bev(np.zeros((2, 6)), np.zeros((1, 7)))
    with pytest.raises(ValueError, match="b: expected finite values"):
        reference_iou_3d(np.ones((1, 7)), np.full((1, 7), np.nan))
    with pytest.raises(ValueError, match="boxes: expected sizes >= 0"):
        reference_points_in_boxes_mask(np.zeros((1, 3)), np.array([[0, 0, 0, -1, 1, 1, 0.0]]))
    with pytest.raises(ValueError, match=r"scores: expected shape \(1,\)"):
        reference_nms(np.ones((1, 7)), np.ones(2), 0.5)
    with pytest.raises(ValueError, match="known: expected at least 3 points"):
        reference_three_nn(np.zeros((1, 2, 3)), np.zeros((1, 2, 3)))


# ------------------------------------------------------------------------------------------------
# the strategies keep their promises
# ------------------------------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(data=st.data(), dtype=st.sampled_from([np.float32, np.float64]), lo=st.floats(0.01, 1.0),
       span=st.floats(1.0, 100.0), hlo=st.floats(-4.0, 0.0), hspan=st.floats(0.5, 8.0),
       layout=st.sampled_from(["scattered", "clustered"]), columns=st.integers(7, 9))
def test_boxes_stay_in_their_ranges(data, dtype, lo, span, hlo, hspan, layout, columns):
    hi, hhi = lo * span, hlo + hspan
    b = data.draw(boxes(count=(2, 9), dtype=dtype, size=(lo, hi), heading=(hlo, hhi), layout=layout,
                        columns=columns, degenerate=True))
    assert b.dtype == dtype and b.shape[1] == columns and 2 <= len(b) <= 9
    lo32, hi32 = np.array([lo, hi], dtype=dtype)
    assert (b[:, 3:6] >= lo32).all() and (b[:, 3:6] <= hi32).all(), b[:, 3:6]
    hl, hh = np.array([hlo, hhi], dtype=dtype)
    assert (b[:, 6] >= np.nextafter(hl, -np.inf)).all() and (b[:, 6] <= np.nextafter(hh, np.inf)).all(), b[:, 6]
    plain = data.draw(boxes(count=3, centre=(-5.0, 5.0), z=(0.0, 1.0), size=(lo, hi)))
    assert (np.abs(plain[:, :2]) <= 5).all() and (plain[:, 2] >= 0).all() and (plain[:, 2] <= 1).all()


def _pairs_of(b):
    return [(b[i], b[j]) for i in range(len(b)) for j in range(len(b)) if i != j]


def _is_touching(p, q):
    inter = reference_iou_bev(p[None], q[None])[0, 0]
    gap = shapely_polygon(p, p[:2]).distance(shapely_polygon(q, p[:2]))
    z_touch = abs(abs(p[2] - q[2]) - (p[5] + q[5]) / 2) < 1e-9 and reference_iou_bev(p[None], q[None])[0, 0] > 0
    return (inter < 1e-9 and gap < 1e-9 * max(p[3], p[4], 1)) or z_touch


def _is_nested(p, q):
    inner = min(p[3] * p[4], q[3] * q[4])
    return inner > 0 and abs(reference_iou_bev(p[None], q[None])[0, 0] * max(p[3] * p[4], q[3] * q[4]) - inner) \
        < 1e-9 * inner and not np.allclose(p[3:5], q[3:5])


def _heading_gap(p, q):
    return abs(math.remainder(p[6] - q[6], math.pi))


PREDICATES = {
    "tiny": lambda b: (b[:, 3:6] == 0.01).all(axis=1).any(),
    "touching": lambda b: any(_is_touching(p, q) for p, q in _pairs_of(b)),
    "nested": lambda b: any(_is_nested(p, q) for p, q in _pairs_of(b)),
    "identical": lambda b: any((p[:6] == q[:6]).all() for p, q in _pairs_of(b)),
    "near_parallel": lambda b: any(0 < _heading_gap(p, q) < 1e-4 for p, q in _pairs_of(b)),
    "wrap_heading": lambda b: any(abs(h) >= math.pi - 1e-12 and abs(math.remainder(h, math.pi / 2)) < 1e-12
                                  for h in b[:, 6]) or any(
        p[6] != q[6] and (p[:6] == q[:6]).all() and abs(math.remainder(p[6] - q[6], math.pi)) < 1e-12
        for p, q in _pairs_of(b)),
    "axis_aligned": lambda b: any(r[6] == 0 and (np.round(r[:6] * 64) == r[:6] * 64).all() for r in b),
    "outlier": lambda b: np.ptp(b[:, 0]) > 1e3 or np.ptp(b[:, 1]) > 1e3,
    "huge_offset": lambda b: (np.hypot(b[:, 0], b[:, 1]) > 850).all(),  # 1e3 m or more, from +-80 m
}


@pytest.mark.parametrize("case", DEGENERATE_CASES)
def test_each_degenerate_case_occurs(case):
    assert set(PREDICATES) == set(DEGENERATE_CASES)
    found = find(boxes(count=(2, 4), degenerate=[case]), PREDICATES[case],
                 settings=settings(max_examples=300, database=None, deadline=None))
    assert PREDICATES[case](found)


@SETTINGS
@given(data=st.data(), lo=st.floats(0.0, 0.9), width=st.floats(0.02, 0.5), mode=st.sampled_from(["bev", "3d"]),
       dtype=st.sampled_from([np.float32, np.float64]), degenerate=st.booleans())
def test_box_pairs_land_in_the_iou_band(data, lo, width, mode, dtype, degenerate):
    hi = min(1.0, lo + width)
    a, b = data.draw(box_pairs(iou=(lo, hi), mode=mode, dtype=dtype, size=(0.05, 20.0), degenerate=degenerate))
    fn = reference_iou_bev if mode == "bev" else reference_iou_3d
    v = fn(a[None], b[None])[0, 0]
    assert lo <= v <= hi, (v, a, b)
    assert a.dtype == dtype and b.dtype == dtype
    assert (b[3:6] >= np.float32(0.05) * 0.999).all() and (b[3:6] <= 20.0 * 1.001).all()


AXIS_ALIGNED = np.array([[1.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.0], [-3.25, 0.5, 0.25, 0.5, 1.0, 2.0, 0.0]])


def test_point_clouds_put_points_exactly_on_faces_edges_and_corners():
    def on_boundary(points, order):
        local = np.abs(reference_points_to_box_frame(points, AXIS_ALIGNED))
        half = AXIS_ALIGNED[None, :, 3:6] / 2
        return bool((((local == half).sum(-1) == order) & (local <= half).all(-1)).any())

    for order in (1, 2, 3):  # face, edge, corner
        found = find(point_clouds(AXIS_ALIGNED, count=(1, 10)), lambda p, order=order: on_boundary(p, order),
                     settings=settings(max_examples=300, database=None, deadline=None))
        assert on_boundary(found, order)


@settings(max_examples=50, deadline=None)
@given(scene=scenes(dtype=np.float32, features=2), cloud=point_clouds(batch=3, count=(0, 40)))
def test_scene_and_cloud_shapes(scene, cloud):
    assert scene.points.dtype == np.float32 and scene.boxes.dtype == np.float32
    assert scene.points.shape[1] == 5 and scene.boxes.shape[1] == 7
    assert cloud.ndim == 3 and cloud.shape[0] == 3 and cloud.shape[2] == 3 and cloud.shape[1] <= 40


def test_strategy_arguments_are_checked():
    with pytest.raises(ValueError, match="degenerate: expected True, False or names"):
        boxes(degenerate=["wobbly"])
    with pytest.raises(ValueError, match="size: expected low <= high"):
        boxes(size=(2.0, 1.0))
    with pytest.raises(ValueError, match="layout: expected 'scattered' or 'clustered'"):
        boxes(layout="grid")
    with pytest.raises(ValueError, match="dtype: expected float32 or float64"):
        boxes(dtype=np.int32)
    with pytest.raises(ValueError, match="iou: expected 0 <= low"):
        box_pairs(iou=(0.5, 0.5))
    with pytest.raises(ValueError, match=r"boxes: expected shape \(M, >=7\)"):
        point_clouds(np.zeros((2, 6)))


# ------------------------------------------------------------------------------------------------
# deliberately wrong ops are caught within hypothesis' default example budget
# ------------------------------------------------------------------------------------------------
# hypothesis' default max_examples; no deadline (the references are slow) and no shrinking (a caught
# wrong op is all these tests need to see; shrinking a scene can take minutes)
DEFAULT_BUDGET = settings(deadline=None, database=None, phases=[Phase.generate])


def _heading_flipped_iou_bev(a, b):
    a, b = a.copy(), b.copy()
    a[:, 6] *= -1
    b[:, 6] *= -1
    return iou_bev(a, b)


def _bottom_centred_iou_3d(a, b):
    a, b = a.copy(), b.copy()  # reads z as the bottom face: the gravity centre is dz/2 higher
    a[:, 2] += a[:, 5] / 2
    b[:, 2] += b[:, 5] / 2
    return iou_3d(a, b)


def _faces_exclusive_mask(points, boxes_):
    local = reference_points_to_box_frame(points, boxes_)
    return (np.abs(local) < boxes_[None, :, 3:6] / 2).all(axis=-1)


# a pair whose BEV IoU changes when both headings flip (0.2021 -> 0.1756): the search must catch the
# flip, and this example makes sure it is always tried (the random search missed it once in ~10 runs)
_FLIP_COUNTEREXAMPLE = (np.array([0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]), np.array([1.5, 1.0, 0.0, 4.0, 2.0, 1.5, -0.2]))


@pytest.mark.parametrize("phases", [[Phase.explicit, Phase.generate], [Phase.explicit]])
def test_a_flipped_heading_is_caught(phases):
    @settings(DEFAULT_BUDGET, phases=phases)  # the example alone must fail the check too
    @given(pair=box_pairs())
    @example(pair=_FLIP_COUNTEREXAMPLE)
    def check(pair):
        assert_matches(_heading_flipped_iou_bev, reference_iou_bev, pair[0][None], pair[1][None], atol=1e-6)

    with pytest.raises(AssertionError, match="differs from the reference"):
        check()


def test_a_bottom_centred_z_is_caught():
    @DEFAULT_BUDGET
    @given(pair=box_pairs())
    def check(pair):
        assert_matches(_bottom_centred_iou_3d, reference_iou_3d, pair[0][None], pair[1][None], atol=1e-6)

    with pytest.raises(AssertionError, match="differs from the reference"):
        check()


def test_exclusive_faces_are_caught():
    @DEFAULT_BUDGET
    @given(scene=scenes())
    def check(scene):
        assert_matches(_faces_exclusive_mask, reference_points_in_boxes_mask, scene.points, scene.boxes)

    with pytest.raises(AssertionError, match="differs from the reference"):
        check()


def test_the_right_ops_pass_the_same_checks():
    @settings(deadline=None, database=None)
    @given(pair=box_pairs(), scene=scenes())
    def check(pair, scene):
        assert_matches(iou_bev, reference_iou_bev, pair[0][None], pair[1][None], atol=1e-6)
        assert_matches(iou_3d, reference_iou_3d, pair[0][None], pair[1][None], atol=1e-6)
        assert_matches(points_in_boxes_mask, reference_points_in_boxes_mask, scene.points, scene.boxes)

    check()


def test_assert_matches_reports_the_first_failing_case():
    a = np.array([[0.0, 0, 0, 2, 1, 1, 0.3]])
    b = np.array([[0.5, 0.25, 0, 2, 1, 1, -0.2]])  # off the x axis: flipping both headings is no mirror image
    with pytest.raises(AssertionError) as err:
        assert_matches(_heading_flipped_iou_bev, reference_iou_bev, a, b, atol=1e-9)
    text = str(err.value)
    want, got = float(reference_iou_bev(a, b)[0, 0]), float(_heading_flipped_iou_bev(a, b)[0, 0])
    assert "_heading_flipped_iou_bev(...) differs from the reference at index [0, 0]" in text
    assert f"got:  {got!r}" in text and f"want: {want!r}" in text and f"difference: {got - want!r}" in text
    assert "np.array([[0.5, 0.25, 0.0, 2.0, 1.0, 1.0, -0.2]], dtype=np.float64)" in text  # pasteable input
    # integer outputs: exact, both index lists shown
    boxes_ = np.array([[0, 0, 0, 3, 1, 1, 0], [1, 0, 0, 3, 1, 1, 0]], float)
    with pytest.raises(AssertionError, match=r"got \(all\):  \[0, 1\]\n  want \(all\): \[1, 0\]"):
        assert_matches(lambda *a: np.array([0, 1]), reference_nms, boxes_, np.array([0.5, 0.9]), 0.5)
    with pytest.raises(AssertionError, match=r"shape \(2,\) differs from the reference's \(1,\)"):
        assert_matches(lambda *a: np.array([1, 0]), reference_nms, boxes_, np.array([0.5, 0.9]), 0.4)
    assert_matches(iou_bev, reference_iou_bev, a, b, atol=1e-9)  # passes silently


# ------------------------------------------------------------------------------------------------
# imports and the README
# ------------------------------------------------------------------------------------------------
def test_importing_box_ops_never_imports_hypothesis():
    code = (
        "import sys\n"
        "import apro3d.box_ops as b\n"
        "for name in b.__all__: getattr(b, name)\n"
        "assert 'hypothesis' not in sys.modules, 'box_ops'\n"
        "from apro3d.box_ops.testing import reference_iou_bev, reference_nms, assert_matches\n"
        "assert 'hypothesis' not in sys.modules, 'the references'\n"
        "from apro3d.box_ops.testing import boxes\n"
        "assert 'hypothesis' in sys.modules\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_strategies_without_hypothesis_name_the_extra():
    code = (
        "import sys\n"
        "sys.modules['hypothesis'] = None  # as if it were not installed\n"
        "from apro3d.box_ops.testing import reference_iou_bev\n"
        "try:\n"
        "    from apro3d.box_ops.testing import boxes\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "pip install 'apro3d-box-ops[testing]'" in proc.stdout


def readme_example() -> str:
    text = README.read_text()
    section = text[text.index("## Property-testing your own port"):]
    code = section[section.index("```python") + len("```python"):]
    return code[: code.index("```")]


def test_readme_example_runs_and_is_short(tmp_path):
    # run as a user would, from a file of its own (hypothesis reads the test's source by file name)
    code = readme_example()
    assert len(code.strip().splitlines()) <= 15
    script = tmp_path / "test_my_port.py"
    script.write_text(code)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]


def test_readme_lists_the_conventions():
    text = README.read_text()
    section = text[text.index("## Property-testing your own port"):]
    for phrase in ("faces are inside", "counter-clockwise", "centre of gravity", "strictly greater",
                   "lower index"):
        assert re.search(phrase, section, re.IGNORECASE), phrase
