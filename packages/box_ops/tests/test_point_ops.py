"""point_ops against the brute-force numpy references of ``apro3d.box_ops.testing``, hypothesis
properties and gradient checks.

The references compute every squared distance in float64 as ``dx*dx + dy*dy + dz*dz`` (the
documented formula), so integer outputs (indices, counts) must match exactly, ties included.
"""

from __future__ import annotations

from pathlib import Path

import numba
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from apro3d import box_ops
from apro3d.box_ops import ball_query, farthest_point_sample, group_points, three_interpolate, three_nn
from apro3d.box_ops.testing import (
    reference_ball_query,
    reference_farthest_point_sample,
    reference_group_points,
    reference_squared_distances,
    reference_three_interpolate,
    reference_three_nn,
)


def kitti_points(kitti_samples: Path, frame: str, n: int, seed: int = 0) -> np.ndarray:
    pts = np.fromfile(kitti_samples / "training" / "velodyne_reduced" / f"{frame}.bin",
                      dtype=np.float32).reshape(-1, 4)[:, :3]
    rng = np.random.default_rng(seed)
    return pts[rng.choice(len(pts), n, replace=len(pts) < n)]


# ------------------------------------------------------------------------------------------------
# farthest point sampling
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n,s", [(1, 1), (7, 7), (31, 5), (33, 33), (100, 40), (1000, 300)])
def test_fps_matches_reference(dtype, n, s):
    rng = np.random.default_rng(n + s)
    xyz = rng.normal(size=(3, n, 3)).astype(dtype) * np.array([20, 20, 1], dtype=dtype)
    got = farthest_point_sample(xyz, s)
    assert got.dtype == np.int64 and got.shape == (3, s)
    np.testing.assert_array_equal(got, reference_farthest_point_sample(xyz, s))


def test_fps_ties_and_duplicates():
    # integer lattice: many exactly equal distances; every point three times
    g = np.stack(np.meshgrid(np.arange(5), np.arange(4), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(1)
    xyz = np.concatenate([g, g, g])[rng.permutation(3 * len(g))].astype(np.float32)[None]
    for s in (10, len(g), len(g) + 5, 3 * len(g)):
        got = farthest_point_sample(xyz, s)[0]
        np.testing.assert_array_equal(got, reference_farthest_point_sample(xyz, s)[0])
    # the first len(g) picks are distinct locations; after that every point is at distance 0
    picks = farthest_point_sample(xyz, 3 * len(g))[0]
    assert len({tuple(p) for p in xyz[0, picks[: len(g)]]}) == len(g)
    assert (picks[len(g):] == 0).all()
    # all points identical: every pick is index 0
    same = np.ones((2, 50, 3))
    np.testing.assert_array_equal(farthest_point_sample(same, 6), np.zeros((2, 6), dtype=np.int64))


def test_fps_real_kitti_frame(kitti_samples):
    xyz = np.stack([kitti_points(kitti_samples, "000008", 8192), kitti_points(kitti_samples, "000002", 8192)])
    got = farthest_point_sample(xyz, 1024)
    np.testing.assert_array_equal(got, reference_farthest_point_sample(xyz, 1024))


def test_fps_one_thread_equals_all_threads():
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-30, 30, (4, 3000, 3)).astype(np.float32)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        one = farthest_point_sample(xyz, 500)
    finally:
        numba.set_num_threads(threads)
    np.testing.assert_array_equal(one, farthest_point_sample(xyz, 500))


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 60), st.just(3)),
                  elements=st.floats(-10, 10, allow_nan=False, width=32)),
       st.integers(1, 60))
def test_fps_property_greedy_maximin(points, s):
    points = np.unique(points, axis=0)  # distinct points
    points = points[np.random.default_rng(len(points)).permutation(len(points))]
    s = min(s, len(points))
    picks = farthest_point_sample(points[None], s)[0]
    assert picks[0] == 0
    assert len(set(picks.tolist())) == s  # distinct points give distinct picks
    for t in range(1, s):
        # each pick has the largest min-distance to the earlier picks, and the lowest index among
        # points that reach it
        mind = np.min(np.stack([reference_squared_distances(points, points[p]) for p in picks[:t]]), axis=0)
        assert mind[picks[t]] == mind.max()
        assert picks[t] == np.flatnonzero(mind == mind.max())[0]


