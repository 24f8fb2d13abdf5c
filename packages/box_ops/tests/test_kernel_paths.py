"""The parallel CPU kernels give exactly what the serial ones give.

Small calls (and every call with one numba thread) take the serial kernels, which the other test
files check against brute-force references through the public functions; the ``parallel=True``
kernels, taken by large calls only, are checked here against the serial ones, bit for bit, on
inputs big enough to span several parallel tasks.
"""

from __future__ import annotations

import numpy as np
import pytest

from apro3d.box_ops import _iou_cpu, _point_ops_cpu


def _boxes(rng, n):
    xyz = np.stack([rng.uniform(0, 40, n), rng.uniform(-20, 20, n), rng.uniform(-2, 0, n)], 1)
    size = rng.uniform(0.5, 5.0, (n, 3))
    return np.concatenate([xyz, size, rng.uniform(-4, 4, (n, 1))], 1)


@pytest.mark.parametrize("use_z", [False, True])
def test_iou_aligned_parallel_equals_serial(use_z):
    rng = np.random.default_rng(0)
    a = _boxes(rng, 700)
    b = a + rng.normal(0, 0.5, a.shape)
    b[:, 3:6] = np.abs(b[:, 3:6]) + 0.1
    par = np.zeros(700)
    ser = np.zeros(700)
    _iou_cpu.iou_aligned(a, b, par, use_z)
    _iou_cpu.iou_aligned_serial(a, b, ser, use_z)
    assert (ser > 0).sum() > 100  # overlapping pairs, not only zeros
    np.testing.assert_array_equal(par, ser)


def test_iou_2d_parallel_equals_serial():
    rng = np.random.default_rng(1)
    lo = rng.uniform(0, 500, (300, 2))
    a = np.concatenate([lo, lo + rng.uniform(1, 200, (300, 2))], 1)
    b = a[::3] + rng.normal(0, 20, (100, 4))
    b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1)
    par = np.zeros((300, 100))
    ser = np.zeros((300, 100))
    _iou_cpu.iou_2d_matrix(a, b, par)
    _iou_cpu.iou_2d_rows(a, b, ser, 0, 300)
    assert (ser > 0).sum() > 300
    np.testing.assert_array_equal(par, ser)


def _frames(rng, b, n):
    return rng.uniform(-5, 5, (b, n, 3))


def test_fps_parallel_equals_serial():
    rng = np.random.default_rng(3)
    xyz = _frames(rng, 3, 2000)
    par = np.empty((3, 300), np.int64)
    _point_ops_cpu.fps(xyz, 300, par)
    for f in range(3):
        ser = np.empty(300, np.int64)
        _point_ops_cpu.fps_frame(xyz[f], 300, ser)
        np.testing.assert_array_equal(par[f], ser)


def test_ball_query_parallel_equals_serial():
    rng = np.random.default_rng(4)
    xyz = _frames(rng, 3, 3000)
    centers = np.ascontiguousarray(xyz[:, ::7])
    b, s, k = 3, centers.shape[1], 16
    ser_idx = np.empty((b, s, k), np.int64)
    ser_cnt = np.empty((b, s), np.int64)
    for f in range(b):
        _point_ops_cpu.ball_frame(xyz[f], centers[f], 0.6, k, ser_idx[f], ser_cnt[f])
    assert 0 < ser_cnt.mean() < k  # some balls full, some not
    for kernel in (_point_ops_cpu.ball_query, _point_ops_cpu.ball_query_frames):
        idx = np.empty((b, s, k), np.int64)
        cnt = np.empty((b, s), np.int64)
        kernel(xyz, centers, 0.6, k, idx, cnt)
        np.testing.assert_array_equal(idx, ser_idx)
        np.testing.assert_array_equal(cnt, ser_cnt)


def test_three_nn_parallel_equals_serial():
    rng = np.random.default_rng(5)
    unknown = _frames(rng, 2, 1500)
    known = _frames(rng, 2, 200)
    ser_d = np.empty((2, 1500, 3))
    ser_i = np.empty((2, 1500, 3), np.int64)
    for f in range(2):
        _point_ops_cpu.three_nn_frame(unknown[f], known[f], 0, 1500, ser_d[f], ser_i[f])
    for kernel in (_point_ops_cpu.three_nn, _point_ops_cpu.three_nn_frames):
        d = np.empty((2, 1500, 3))
        i = np.empty((2, 1500, 3), np.int64)
        kernel(unknown, known, d, i)
        np.testing.assert_array_equal(d, ser_d)
        np.testing.assert_array_equal(i, ser_i)


def test_group_and_interpolate_parallel_equal_serial():
    rng = np.random.default_rng(6)
    features = rng.standard_normal((2, 5, 900)).astype(np.float32)
    idx = rng.integers(0, 900, (2, 700, 9))
    par = np.empty((2, 5, 700, 9), np.float32)
    ser = np.empty_like(par)
    _point_ops_cpu.group_points(features, idx, par)
    _point_ops_cpu.group_points_serial(features, idx, ser)
    np.testing.assert_array_equal(par, ser)
    idx3 = rng.integers(0, 900, (2, 5000, 3))
    weight = rng.random((2, 5000, 3)).astype(np.float32)
    par = np.empty((2, 5, 5000), np.float32)
    ser = np.empty_like(par)
    _point_ops_cpu.three_interpolate(features, idx3, weight, par)
    _point_ops_cpu.three_interpolate_serial(features, idx3, weight, ser)
    np.testing.assert_array_equal(par, ser)
