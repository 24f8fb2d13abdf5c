"""iou_bev / iou_3d / aligned variants / iou_2d against independent references.

Oracles: the float64 references of ``apro3d.box_ops.testing`` (polygon clipping for BEV, times the
z overlap for 3D, plain loops for 2D; themselves checked against shapely and trimesh half-spaces
in test_testing.py), and geometric properties checked with hypothesis on its strategies.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apro3d.box_ops import _iou_cpu, iou_2d, iou_3d, iou_3d_aligned, iou_bev, iou_bev_aligned
from apro3d.box_ops.testing import box_pairs, reference_iou_2d, reference_iou_3d, reference_iou_bev

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TOL = {np.float64: 1e-6, np.float32: 1e-4}


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------
def as_kind(x, kind, dtype=np.float64):
    x = np.asarray(x, dtype=dtype)
    return torch.from_numpy(x) if kind == "torch" else x


def to_np(x):
    return x.numpy() if isinstance(x, torch.Tensor) else x


def rng_scene(rng, n, spread=8.0, size_lo=0.5, size_hi=5.0):
    b = np.zeros((n, 7))
    b[:, 0:2] = rng.uniform(-spread, spread, (n, 2))
    b[:, 2] = rng.uniform(-1, 1, n)
    b[:, 3:6] = rng.uniform(size_lo, size_hi, (n, 3))
    b[:, 6] = rng.uniform(-4, 4, n)
    return b


# ------------------------------------------------------------------------------------------------
# BEV IoU against the reference
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["numpy", "torch"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_iou_bev_matches_reference_random_scene(kind, dtype):
    rng = np.random.default_rng(0)
    a = rng_scene(rng, 40).astype(dtype)
    b = rng_scene(rng, 30).astype(dtype)
    out = iou_bev(as_kind(a, kind, dtype), as_kind(b, kind, dtype))
    assert type(out) is (torch.Tensor if kind == "torch" else np.ndarray)
    assert out.shape == (40, 30)
    assert str(out.dtype).endswith(np.dtype(dtype).name)
    ref = reference_iou_bev(a, b)  # from the same (possibly float32-rounded) values
    assert (ref > 0).mean() > 0.1  # the scene really overlaps
    np.testing.assert_allclose(to_np(out), ref, rtol=0, atol=TOL[dtype])


@SETTINGS
@given(pair=box_pairs(), dtype=st.sampled_from([np.float64, np.float32]))
def test_iou_bev_matches_reference_property(pair, dtype):
    a, b = (x.astype(dtype)[None] for x in pair)
    np.testing.assert_allclose(iou_bev(a, b), reference_iou_bev(a, b), rtol=0, atol=TOL[dtype])
    np.testing.assert_allclose(iou_bev_aligned(a, b), reference_iou_bev(a, b)[:, 0], rtol=0, atol=TOL[dtype])


def _degenerate_pairs():
    cases = {
        "identical": ([5, -3, 0, 4, 2, 1.5, 0.3], [5, -3, 0, 4, 2, 1.5, 0.3]),
        "identical_far_tiny": ([69.3, 39.1, 0, 0.01, 0.01, 0.01, 1.1],
                               [69.3, 39.1, 0, 0.01, 0.01, 0.01, 1.1]),
        "shared_edge_touching": ([0, 0, 0, 2, 2, 1, 0], [2, 0, 0, 2, 2, 1, 0]),
        "shared_edge_rotated": ([0, 0, 0, 2, 1, 1, 0.7],
                                [2 * math.cos(0.7), 2 * math.sin(0.7), 0, 2, 1, 1, 0.7]),
        "collinear_edges_sliding": ([0, 0, 0, 3, 1, 1, 0], [1, 0, 0, 3, 1, 1, 0]),
        "collinear_one_side": ([0, 0, 0, 4, 2, 1, 0], [0.5, 0.5, 0, 2, 1, 1, 0]),
        "nested": ([1, 1, 0, 10, 6, 2, 0.4], [1.5, 0.8, 0, 2, 1, 1, -1.0]),
        "nested_shared_corner": ([0, 0, 0, 4, 4, 1, 0], [1, 1, 0, 2, 2, 1, 0]),
        "square_turned_90": ([3, 3, 0, 2, 2, 1, 0], [3, 3, 0, 2, 2, 1, math.pi / 2]),
        "square_turned_45": ([3, 3, 0, 2, 2, 1, 0], [3, 3, 0, 2, 2, 1, math.pi / 4]),
        "cross": ([0, 0, 0, 6, 1, 1, 0], [0, 0, 0, 6, 1, 1, math.pi / 2]),
        "corner_on_edge": ([0, 0, 0, 2, 2, 1, 0], [1 + math.sqrt(0.5), 0, 0, 1, 1, 1, math.pi / 4]),
        "disjoint": ([0, 0, 0, 1, 1, 1, 0], [5, 5, 0, 1, 1, 1, 0.2]),
        "cm_in_50m": ([10, 10, 0, 50, 50, 5, 0.3], [12, 9, 0, 0.01, 0.01, 0.01, 2.0]),
        "cm_vs_50m_partial": ([0, 0, 0, 50, 0.01, 1, 0], [0, 0, 0, 0.01, 50, 1, 0]),
        "theta_vs_theta_plus_pi": ([0, 0, 0, 4, 2, 1, 0.3], [0.2, 0.1, 0, 4, 2, 1, 0.3 + math.pi]),
    }
    return [pytest.param(np.array(a, float), np.array(b, float), id=name) for name, (a, b) in cases.items()]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("a, b", _degenerate_pairs())
def test_iou_bev_degenerate_cases(a, b, dtype):
    a = a.astype(dtype)[None]
    b = b.astype(dtype)[None]
    ref = reference_iou_bev(a, b)
    for x, y, r in ((a, b, ref), (b, a, ref.T)):
        np.testing.assert_allclose(iou_bev(x, y), r, rtol=0, atol=TOL[dtype])
        np.testing.assert_allclose(iou_bev_aligned(x, y), r[:, 0], rtol=0, atol=TOL[dtype])


def test_iou_bev_hand_computed_values():
    a = np.array([[0, 0, 0, 3, 1, 1, 0]], float)
    b = np.array([[1, 0, 0, 3, 1, 1, 0]], float)  # overlap 2 of union 4
    assert iou_bev(a, b)[0, 0] == pytest.approx(0.5, abs=1e-12)
    c = np.array([[0, 0, 0, 2, 2, 1, math.pi / 4]], float)  # square vs turned copy: 8 - 8 sqrt2 ... see below
    sq = np.array([[0, 0, 0, 2, 2, 1, 0]], float)
    inter = 8 * (math.sqrt(2) - 1)  # regular octagon of the two unit-half-width squares
    assert iou_bev(sq, c)[0, 0] == pytest.approx(inter / (8 - inter), abs=1e-12)


def test_iou_bev_extra_columns_ignored():
    rng = np.random.default_rng(1)
    a = rng_scene(rng, 12)
    b = rng_scene(rng, 9)
    a9 = np.c_[a, rng.normal(size=(12, 2))]
    b10 = np.c_[b, rng.normal(size=(9, 3))]
    np.testing.assert_array_equal(iou_bev(a9, b10), iou_bev(a, b))
    np.testing.assert_array_equal(iou_3d(a9, b10), iou_3d(a, b))


def test_iou_bev_pruned_kernels_equal_reference_on_dense_and_sparse_scenes():
    # The parallel kernel prunes by an x-sorted sweep, the serial one by bounding boxes: both must
    # equal the reference on scenes from very dense to very sparse, with one huge box in the mix.
    rng = np.random.default_rng(2)
    for spread in (2.0, 20.0, 200.0):
        a = rng_scene(rng, 60, spread=spread)
        b = rng_scene(rng, 50, spread=spread)
        b[0, 3:5] = 45.0
        ref = reference_iou_bev(a, b)
        for kernel in (_iou_cpu.iou_matrix, _iou_cpu.iou_matrix_serial):
            out = np.zeros((60, 50))
            kernel(a, b, out, False)
            np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)


def test_iou_bev_large_call_uses_parallel_kernel_correctly():
    rng = np.random.default_rng(3)
    a = rng_scene(rng, 300, spread=30)
    b = rng_scene(rng, 200, spread=30)
    assert a.shape[0] * b.shape[0] > 40_000  # above the serial cut-off
    out = iou_bev(a, b)
    np.testing.assert_allclose(out, reference_iou_bev(a, b), rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------------------
# properties
# ------------------------------------------------------------------------------------------------
@SETTINGS
@given(pair=box_pairs())
def test_iou_properties_self_symmetry_range(pair):
    a, b = pair[0][None], pair[1][None]
    for fn in (iou_bev, iou_3d):
        assert fn(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)
        ab, ba = fn(a, b)[0, 0], fn(b, a)[0, 0]
        assert 0.0 <= ab <= 1.0
        assert ab == pytest.approx(ba, abs=1e-9)


@SETTINGS
@given(pair=box_pairs(), angle=st.floats(-math.pi, math.pi), shift=st.tuples(st.floats(-50, 50),
       st.floats(-50, 50), st.floats(-5, 5)))
def test_iou_invariant_under_rigid_transform(pair, angle, shift):
    boxes = np.stack(pair)
    c, s = math.cos(angle), math.sin(angle)
    moved = boxes.copy()
    moved[:, 0] = c * boxes[:, 0] - s * boxes[:, 1] + shift[0]
    moved[:, 1] = s * boxes[:, 0] + c * boxes[:, 1] + shift[1]
    moved[:, 2] = boxes[:, 2] + shift[2]
    moved[:, 6] = boxes[:, 6] + angle
    for fn in (iou_bev, iou_3d):
        np.testing.assert_allclose(fn(moved[:1], moved[1:]), fn(boxes[:1], boxes[1:]), rtol=0, atol=1e-8)


@SETTINGS
@given(pair=box_pairs(), sign=st.sampled_from([-1.0, 1.0]))
def test_iou_bev_heading_flip_by_pi(pair, sign):
    a, b = pair[0][None], pair[1][None]
    flipped = b.copy()
    flipped[0, 6] += sign * math.pi
    np.testing.assert_allclose(iou_bev(a, flipped), iou_bev(a, b), rtol=0, atol=1e-8)
    np.testing.assert_allclose(iou_3d(a, flipped), iou_3d(a, b), rtol=0, atol=1e-8)


# ------------------------------------------------------------------------------------------------
# 3D IoU against the reference
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["numpy", "torch"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_iou_3d_matches_reference(kind, dtype):
    rng = np.random.default_rng(4)
    a = rng_scene(rng, 10, spread=3).astype(dtype)
    b = rng_scene(rng, 8, spread=3).astype(dtype)
    b[0] = a[0]  # identical pair
    b[1] = a[1]
    b[1, 2] += a[1, 5] * 0.5  # half the height shifted
    ref = reference_iou_3d(a, b)
    assert (ref > 0).mean() > 0.2
    out = iou_3d(as_kind(a, kind, dtype), as_kind(b, kind, dtype))
    np.testing.assert_allclose(to_np(out), ref, rtol=0, atol=10 * TOL[dtype])
    al = iou_3d_aligned(as_kind(a[:8], kind, dtype), as_kind(b, kind, dtype))
    np.testing.assert_allclose(to_np(al), np.diag(ref[:8]), rtol=0, atol=10 * TOL[dtype])


@settings(max_examples=25, deadline=None)
@given(pair=box_pairs())
def test_iou_3d_matches_reference_property(pair):
    a, b = pair[0][None], pair[1][None]
    np.testing.assert_allclose(iou_3d(a, b), reference_iou_3d(a, b), rtol=0, atol=1e-6)


def test_iou_3d_hand_computed():
    a = np.array([[0, 0, 0, 2, 2, 2, 0]], float)
    b = np.array([[0, 0, 1, 2, 2, 2, 0]], float)  # half the height overlaps: 4 / (8 + 8 - 4)
    assert iou_3d(a, b)[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    c = np.array([[0, 0, 2, 2, 2, 2, 0]], float)  # faces touch
    assert iou_3d(a, c)[0, 0] == 0.0
    assert iou_bev(a, c)[0, 0] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------------
# aligned, 2D
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_aligned_equals_diagonal(kind):
    rng = np.random.default_rng(5)
    a = rng_scene(rng, 150, spread=4)
    b = a + rng.normal(scale=0.5, size=a.shape) * [1, 1, 0.3, 0, 0, 0, 1]
    ta, tb = as_kind(a, kind), as_kind(b, kind)
    np.testing.assert_array_equal(to_np(iou_bev_aligned(ta, tb)), np.diag(to_np(iou_bev(ta, tb))))
    np.testing.assert_array_equal(to_np(iou_3d_aligned(ta, tb)), np.diag(to_np(iou_3d(ta, tb))))


@pytest.mark.parametrize("kind", ["numpy", "torch"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_iou_2d_matches_loop(kind, dtype):
    rng = np.random.default_rng(6)
    xy = rng.uniform(0, 300, (25, 2))
    wh = rng.uniform(1, 120, (25, 2))
    a = np.c_[xy, xy + wh].astype(dtype)
    b = np.r_[a[:5], a[5:] + rng.normal(scale=20, size=(20, 4)).clip(-0.4 * wh.min(), 0.4 * wh.min())]
    b = b.astype(dtype)
    b[7] = [0, 0, 10, 10]  # touching / disjoint cases
    b[8] = [10, 0, 20, 10]
    out = iou_2d(as_kind(a, kind, dtype), as_kind(b, kind, dtype))
    assert str(out.dtype).endswith(np.dtype(dtype).name)
    np.testing.assert_allclose(to_np(out), reference_iou_2d(a, b), rtol=0, atol=TOL[dtype])
    # no "+1 pixel": a 10 x 10 box and its half have IoU exactly 1/2
    assert iou_2d(np.array([[0.0, 0, 10, 10]]), np.array([[0.0, 0, 5, 10]]))[0, 0] == 0.5


# ------------------------------------------------------------------------------------------------
# kinds, dtypes, empties
# ------------------------------------------------------------------------------------------------
def test_mixed_float_dtypes_give_float64():
    rng = np.random.default_rng(7)
    a = rng_scene(rng, 5)
    out = iou_bev(a.astype(np.float32), a)
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, iou_bev(a.astype(np.float32).astype(np.float64), a), atol=0)


def test_non_contiguous_input():
    rng = np.random.default_rng(8)
    a = rng_scene(rng, 20)
    wide = np.zeros((20, 14))
    wide[:, ::2] = a
    np.testing.assert_array_equal(iou_bev(wide[:, ::2], a), iou_bev(a, a))
    t = torch.from_numpy(wide)[:, ::2]
    np.testing.assert_array_equal(iou_bev(t, torch.from_numpy(a)).numpy(), iou_bev(a, a))


@pytest.mark.parametrize("kind", ["numpy", "torch"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_empty_inputs(kind, dtype):
    e = as_kind(np.zeros((0, 7)), kind, dtype)
    three = as_kind(rng_scene(np.random.default_rng(9), 3), kind, dtype)
    for fn in (iou_bev, iou_3d):
        for x, y, shape in ((e, three, (0, 3)), (three, e, (3, 0)), (e, e, (0, 0))):
            out = fn(x, y)
            assert tuple(out.shape) == shape
            assert str(out.dtype).endswith(np.dtype(dtype).name)
    for fn in (iou_bev_aligned, iou_3d_aligned):
        assert tuple(fn(e, e).shape) == (0,)
    e2 = as_kind(np.zeros((0, 4)), kind, dtype)
    assert tuple(iou_2d(e2, as_kind([[0, 0, 1, 1]], kind, dtype)).shape) == (0, 1)


# ------------------------------------------------------------------------------------------------
# input errors
# ------------------------------------------------------------------------------------------------
GOOD = np.array([[0, 0, 0, 1, 1, 1, 0]], float)


@pytest.mark.parametrize("fn", [iou_bev, iou_3d, iou_bev_aligned, iou_3d_aligned])
@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((2, 6)), r"a: expected shape \(\*, >=7\)"),
        (np.zeros(7), r"a: expected shape"),
        (np.zeros((1, 7), dtype=np.int64), "a: expected dtype float32 or float64"),
        (np.array([[0, 0, 0, 1, 1, 1, np.nan]]), "a: expected finite values"),
        (np.array([[np.inf, 0, 0, 1, 1, 1, 0]]), "a: expected finite values"),
        (np.array([[0, 0, 0, 1, 0, 1, 0.0]]), "a: expected positive sizes"),
        (np.array([[0, 0, 0, 1, 1, -1, 0.0]]), "a: expected positive sizes"),
        ([[0, 0, 0, 1, 1, 1, 0]], "a: expected a numpy array or torch tensor"),
    ],
)
def test_bad_boxes_raise(fn, bad, match):
    with pytest.raises(ValueError, match=match):
        fn(bad, GOOD)
    with pytest.raises(ValueError, match=match.replace("a:", "b:")):
        fn(GOOD, bad)


@pytest.mark.parametrize("fn", [iou_bev, iou_3d, iou_bev_aligned, iou_3d_aligned])
def test_mixed_kinds_raise(fn):
    with pytest.raises(ValueError, match="b: expected the same array kind as a"):
        fn(GOOD, torch.from_numpy(GOOD))
    with pytest.raises(ValueError, match="b: expected the same array kind as a"):
        fn(torch.from_numpy(GOOD), GOOD)


@pytest.mark.parametrize("fn", [iou_bev_aligned, iou_3d_aligned])
def test_aligned_length_mismatch_raises(fn):
    with pytest.raises(ValueError, match=r"b: expected as many boxes as a \(1\)"):
        fn(GOOD, np.repeat(GOOD, 2, axis=0))


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((1, 5)), r"a: expected shape \(\*, 4\)"),
        (np.array([[0, 0, 0, 1.0]]), "a: expected x2 > x1 and y2 > y1"),
        (np.array([[0, 2, 1, 1.0]]), "a: expected x2 > x1 and y2 > y1"),
        (np.array([[0, 0, np.nan, 1.0]]), "a: expected finite values"),
        (np.array([[0, 0, 1, 1]]), "a: expected dtype float32 or float64"),
    ],
)
def test_iou_2d_bad_input_raises(bad, match):
    good = np.array([[0, 0, 1, 1.0]])
    with pytest.raises(ValueError, match=match):
        iou_2d(bad, good)
    with pytest.raises(ValueError, match=match.replace("a:", "b:")):
        iou_2d(good, bad)
    with pytest.raises(ValueError, match="b: expected the same array kind as a"):
        iou_2d(good, torch.from_numpy(good))


# ------------------------------------------------------------------------------------------------
# CUDA tensors (skipped without a GPU): same numbers as the CPU, result stays on the device
# ------------------------------------------------------------------------------------------------
@pytest.mark.needs_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_tensors_match_cpu(dtype):
    rng = np.random.default_rng(10)
    a = torch.from_numpy(rng_scene(rng, 300, spread=20)).to(dtype)
    b = torch.from_numpy(rng_scene(rng, 200, spread=20)).to(dtype)
    ac, bc = a.cuda(), b.cuda()
    tol = 1e-9 if dtype == torch.float64 else 1e-6
    for fn in (iou_bev, iou_3d):
        out = fn(ac, bc)
        assert out.is_cuda and out.dtype == dtype
        np.testing.assert_allclose(out.cpu().numpy(), fn(a, b).numpy(), rtol=0, atol=tol)
    for fn in (iou_bev_aligned, iou_3d_aligned):
        out = fn(ac[:200], bc)
        assert out.is_cuda
        np.testing.assert_allclose(out.cpu().numpy(), fn(a[:200], b).numpy(), rtol=0, atol=tol)
    img = torch.tensor([[0, 0, 10, 10], [5, 5, 20, 30]], dtype=dtype)
    out2d = iou_2d(img.cuda(), img.cuda())
    assert out2d.is_cuda
    np.testing.assert_allclose(out2d.cpu().numpy(), iou_2d(img, img).numpy(), rtol=0, atol=tol)


def test_tensors_requiring_grad_are_accepted():
    rng = np.random.default_rng(11)
    a = rng_scene(rng, 6)
    ta = torch.tensor(a, requires_grad=True)
    np.testing.assert_array_equal(iou_bev(ta, ta).numpy(), iou_bev(a, a))
    np.testing.assert_array_equal(iou_3d_aligned(ta, ta).numpy(), np.ones(6))


@pytest.mark.needs_cuda
def test_cuda_empty_inputs():
    e = torch.zeros((0, 7), device="cuda")
    three = torch.from_numpy(rng_scene(np.random.default_rng(12), 3)).float().cuda()
    assert iou_bev(e, three).shape == (0, 3) and iou_bev(e, three).is_cuda
    assert iou_3d(three, e).shape == (3, 0)
    assert iou_bev_aligned(e, e).shape == (0,)
    assert iou_2d(torch.zeros((0, 4), device="cuda"), torch.zeros((2, 4), device="cuda") + torch.tensor(
        [0.0, 0, 1, 1], device="cuda")).shape == (0, 2)


def test_iou_and_nms_use_neither_numba_cuda_nor_torch_for_numpy_inputs():
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from apro3d.box_ops import iou_bev, iou_3d, iou_2d, nms_bev, multiclass_nms\n"
        "b = np.array([[0, 0, 0, 1, 1, 1, 0.0]])\n"
        "iou_bev(b, b); iou_3d(b, b); iou_2d(np.array([[0, 0, 1, 1.0]]), np.array([[0, 0, 1, 1.0]]))\n"
        "nms_bev(b, np.ones(1), 0.5); multiclass_nms(b, np.ones(1), np.zeros(1, np.int64), 0.5)\n"
        "print(sorted(m for m in ('numba.cuda', 'torch') if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "[]"