def test_fps_edge_sizes_and_kinds():
    assert farthest_point_sample(np.zeros((2, 0, 3)), 0).shape == (2, 0)
    assert farthest_point_sample(np.zeros((0, 5, 3), np.float32), 3).shape == (0, 3)
    x = torch.rand(2, 40, 3, dtype=torch.float64)
    got = farthest_point_sample(x, 40)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.int64
    # S = N: a permutation of all points
    assert (got.sort(dim=1).values == torch.arange(40)).all()
    np.testing.assert_array_equal(got.numpy(), farthest_point_sample(x.numpy(), 40))
    # strided tensors (a column slice) are accepted
    wide = torch.rand(1, 30, 5)
    np.testing.assert_array_equal(farthest_point_sample(wide[..., :3], 9).numpy(),
                                  reference_farthest_point_sample(wide[..., :3], 9))


# ------------------------------------------------------------------------------------------------
# ball query
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("radius,k", [(0.05, 4), (0.5, 32), (1.0, 16), (3.0, 8), (100.0, 16)])
def test_ball_query_matches_reference(dtype, radius, k):
    rng = np.random.default_rng(int(radius * 100) + k)
    # a dense cluster (many hits: the linear-scan path), a sparse background and centres also
    # outside the cloud
    xyz = np.concatenate([rng.normal(0, 0.3, (2, 300, 3)), rng.uniform(-8, 8, (2, 400, 3))], axis=1)
    xyz = xyz[:, rng.permutation(700)].astype(dtype)
    centers = np.concatenate([xyz[:, :60], rng.uniform(-12, 12, (2, 40, 3)).astype(dtype)], axis=1)
    idx, count = ball_query(xyz, centers, radius, k)
    assert idx.dtype == np.int64 and count.dtype == np.int64
    assert idx.shape == (2, 100, k) and count.shape == (2, 100)
    ref_idx, ref_count = reference_ball_query(xyz, centers, radius, k)
    np.testing.assert_array_equal(count, ref_count)
    np.testing.assert_array_equal(idx, ref_idx)


def test_ball_query_boundary_is_strict_and_duplicates_kept():
    # lattice with spacing 1: neighbours at exactly the radius are excluded
    g = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(4), indexing="ij"), -1).reshape(-1, 3)
    xyz = np.concatenate([g, g]).astype(np.float32)[None]  # every point twice
    idx, count = ball_query(xyz, xyz, 1.0, 8)
    np.testing.assert_array_equal(count[0], np.full(len(xyz[0]), 2))  # itself and its duplicate
    ref_idx, _ = reference_ball_query(xyz, xyz, 1.0, 8)
    np.testing.assert_array_equal(idx[0], ref_idx[0])
    idx, count = ball_query(xyz, xyz, 1.0001, 64)
    np.testing.assert_array_equal(idx[0], reference_ball_query(xyz, xyz, 1.0001, 64)[0][0])
    assert count[0, 0] == 2 * 4  # the corner has 3 neighbours, each twice, plus itself twice


def test_ball_query_real_kitti_frame(kitti_samples):
    xyz = kitti_points(kitti_samples, "000008", 16384)[None]
    centers = xyz[:, farthest_point_sample(xyz, 512)[0]]
    for radius, k in ((0.1, 16), (0.5, 32), (2.0, 32), (4.0, 64)):
        idx, count = ball_query(xyz, centers, radius, k)
        ref_idx, ref_count = (r[0] for r in reference_ball_query(xyz, centers, radius, k))
        np.testing.assert_array_equal(count[0], ref_count)
        np.testing.assert_array_equal(idx[0], ref_idx)


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.float32, st.tuples(st.integers(1, 80), st.just(3)),
                  elements=st.floats(-3, 3, allow_nan=False, width=32)),
       st.integers(1, 10), st.floats(0.01, 4.0), st.integers(1, 12))
