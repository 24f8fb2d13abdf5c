"""ResidualCoder / PointResidualCoder: hand-computed codes, exact round trips, kinds, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.box_ops import (
    MAX_LOG_SIZE_RATIO,
    PointResidualCoder,
    PointResidualCoderConfig,
    ResidualCoder,
    ResidualCoderConfig,
    limit_period,
)

MEAN_SIZES = ((3.9, 1.6, 1.56), (0.8, 0.6, 1.73), (1.76, 0.6, 1.73))


def random_boxes(rng, shape, extra_cols=0):
    return np.concatenate([rng.uniform(-40, 40, (*shape, 3)), rng.uniform(0.2, 6, (*shape, 3)),
                           rng.uniform(-6, 6, (*shape, 1)), rng.normal(size=(*shape, extra_cols))], axis=-1)


def to(x, kind, dtype):
    if kind == "numpy":
        return x.astype(dtype)
    return torch.from_numpy(x).to(torch.float32 if dtype == np.float32 else torch.float64)


KINDS = [("numpy", np.float32), ("numpy", np.float64), ("torch", np.float32), ("torch", np.float64)]


def test_residual_codes_by_hand():
    box = [1.0, 2.0, -1.0, 4.0, 1.5, 1.6, 0.4, 0.5, -0.25]
    anchor = [0.4, 2.8, -0.7, 3.9, 1.6, 1.56, 0.0, 0.1, 0.1]
    d = math.sqrt(3.9**2 + 1.6**2)
    expected = [0.6 / d, -0.8 / d, -0.3 / 1.56, math.log(4.0 / 3.9), math.log(1.5 / 1.6),
                math.log(1.6 / 1.56), 0.4, 0.4, -0.35]
    np.testing.assert_allclose(ResidualCoder(box_size=9).encode(np.array([box]), np.array([anchor]))[0],
                               expected, rtol=1e-12, atol=1e-15)
    sincos_coder = ResidualCoder(box_size=9, encode_angle_by_sincos=True)
    sincos = sincos_coder.encode(np.array([box]), np.array([anchor]))
    np.testing.assert_allclose(sincos[0], expected[:6] + [math.cos(0.4) - 1, math.sin(0.4)] + expected[7:],
                               rtol=1e-12, atol=1e-15)


def test_point_residual_codes_by_hand():
    box = np.array([[1.0, 2.0, -1.0, 4.0, 1.5, 1.6, 0.4]])
    point = np.array([[0.5, 1.5, -0.5, 0.9]])  # a 4th column (intensity) is ignored
    coder = PointResidualCoder(MEAN_SIZES)
    d = math.sqrt(0.8**2 + 0.6**2)  # label 1: pedestrian mean size
    expected = [0.5 / d, 0.5 / d, -0.5 / 1.73, math.log(4 / 0.8), math.log(1.5 / 0.6),
                math.log(1.6 / 1.73), math.cos(0.4), math.sin(0.4)]
    np.testing.assert_allclose(coder.encode(box, point, np.array([1]))[0], expected, rtol=1e-12)
    plain = PointResidualCoder(use_mean_size=False).encode(box, point)
    np.testing.assert_allclose(plain[0], [0.5, 0.5, -0.5, math.log(4), math.log(1.5), math.log(1.6),
                                          math.cos(0.4), math.sin(0.4)], rtol=1e-12)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), sincos=st.booleans(), extra=st.sampled_from([0, 2]),
       kind_dtype=st.sampled_from(KINDS))
def test_residual_round_trip(seed, sincos, extra, kind_dtype):
    kind, dtype = kind_dtype
    rng = np.random.default_rng(seed)
    boxes, anchors = random_boxes(rng, (2, 5), extra), random_boxes(rng, (2, 5), extra)
    coder = ResidualCoder(box_size=7 + extra, encode_angle_by_sincos=sincos)
    b, a = to(boxes, kind, dtype), to(anchors, kind, dtype)
    codes = coder.encode(b, a)
    assert tuple(codes.shape) == (2, 5, coder.code_size)
    back = np.asarray(coder.decode(codes, a), dtype=np.float64)
    rtol = 2e-5 if dtype == np.float32 else 1e-11
    if sincos:  # atan2 returns the heading modulo 2 pi
        np.testing.assert_allclose(limit_period(back[..., 6] - boxes[..., 6]), 0, atol=rtol * 40)
        back[..., 6] = boxes[..., 6]
    np.testing.assert_allclose(back, boxes, rtol=rtol, atol=rtol * 40)
    # and encode(decode(c)) == c for arbitrary codes
    free_codes = rng.normal(size=(2, 5, coder.code_size))
    # inside the cap
    free_codes[..., 3:6] = np.clip(free_codes[..., 3:6], 0.1 - MAX_LOG_SIZE_RATIO, MAX_LOG_SIZE_RATIO - 0.1)
    free = to(free_codes, kind, dtype)
    if sincos:
        return  # a (cos, sin) pair off the unit circle is projected by atan2: not invertible
    again = np.asarray(coder.encode(coder.decode(free, a), a), dtype=np.float64)
    np.testing.assert_allclose(again, np.asarray(free, dtype=np.float64), rtol=rtol * 10, atol=rtol * 100)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), use_mean=st.booleans(), extra=st.sampled_from([0, 2]),
       kind_dtype=st.sampled_from(KINDS))
def test_point_residual_round_trip(seed, use_mean, extra, kind_dtype):
    kind, dtype = kind_dtype
    rng = np.random.default_rng(seed)
    boxes = random_boxes(rng, (11,), extra)
    points = boxes[:, :3] + rng.normal(size=(11, 3))
    labels = rng.integers(0, 3, 11)
    coder = PointResidualCoder(MEAN_SIZES if use_mean else None, use_mean_size=use_mean, box_size=7 + extra)
    b, p = to(boxes, kind, dtype), to(points, kind, dtype)
    lab = labels if kind == "numpy" else torch.from_numpy(labels)
    codes = coder.encode(b, p, lab)
    assert tuple(codes.shape) == (11, 8 + extra)
    back = np.asarray(coder.decode(codes, p, lab), dtype=np.float64)
    rtol = 2e-5 if dtype == np.float32 else 1e-11
    np.testing.assert_allclose(limit_period(back[:, 6] - boxes[:, 6]), 0, atol=rtol * 40)
    back[:, 6] = boxes[:, 6]
    np.testing.assert_allclose(back, boxes, rtol=rtol, atol=rtol * 40)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_decoded_sizes_are_capped_so_diverging_codes_stay_finite(kind):
    assert MAX_LOG_SIZE_RATIO == pytest.approx(math.log(62.5))
    anchors = np.array([[0.0, 0, 0, 3.9, 1.6, 1.56, 0.3]], np.float32)
    codes = np.array([[0.1, -0.2, 0.3, 200.0, 1.0, -300.0, 0.1]], np.float32)  # exp(200) overflows float32
    a, c = (anchors, codes) if kind == "numpy" else (torch.from_numpy(anchors), torch.from_numpy(codes))
    out = np.asarray(ResidualCoder().decode(c, a))
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[0, 3:6], [3.9 * 62.5, 1.6 * math.e, 1.56 / 62.5], rtol=1e-5)
    point = PointResidualCoder(use_mean_size=False)
    pc = np.zeros((1, 8), np.float32)
    pc[0, 3], pc[0, 6] = 150.0, 1.0
    pts = np.zeros((1, 3), np.float32)
    pc_, pts_ = (pc, pts) if kind == "numpy" else (torch.from_numpy(pc), torch.from_numpy(pts))
    np.testing.assert_allclose(np.asarray(point.decode(pc_, pts_))[0, 3:6], [62.5, 1.0, 1.0], rtol=1e-5)
    if kind == "torch":  # below the cap the gradient is exp(t) * anchor; above it, zero
        t = torch.tensor([[0.0, 0, 0, 0.5, 10.0, 0, 0]], requires_grad=True)
        ResidualCoder().decode(t, torch.from_numpy(anchors))[0, 3:5].sum().backward()
        torch.testing.assert_close(t.grad[0, 3:5], torch.tensor([3.9 * math.exp(0.5), 0.0]))


def test_labels_select_the_mean_size():
    coder = PointResidualCoder(MEAN_SIZES)
    box = np.array([[0, 0, 0, 1.0, 1.0, 1.0, 0.0]] * 3)
    codes = coder.encode(box, np.zeros((3, 3)), np.array([0, 1, 2]))
    np.testing.assert_allclose(codes[:, 3:6], -np.log(np.array(MEAN_SIZES)), rtol=1e-12)
    decoded = coder.decode(np.zeros((3, 8)) + [0, 0, 0, 0, 0, 0, 1, 0], np.zeros((3, 3)), np.array([2, 0, 1]))
    np.testing.assert_allclose(decoded[:, 3:6], np.array(MEAN_SIZES)[[2, 0, 1]])


def test_broadcasting_anchors_over_a_batch():
    rng = np.random.default_rng(0)
    anchors = random_boxes(rng, (6,))
    boxes = random_boxes(rng, (3, 6))
    coder = ResidualCoder()
    codes = coder.encode(boxes, anchors)
    assert codes.shape == (3, 6, 7)
    np.testing.assert_allclose(codes[1], coder.encode(boxes[1], anchors))
    np.testing.assert_allclose(coder.decode(codes, anchors), boxes, rtol=1e-11, atol=1e-10)


def test_torch_decode_is_differentiable():
    rng = np.random.default_rng(1)
    anchors = torch.from_numpy(random_boxes(rng, (4,)))
    codes = torch.tensor(rng.normal(size=(4, 8)) * 0.3, requires_grad=True)
    coder = ResidualCoder(encode_angle_by_sincos=True)
    assert torch.autograd.gradcheck(lambda c: coder.decode(c, anchors), (codes,))
    pcoder = PointResidualCoder(MEAN_SIZES)
    labels = torch.tensor([0, 2, 1, 1])
    assert torch.autograd.gradcheck(lambda c: pcoder.decode(c, anchors[:, :3], labels), (codes,))
    boxes = torch.tensor(random_boxes(rng, (4,)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda b: coder.encode(b, anchors), (boxes,))


def test_configs():
    assert ResidualCoder.from_config(ResidualCoderConfig(9, True)).code_size == 10
    assert ResidualCoder().code_size == 7
    pc = PointResidualCoder.from_config(PointResidualCoderConfig(MEAN_SIZES))
    assert pc.code_size == 8 and pc.num_classes == 3
    with pytest.raises(ValueError, match="box_size: expected an int >= 7"):
        ResidualCoderConfig(6)
    with pytest.raises(ValueError, match="mean_sizes: expected per-class"):
        PointResidualCoderConfig(None, use_mean_size=True)
    with pytest.raises(ValueError, match="mean_sizes: expected finite positive"):
        PointResidualCoderConfig(((1.0, 0.0, 1.0),))
    with pytest.raises(ValueError, match=r"mean_sizes: expected shape \(num_classes, 3\)"):
        PointResidualCoderConfig(((1.0, 1.0),))
    with pytest.raises(ValueError, match="mean_sizes: given although use_mean_size is False"):
        PointResidualCoderConfig(MEAN_SIZES, use_mean_size=False)
    with pytest.raises(AttributeError):
        ResidualCoderConfig().box_size = 9  # frozen


def test_empty_inputs():
    coder = ResidualCoder(encode_angle_by_sincos=True)
    empty = np.zeros((0, 7))
    assert coder.encode(empty, empty).shape == (0, 8)
    assert coder.decode(np.zeros((0, 8)), empty).shape == (0, 7)
    pc = PointResidualCoder(MEAN_SIZES)
    t = torch.zeros(0, 7)
    assert tuple(pc.encode(t, torch.zeros(0, 3), torch.zeros(0, dtype=torch.int64)).shape) == (0, 8)


def test_errors_name_the_argument():
    coder = ResidualCoder()
    good = np.array([[0, 0, 0, 1, 1, 1, 0.0]])
    with pytest.raises(ValueError, match=r"boxes: expected shape \(\*, 7\)"):
        coder.encode(np.zeros((1, 9)), good)
    with pytest.raises(ValueError, match=r"codes: expected shape \(\*, 7\)"):
        coder.decode(np.zeros((1, 8)), good)
    with pytest.raises(ValueError, match="anchors: expected positive sizes"):
        coder.encode(good, np.zeros((1, 7)))
    with pytest.raises(ValueError, match="boxes: expected finite"):
        coder.encode(good * np.nan, good)
    with pytest.raises(ValueError, match="anchors: expected the same array kind as boxes"):
        coder.encode(good, torch.from_numpy(good))
    with pytest.raises(ValueError, match=r"anchors: expected leading axes that broadcast with boxes's"):
        coder.encode(np.repeat(good, 2, axis=0), np.repeat(good, 3, axis=0))
    pc = PointResidualCoder(MEAN_SIZES)
    with pytest.raises(ValueError, match=r"points: expected leading axes that broadcast with codes's"):
        pc.decode(np.zeros((2, 8)), np.zeros((3, 3)), np.array([0]))
    with pytest.raises(ValueError, match="labels: expected 0-based class labels"):
        pc.encode(good, np.zeros((1, 3)))
    with pytest.raises(ValueError,
                       match=r"labels: expected 0-based labels in \[0, 3\), got values in \[3, 3\]"):
        pc.encode(good, np.zeros((1, 3)), np.array([3]))
    with pytest.raises(ValueError, match="labels: expected an integer array"):
        pc.encode(good, np.zeros((1, 3)), np.array([0.0]))
    with pytest.raises(ValueError, match=r"labels: expected a shape that broadcasts with \(2,\)"):
        pc.encode(np.repeat(good, 2, axis=0), np.zeros((2, 3)), np.array([0, 1, 2]))
    with pytest.raises(ValueError, match="labels: expected the same array kind as codes"):
        pc.decode(np.zeros((1, 8)), np.zeros((1, 3)), torch.tensor([0]))
    with pytest.raises(ValueError, match=r"points: expected shape \(\*, >=3\)"):
        pc.decode(np.zeros((1, 8)), np.zeros((1, 2)), np.array([0]))