def test_ball_query_property(points, n_centers, radius, k):
    centers = points[:n_centers] + np.float32(0.1)
    idx, count = ball_query(points[None], centers[None], radius, k)
    idx, count = idx[0], count[0]
    for q in range(len(centers)):
        d2 = reference_squared_distances(points, centers[q])
        inside = np.flatnonzero(d2 < radius ** 2)
        c = count[q]
        assert c == min(len(inside), k)
        hits = idx[q, :c]
        assert (d2[hits] < radius ** 2).all()                 # only points within the radius
        assert (np.diff(hits) > 0).all()                      # ascending index order
        np.testing.assert_array_equal(hits, inside[:c])       # the first ones
        pad = hits[0] if c else 0
        assert (idx[q, c:] == pad).all()                      # padding


def test_ball_query_edge_sizes_and_kinds():
    idx, count = ball_query(np.zeros((2, 0, 3)), np.zeros((2, 3, 3)), 1.0, 4)
    assert idx.shape == (2, 3, 4) and (idx == 0).all() and (count == 0).all()
    idx, count = ball_query(np.zeros((2, 5, 3)), np.zeros((2, 0, 3)), 1.0, 4)
    assert idx.shape == (2, 0, 4) and count.shape == (2, 0)
    x = torch.rand(2, 50, 3)
    idx, count = ball_query(x, x[:, :10], 0.3, 5)
    assert isinstance(idx, torch.Tensor) and idx.dtype == torch.int64 and count.dtype == torch.int64
    ref = ball_query(x.numpy(), x[:, :10].numpy(), 0.3, 5)
    np.testing.assert_array_equal(idx.numpy(), ref[0])
    np.testing.assert_array_equal(count.numpy(), ref[1])


def test_frame_parallel_and_query_parallel_kernels_agree():
    from apro3d.box_ops import _point_ops_cpu as cpu

    rng = np.random.default_rng(9)
    xyz = np.concatenate([rng.normal(0, 1, (3, 400, 3)), rng.uniform(-10, 10, (3, 600, 3))], axis=1)
    centers = np.ascontiguousarray(xyz[:, ::3])
    outs = []
    for kernel in (cpu.ball_query, cpu.ball_query_frames):
        idx = np.full((3, centers.shape[1], 8), -7, np.int64)
        count = np.full((3, centers.shape[1]), -7, np.int64)
        kernel(xyz, centers, 0.8, 8, idx, count)
        outs.append((idx, count))
    ref = reference_ball_query(xyz, centers, 0.8, 8)
    for idx, count in outs:
        np.testing.assert_array_equal(idx, ref[0])
        np.testing.assert_array_equal(count, ref[1])
    ref = reference_three_nn(xyz, centers)
    for kernel in (cpu.three_nn, cpu.three_nn_frames):
        dist = np.full((3, 1000, 3), np.nan)
        idx = np.full((3, 1000, 3), -7, np.int64)
        kernel(xyz, centers, dist, idx)
        np.testing.assert_array_equal(idx, ref[1])
        np.testing.assert_array_equal(dist, ref[0])


# ------------------------------------------------------------------------------------------------
# grouping
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("index_dtype", [np.int32, np.int64])
def test_group_points_matches_gather(dtype, index_dtype):
    rng = np.random.default_rng(0)
    f = rng.normal(size=(2, 5, 30)).astype(dtype)
    idx = rng.integers(0, 30, (2, 7, 4)).astype(index_dtype)
    got = group_points(f, idx)
    assert got.dtype == dtype and got.shape == (2, 5, 7, 4)
    np.testing.assert_array_equal(got, reference_group_points(f, idx))
    ft = torch.from_numpy(f)
    got_t = group_points(ft, torch.from_numpy(idx))
    assert isinstance(got_t, torch.Tensor) and got_t.dtype == ft.dtype
    np.testing.assert_array_equal(got_t.numpy(), got)


def test_group_points_gradcheck():
    rng = np.random.default_rng(1)
    f = torch.tensor(rng.normal(size=(2, 3, 9)), requires_grad=True)
    idx = torch.from_numpy(rng.integers(0, 9, (2, 4, 5)))
    idx[0, 0, :] = 2  # one point grouped many times: the gradient must accumulate
    assert torch.autograd.gradcheck(lambda x: group_points(x, idx), (f,))
    # the gradient equals torch's own gather backward
    g = torch.tensor(rng.normal(size=(2, 3, 4, 5)))
    (ours,) = torch.autograd.grad(group_points(f, idx), f, g)
    ref_in = f.detach().clone().requires_grad_(True)
    flat = idx.reshape(2, 1, 20).expand(2, 3, 20)
    (ref,) = torch.autograd.grad(ref_in.gather(2, flat).reshape(2, 3, 4, 5), ref_in, g)
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-12)


def test_group_points_empty_and_no_grad():
    assert group_points(np.zeros((2, 3, 0)), np.zeros((2, 0, 4), np.int64)).shape == (2, 3, 0, 4)
    out = group_points(torch.zeros(1, 0, 5), torch.zeros(1, 2, 3, dtype=torch.long))
    assert out.shape == (1, 0, 2, 3)
    assert not group_points(torch.ones(1, 2, 5), torch.zeros(1, 2, 3, dtype=torch.long)).requires_grad


# ------------------------------------------------------------------------------------------------
# three nearest neighbours and interpolation
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n,m", [(1, 3), (50, 3), (300, 40), (1000, 257)])
def test_three_nn_matches_reference(dtype, n, m):
    rng = np.random.default_rng(n + m)
    unknown = rng.uniform(-30, 30, (2, n, 3)).astype(dtype)  # also outside the known points
    known = rng.uniform(-20, 20, (2, m, 3)).astype(dtype)
    dist, idx = three_nn(unknown, known)
    assert dist.dtype == dtype and idx.dtype == np.int64 and dist.shape == idx.shape == (2, n, 3)
    ref_dist, ref_idx = reference_three_nn(unknown, known)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_array_equal(dist, ref_dist)


@pytest.mark.parametrize("layout", ["line", "same_xy", "identical", "plane", "far_queries", "clusters"])
def test_three_nn_degenerate_layouts(layout):
    rng = np.random.default_rng(7)
    known = rng.uniform(-3, 3, (1, 60, 3))
    unknown = rng.uniform(-4, 4, (1, 200, 3))
    if layout == "line":
        known[..., 1:] = 0.5
    elif layout == "same_xy":
        known[..., :2] = 1.0
    elif layout == "identical":
        known[...] = 2.0
    elif layout == "plane":
        known[..., 2] = 0.0
        unknown[..., 2] = 0.0
    elif layout == "far_queries":
        unknown *= 50
    elif layout == "clusters":
        known = np.concatenate([rng.normal(0, 0.05, (1, 50, 3)), rng.normal(30, 0.05, (1, 10, 3))], axis=1)
        unknown = rng.uniform(-5, 35, (1, 200, 3))
    dist, idx = three_nn(unknown, known)
    ref_dist, ref_idx = (r[0] for r in reference_three_nn(unknown, known))
    np.testing.assert_array_equal(idx[0], ref_idx)
    np.testing.assert_array_equal(dist[0], ref_dist)


def test_three_nn_ties_duplicates_and_real_frame(kitti_samples):
    g = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
    known = np.concatenate([g, g]).astype(np.float64)[None]  # duplicates: distance-0 ties
    unknown = (np.concatenate([g, g + 0.5]).astype(np.float64))[None]  # lattice centres: 8-way ties
    dist, idx = three_nn(unknown, known)
    ref_dist, ref_idx = (r[0] for r in reference_three_nn(unknown, known))
    np.testing.assert_array_equal(idx[0], ref_idx)
    np.testing.assert_array_equal(dist[0], ref_dist)
    assert (idx[0, : len(g), :2] == np.stack([np.arange(len(g)), np.arange(len(g)) + len(g)], 1)).all()
    pts = kitti_points(kitti_samples, "000008", 4096)[None]
    known = pts[:, farthest_point_sample(pts, 256)[0]]
    dist, idx = three_nn(pts, known)
    ref_dist, ref_idx = (r[0] for r in reference_three_nn(pts, known))
    np.testing.assert_array_equal(idx[0], ref_idx)
    np.testing.assert_array_equal(dist[0], ref_dist)


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.float64, st.tuples(st.integers(3, 40), st.just(3)),
                  elements=st.floats(-5, 5, allow_nan=False, width=16)),
       hnp.arrays(np.float64, st.tuples(st.integers(1, 20), st.just(3)),
                  elements=st.floats(-6, 6, allow_nan=False, width=16)))
def test_three_nn_property(known, unknown):
    dist, idx = three_nn(unknown[None], known[None])
    dist, idx = dist[0], idx[0]
    assert (np.diff(dist, axis=1) >= 0).all()            # ascending
    assert (idx[:, 0] != idx[:, 1]).all() and (idx[:, 1] != idx[:, 2]).all() and (idx[:, 0] != idx[:, 2]).all()
    for i, u in enumerate(unknown):
        d = np.sqrt(reference_squared_distances(known, u))
        np.testing.assert_array_equal(dist[i], d[idx[i]])  # the distances of the returned points
        assert (np.sort(d)[:3] == dist[i]).all()          # and they are the three smallest


def test_torch_kinds_and_strided_inputs():
    rng = np.random.default_rng(12)
    unknown = torch.tensor(rng.uniform(-3, 3, (2, 40, 3)), dtype=torch.float32)
    known = torch.tensor(rng.uniform(-3, 3, (2, 9, 3)), dtype=torch.float32)
    dist, idx = three_nn(unknown, known)
    assert isinstance(dist, torch.Tensor) and dist.dtype == torch.float32 and idx.dtype == torch.int64
    ref = three_nn(unknown.numpy(), known.numpy())
    np.testing.assert_array_equal(dist.numpy(), ref[0])
    np.testing.assert_array_equal(idx.numpy(), ref[1])
    # channels-last storage transposed to (B, C, N): not contiguous
    feats = torch.tensor(rng.normal(size=(2, 9, 5))).transpose(1, 2)
    assert not feats.is_contiguous()
    up = three_interpolate(feats, idx, torch.full((2, 40, 3), 1 / 3, dtype=torch.float64))
    dense = feats.contiguous()
    ref_up = sum(dense.gather(2, idx[:, None, :, j].expand(2, 5, 40)) / 3 for j in range(3))
    torch.testing.assert_close(up, ref_up)
    nbr = torch.from_numpy(rng.integers(0, 9, (2, 4, 6)))
    grouped = group_points(feats, nbr.int())
    torch.testing.assert_close(grouped, dense.gather(2, nbr.reshape(2, 1, 24).expand(2, 5, 24)).reshape(2, 5, 4, 6))


def _weights(dist: np.ndarray) -> np.ndarray:
    w = 1.0 / (dist + 1e-8)
    return w / w.sum(axis=-1, keepdims=True)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_three_interpolate_matches_reference_and_constants(dtype):
    rng = np.random.default_rng(5)
    unknown = rng.uniform(-5, 5, (2, 200, 3)).astype(dtype)
    known = rng.uniform(-5, 5, (2, 30, 3)).astype(dtype)
    dist, idx = three_nn(unknown, known)
    w = _weights(dist).astype(dtype)
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=1e-6)  # normalised weights
    f = rng.normal(size=(2, 6, 30)).astype(dtype)
    got = three_interpolate(f, idx, w)
    assert got.shape == (2, 6, 200) and got.dtype == dtype
    ref = reference_three_interpolate(f, idx, w)
    np.testing.assert_allclose(got, ref, rtol=1e-6 if dtype == np.float32 else 1e-13, atol=1e-6)
    # constant features are reproduced by normalised weights
    const = np.broadcast_to(np.arange(6, dtype=dtype)[None, :, None], (2, 6, 30)).copy()
    np.testing.assert_allclose(three_interpolate(const, idx, w),
                               np.broadcast_to(np.arange(6, dtype=dtype)[None, :, None], (2, 6, 200)),
                               rtol=1e-5 if dtype == np.float32 else 1e-12, atol=1e-6)
    # torch in, torch out
    got_t = three_interpolate(torch.from_numpy(f), torch.from_numpy(idx), torch.from_numpy(w))
    assert isinstance(got_t, torch.Tensor)
    np.testing.assert_array_equal(got_t.numpy(), got)


def test_three_interpolate_gradcheck():
    rng = np.random.default_rng(2)
    f = torch.tensor(rng.normal(size=(2, 3, 6)), requires_grad=True)
    idx = torch.from_numpy(rng.integers(0, 6, (2, 8, 3)))
    idx[1, :, :] = 4  # every unknown point reading one known point: accumulation
    w = torch.tensor(rng.uniform(0.1, 1, (2, 8, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: three_interpolate(x, idx, y), (f, w))
    # features-only gradient against a dense reference: out = f @ W with W[m, n] = sum of weights
    g = torch.tensor(rng.normal(size=(2, 3, 8)))
    (gf,) = torch.autograd.grad(three_interpolate(f, idx, w.detach()), f, g)
    dense = torch.zeros(2, 6, 8, dtype=torch.float64)
    for bi in range(2):
        for i in range(8):
            for j in range(3):
                dense[bi, idx[bi, i, j], i] += w[bi, i, j].item()
    torch.testing.assert_close(gf, g @ dense.transpose(1, 2), rtol=0, atol=1e-12)


def test_three_nn_and_interpolate_empty():
    dist, idx = three_nn(np.zeros((2, 0, 3)), np.zeros((2, 0, 3)))
    assert dist.shape == idx.shape == (2, 0, 3)
    out = three_interpolate(np.zeros((2, 4, 5)), np.zeros((2, 0, 3), np.int64), np.zeros((2, 0, 3)))
    assert out.shape == (2, 4, 0)
    # no channels: the weight gradient is 0, the feature gradient empty
    f = torch.zeros(1, 0, 5, dtype=torch.float64, requires_grad=True)
    w = torch.rand(1, 4, 3, dtype=torch.float64, requires_grad=True)
    out = three_interpolate(f, torch.zeros(1, 4, 3, dtype=torch.long), w)
    gf, gw = torch.autograd.grad(out, (f, w), torch.zeros(1, 0, 4, dtype=torch.float64))
    assert gf.shape == (1, 0, 5) and torch.equal(gw, torch.zeros(1, 4, 3, dtype=torch.float64))


@pytest.mark.parametrize("scale", [1e-80, 1e-3, 1e80])
def test_extreme_scales(scale):
    rng = np.random.default_rng(4)
    xyz = rng.normal(size=(1, 300, 3)) * scale
    np.testing.assert_array_equal(farthest_point_sample(xyz, 50)[0], reference_farthest_point_sample(xyz, 50)[0])
    idx, count = ball_query(xyz, xyz[:, :40], 0.7 * scale, 8)
    ref_idx, ref_count = (r[0] for r in reference_ball_query(xyz, xyz[:, :40], 0.7 * scale, 8))
    np.testing.assert_array_equal(idx[0], ref_idx)
    np.testing.assert_array_equal(count[0], ref_count)
    assert 1 <= count.min() and count.max() == 8
    dist, nn = three_nn(xyz, xyz[:, :40])
    np.testing.assert_array_equal(nn[0], reference_three_nn(xyz, xyz[:, :40])[1][0])


# ------------------------------------------------------------------------------------------------
# errors and exports
# ------------------------------------------------------------------------------------------------

X = np.zeros((2, 10, 3))


@pytest.mark.parametrize("call,match", [
    (lambda: farthest_point_sample(np.zeros((10, 3)), 2), "xyz: expected shape"),
    (lambda: farthest_point_sample(np.zeros((2, 10, 4)), 2), "xyz: expected shape"),
    (lambda: farthest_point_sample(X.astype(np.int64), 2), "xyz: expected dtype"),
    (lambda: farthest_point_sample(np.full((1, 3, 3), np.nan), 2), "xyz: expected finite"),
    (lambda: farthest_point_sample(X, 11), r"num_samples: expected 0 <= num_samples <= 10"),
    (lambda: farthest_point_sample(np.full((1, 4, 3), 1e120), 2), r"xyz: expected coordinates within"),
    (lambda: ball_query(X, np.full((2, 4, 3), -1e120), 1.0, 2), r"centers: expected coordinates within"),
    (lambda: three_nn(np.full((2, 4, 3), 1e120), X), r"unknown: expected coordinates within"),
    (lambda: farthest_point_sample(X, -1), "num_samples"),
    (lambda: farthest_point_sample(X, 2.0), "num_samples: expected an int"),
    (lambda: farthest_point_sample(X, True), "num_samples: expected an int"),
    (lambda: ball_query(X, np.zeros((3, 4, 3)), 1.0, 4), "centers: expected shape"),
    (lambda: ball_query(X, np.zeros((2, 4, 3)), 0.0, 4), "radius: expected a positive"),
    (lambda: ball_query(X, np.zeros((2, 4, 3)), -1.0, 4), "radius"),
    (lambda: ball_query(X, np.zeros((2, 4, 3)), float("inf"), 4), "radius"),
    (lambda: ball_query(X, np.zeros((2, 4, 3)), "1", 4), "radius"),
    (lambda: ball_query(X, np.zeros((2, 4, 3)), 1.0, 0), "num_samples: expected 1 <= num_samples"),
    (lambda: ball_query(X, torch.zeros(2, 4, 3, dtype=torch.float64), 1.0, 2), "centers: expected the same array kind"),
    (lambda: group_points(np.zeros((2, 3, 10)), np.full((2, 4, 2), 10)), r"idx: expected indices in \[0, 10\)"),
    (lambda: group_points(np.zeros((2, 3, 10)), np.full((2, 4, 2), -1)), "idx: expected indices"),
    (lambda: group_points(np.zeros((2, 3, 10)), np.zeros((2, 4, 2))), "idx: expected dtype int64"),
    (lambda: group_points(np.zeros((2, 3, 10)), np.zeros((1, 4, 2), np.int64)), "idx: expected shape"),
    (lambda: group_points(np.zeros((3, 10)), np.zeros((1, 4, 2), np.int64)), "features: expected shape"),
    (lambda: three_nn(X, np.zeros((2, 2, 3))), "known: expected at least 3 points"),
    (lambda: three_nn(X, np.zeros((2, 5, 3), np.float32)), "known: expected the dtype"),
    (lambda: three_nn(X, np.zeros((1, 5, 3))), "known: expected shape"),
    (lambda: three_interpolate(np.zeros((2, 3, 5)), np.zeros((2, 4, 3), np.int64), np.zeros((2, 4, 3), np.float32)),
     "weight: expected the dtype"),
    (lambda: three_interpolate(np.zeros((2, 3, 5)), np.zeros((2, 4, 3), np.int64), np.zeros((2, 5, 3))),
     "weight: expected shape"),
    (lambda: three_interpolate(np.zeros((2, 3, 5)), np.full((2, 4, 3), 5), np.zeros((2, 4, 3))),
     r"idx: expected indices in \[0, 5\)"),
    (lambda: three_interpolate(np.zeros((2, 3, 5)), np.zeros((2, 4, 2), np.int64), np.zeros((2, 4, 3))),
     "idx: expected shape"),
])
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_exported_from_package():
    for name in ("farthest_point_sample", "ball_query", "group_points", "three_nn", "three_interpolate"):
        assert getattr(box_ops, name) is getattr(box_ops.point_ops, name)


def test_readme_example_runs():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text[text.index("## Point-cloud operators"):]
    code = section[section.index("```python") + len("```python"):]
    exec(compile(code[: code.index("```")], "README.md", "exec"), {})


# ------------------------------------------------------------------------------------------------
# CUDA tensors (skipped without a GPU)
# ------------------------------------------------------------------------------------------------


@pytest.mark.needs_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu(dtype):
    rng = np.random.default_rng(11)
    xyz = torch.tensor(np.concatenate([rng.normal(0, 0.5, (2, 1500, 3)), rng.uniform(-20, 20, (2, 2500, 3))], 1),
                       dtype=dtype)
    xyz[:, 3000:3100] = xyz[:, :100]  # duplicates
    dev = torch.device("cuda")
    x = xyz.to(dev)
    picks = farthest_point_sample(x, 1000)
    assert picks.device.type == "cuda" and picks.dtype == torch.int64
    torch.testing.assert_close(picks.cpu(), farthest_point_sample(xyz, 1000), rtol=0, atol=0)
    centres = torch.gather(xyz, 1, picks.cpu()[..., None].expand(-1, -1, 3)).contiguous()
    for radius, k in ((0.2, 16), (1.0, 32)):
        idx, count = ball_query(x, centres.to(dev), radius, k)
        ref_idx, ref_count = ball_query(xyz, centres, radius, k)
        assert torch.equal(idx.cpu(), ref_idx) and torch.equal(count.cpu(), ref_count)
    dist, nn = three_nn(x, centres.to(dev))
    ref_dist, ref_nn = three_nn(xyz, centres)
    assert torch.equal(nn.cpu(), ref_nn) and torch.equal(dist.cpu(), ref_dist)
    feats = torch.randn(2, 8, 4000, dtype=dtype, requires_grad=True)
    feats_d = feats.detach().to(dev).requires_grad_(True)
    grouped = group_points(feats_d, idx.int())  # int32 indices too
    torch.testing.assert_close(grouped.cpu(), group_points(feats, ref_idx))
    g = torch.randn(grouped.shape, dtype=dtype)
    (gd,) = torch.autograd.grad(grouped, feats_d, g.to(dev))
    (gc,) = torch.autograd.grad(group_points(feats, ref_idx), feats, g)
    torch.testing.assert_close(gd.cpu(), gc)
    w = (1 / (ref_dist + 1e-8))
    w = (w / w.sum(-1, keepdim=True)).requires_grad_(True)
    kf = torch.randn(2, 8, 1000, dtype=dtype, requires_grad=True)
    kf_d = kf.detach().to(dev).requires_grad_(True)
    w_d = w.detach().to(dev).requires_grad_(True)
    up_d = three_interpolate(kf_d, nn, w_d)
    up = three_interpolate(kf, ref_nn, w)
    torch.testing.assert_close(up_d.cpu(), up)
    g = torch.randn(up.shape, dtype=dtype)
    grads_d = torch.autograd.grad(up_d, (kf_d, w_d), g.to(dev))
    grads = torch.autograd.grad(up, (kf, w), g)
    for a, b in zip(grads_d, grads, strict=True):
        torch.testing.assert_close(a.cpu(), b)


@pytest.mark.needs_cuda
def test_cuda_on_a_side_stream_and_empty():
    dev = torch.device("cuda")
    x = torch.rand(1, 2000, 3, device=dev)
    stream = torch.cuda.Stream()
    with torch.cuda.stream(stream):
        y = x * 2.0  # produced on the side stream: the kernels must be ordered after it
        picks = farthest_point_sample(y, 64)
        idx, count = ball_query(y, y[:, :64].contiguous(), 0.2, 8)
    stream.synchronize()
    ref = farthest_point_sample((x * 2.0).cpu(), 64)
    assert torch.equal(picks.cpu(), ref)
    assert torch.equal(count.cpu(), ball_query((x * 2.0).cpu(), (x * 2.0)[:, :64].cpu(), 0.2, 8)[1])
    assert farthest_point_sample(torch.zeros(2, 0, 3, device=dev), 0).shape == (2, 0)
    assert three_nn(torch.zeros(1, 0, 3, device=dev), torch.zeros(1, 0, 3, device=dev))[0].shape == (1, 0, 3)
