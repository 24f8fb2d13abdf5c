"""geometry: corner order pinned by hand, properties by hypothesis, numpy/torch x float32/float64."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from apro3d.box_ops import (
    bev_corners,
    corners,
    enlarge,
    limit_period,
    points_to_box_frame,
    rotate_points_z,
)
from apro3d.box_ops.geometry import CORNER_SIGNS
from apro3d.box_ops.testing import DEGENERATE_CASES
from apro3d.box_ops.testing import boxes as box_strategy

README = Path(__file__).resolve().parents[1] / "README.md"

finite = dict(allow_nan=False, allow_infinity=False)


# centres stay within 80 m: the shoelace check below works in world coordinates
NEAR_CASES = [c for c in DEGENERATE_CASES if c not in ("outlier", "huge_offset")]


def boxes_strategy(max_n=6, extra_cols=0):
    return box_strategy(count=(0, max_n), centre=(-80.0, 80.0), z=(-80.0, 80.0), size=(0.01, 50.0),
                        heading=(-10.0, 10.0), columns=7 + extra_cols, degenerate=NEAR_CASES)


def as_kind(x: np.ndarray, kind: str, dtype):
    if kind == "numpy":
        return x.astype(dtype)
    return torch.from_numpy(x).to({np.float32: torch.float32, np.float64: torch.float64}[dtype])


KINDS = [("numpy", np.float32), ("numpy", np.float64), ("torch", np.float32), ("torch", np.float64)]


def test_corner_order_by_hand():
    # box of size (4, 2, 1) at (10, 20, 30) facing +y (heading 90 degrees): its front (+dx/2)
    # points to +y, its left (+dy/2) to -x
    box = np.array([[10.0, 20.0, 30.0, 4.0, 2.0, 1.0, math.pi / 2]])
    expected = np.array([
        [9, 22, 29.5],   # 0 front-left-bottom
        [11, 22, 29.5],  # 1 front-right-bottom
        [11, 18, 29.5],  # 2 rear-right-bottom
        [9, 18, 29.5],   # 3 rear-left-bottom
        [9, 22, 30.5],   # 4..7 the same on top
        [11, 22, 30.5],
        [11, 18, 30.5],
        [9, 18, 30.5],
    ])
    np.testing.assert_allclose(corners(box)[0], expected, atol=1e-12)
    # footprint, counter-clockwise: front-left, rear-left, rear-right, front-right
    np.testing.assert_allclose(bev_corners(box)[0], [[9, 22], [9, 18], [11, 18], [11, 22]], atol=1e-12)


def test_readme_documents_the_same_corner_order():
    text = README.read_text()
    rows = {}
    for axis in ("sx", "sy", "sz"):
        m = re.search(rf"^\s*{axis}((?:\s+[+-]1){{8}})\s*$", text, flags=re.M)
        assert m, f"README lacks the {axis} row of the corner table"
        rows[axis] = [int(v) for v in m.group(1).split()]
    np.testing.assert_array_equal(np.array([rows["sx"], rows["sy"], rows["sz"]]).T, CORNER_SIGNS)


@settings(max_examples=60, deadline=None)
@given(boxes=boxes_strategy())
def test_corners_properties(boxes):
    c = corners(boxes)
    assert c.shape == (len(boxes), 8, 3)
    # the centroid is the box centre; edges have the box's lengths
    np.testing.assert_allclose(c.mean(axis=1), boxes[:, :3], atol=1e-9)
    scale = 1e-9 * (1 + np.abs(boxes[:, :3]).max(initial=0))
    np.testing.assert_allclose(np.linalg.norm(c[:, 0] - c[:, 3], axis=-1), boxes[:, 3], atol=scale)
    np.testing.assert_allclose(np.linalg.norm(c[:, 0] - c[:, 1], axis=-1), boxes[:, 4], atol=scale)
    np.testing.assert_allclose(c[:, 4, 2] - c[:, 0, 2], boxes[:, 5], atol=scale)
    # in each box's own frame the corners are exactly the documented sign pattern
    local = points_to_box_frame(c, boxes)
    np.testing.assert_allclose(local, CORNER_SIGNS[None] * boxes[:, None, 3:6] / 2, atol=scale)
    # the front (heading direction) is +x in the box frame
    front = (c[:, 0, :2] + c[:, 1, :2]) / 2 - boxes[:, :2]
    np.testing.assert_allclose(front, np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], -1)
                               * boxes[:, 3:4] / 2, atol=scale)


@settings(max_examples=60, deadline=None)
@given(boxes=boxes_strategy())
def test_bev_corners_counter_clockwise(boxes):
    b = bev_corners(boxes)
    assert b.shape == (len(boxes), 4, 2)
    x, y = b[..., 0], b[..., 1]
    area = 0.5 * (x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1)  # shoelace
    np.testing.assert_allclose(area, boxes[:, 3] * boxes[:, 4], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(b, corners(boxes)[:, [0, 3, 2, 1], :2], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(points=hnp.arrays(np.float64, (3, 5, 4), elements=st.floats(-100, 100, **finite)),
       angles=hnp.arrays(np.float64, (3,), elements=st.floats(-7, 7, **finite)))
def test_rotate_points_z_matches_rotation_matrices(points, angles):
    out = rotate_points_z(points, angles)
    for n, a in enumerate(angles):
        rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        np.testing.assert_allclose(out[n, :, :3], points[n, :, :3] @ rot.T, atol=1e-9)
    np.testing.assert_array_equal(out[..., 3], points[..., 3])  # extra columns carried
    np.testing.assert_allclose(rotate_points_z(out, -angles), points, atol=1e-9)
    # single-frame form with a scalar angle
    np.testing.assert_allclose(rotate_points_z(points[1], float(angles[1])), out[1], atol=1e-12)
    np.testing.assert_allclose(rotate_points_z(points[1], np.float64(angles[1])), out[1], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(boxes=boxes_strategy(max_n=4),
       points=hnp.arrays(np.float64, (7, 4), elements=st.floats(-100, 100, **finite)))
def test_points_to_box_frame_broadcasting_and_inverse(boxes, points):
    every = points_to_box_frame(points, boxes)  # (M, P, 4)
    assert every.shape == (len(boxes), 7, 4)
    grouped = points_to_box_frame(np.broadcast_to(points, (len(boxes), 7, 4)).copy(), boxes)
    np.testing.assert_allclose(grouped, every, atol=1e-12)
    for m, box in enumerate(boxes):
        np.testing.assert_allclose(points_to_box_frame(points, box), every[m], atol=1e-12)
        # inverse: rotate back by +heading and add the centre
        back = rotate_points_z(every[m], float(box[6]))
        np.testing.assert_allclose(back[:, :3] + box[:3], points[:, :3], atol=1e-9)
        np.testing.assert_array_equal(every[m, :, 3], points[:, 3])


@settings(max_examples=100, deadline=None)
@given(val=hnp.arrays(np.float64, (6,), elements=st.floats(-1e3, 1e3, **finite)),
       offset=st.sampled_from([0.0, 0.5, 1.0]), period=st.sampled_from([math.pi, 2 * math.pi, 1.0]))
def test_limit_period_range_and_congruence(val, offset, period):
    out = limit_period(val, offset, period)
    tol = 1e-9 * (1 + np.abs(val).max())
    assert (out >= -offset * period - tol).all() and (out < (1 - offset) * period + tol).all()
    k = (val - out) / period
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)
    np.testing.assert_allclose(limit_period(float(val[0]), offset, period), out[0])


def test_limit_period_by_hand():
    np.testing.assert_allclose(limit_period(np.array([3.5, -3.5, math.pi, -math.pi, 7.0])),
                               [3.5 - 2 * math.pi, 2 * math.pi - 3.5, -math.pi, -math.pi,
                                7.0 - 2 * math.pi])
    assert limit_period(4.0, offset=0.0, period=3.0) == pytest.approx(1.0)
    assert limit_period(-1.0, offset=0.0, period=3.0) == pytest.approx(2.0)


@pytest.mark.parametrize("kind,dtype", KINDS)
def test_kind_dtype_and_device_are_kept(kind, dtype):
    rng = np.random.default_rng(1)
    boxes64 = np.column_stack([rng.normal(size=(5, 3)), rng.uniform(1, 3, (5, 3)),
                               rng.uniform(-3, 3, (5, 1)), rng.normal(size=(5, 2))])
    points64 = rng.normal(size=(5, 6, 4))
    boxes, points = as_kind(boxes64, kind, dtype), as_kind(points64, kind, dtype)
    ref = {
        "corners": corners(boxes64), "bev": bev_corners(boxes64),
        "rot": rotate_points_z(points64, boxes64[:, 6]), "frame": points_to_box_frame(points64, boxes64),
        "limit": limit_period(boxes64[:, 6]), "enlarge": enlarge(boxes64, 0.5),
    }
    got = {
        "corners": corners(boxes), "bev": bev_corners(boxes),
        "rot": rotate_points_z(points, boxes[:, 6]), "frame": points_to_box_frame(points, boxes),
        "limit": limit_period(boxes[:, 6]), "enlarge": enlarge(boxes, 0.5),
    }
    tol = 1e-5 if dtype == np.float32 else 1e-12
    for name, value in got.items():
        if kind == "numpy":
            assert isinstance(value, np.ndarray) and value.dtype == dtype, name
        else:
            assert isinstance(value, torch.Tensor) and value.dtype == boxes.dtype, name
            assert value.device == boxes.device
            value = value.numpy()
        np.testing.assert_allclose(value, ref[name], atol=tol * 10, rtol=tol, err_msg=name)
    assert got["enlarge"].shape == (5, 9)  # velocity columns carried


def test_torch_autograd_through_corners_and_box_frame():
    rng = np.random.default_rng(4)
    boxes = torch.tensor(np.column_stack([rng.normal(size=(3, 3)), rng.uniform(1, 3, (3, 3)),
                                          rng.uniform(-3, 3, (3, 1))]), requires_grad=True)
    points = torch.tensor(rng.normal(size=(3, 4, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(corners, (boxes,))
    assert torch.autograd.gradcheck(points_to_box_frame, (points, boxes))
    assert torch.autograd.gradcheck(lambda b: enlarge(b, 0.2), (boxes,))
    assert torch.autograd.gradcheck(lambda p, b: rotate_points_z(p, b[:, 6]), (points, boxes))


def test_enlarge_values_and_per_box_margin():
    boxes = np.array([[0, 0, 0, 1, 2, 3, 0.5, 7.0], [1, 1, 1, 2, 2, 2, -0.5, 8.0]])
    np.testing.assert_array_equal(enlarge(boxes, 1.0)[:, 3:6], boxes[:, 3:6] + 1)
    np.testing.assert_array_equal(enlarge(boxes, np.array([0.1, 0.2, 0.3]))[:, 3:6],
                                  boxes[:, 3:6] + [0.1, 0.2, 0.3])
    per_box = np.array([[0.5, 0.5, 0.5], [0, 0, 1.0]])
    out = enlarge(boxes, per_box)
    np.testing.assert_array_equal(out[:, 3:6], boxes[:, 3:6] + per_box)
    np.testing.assert_array_equal(out[:, [0, 1, 2, 6, 7]], boxes[:, [0, 1, 2, 6, 7]])
    assert enlarge(boxes.astype(np.float32), np.array([0.1, 0.2, 0.3])).dtype == np.float32


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_empty_inputs(kind):
    empty = as_kind(np.zeros((0, 7)), kind, np.float32)
    assert tuple(corners(empty).shape) == (0, 8, 3)
    assert tuple(bev_corners(empty).shape) == (0, 4, 2)
    assert tuple(enlarge(empty, 0.3).shape) == (0, 7)
    assert tuple(limit_period(empty[:, 6]).shape) == (0,)
    pts = as_kind(np.zeros((0, 5, 3)), kind, np.float32)
    assert tuple(rotate_points_z(pts, empty[:, 6]).shape) == (0, 5, 3)
    assert tuple(points_to_box_frame(pts, empty).shape) == (0, 5, 3)
    assert tuple(points_to_box_frame(as_kind(np.zeros((4, 3)), kind, np.float32), empty).shape) == (0, 4, 3)


def test_errors_name_the_argument():
    good = np.array([[0, 0, 0, 1, 1, 1, 0.0]])
    with pytest.raises(ValueError,
                       match=r"boxes: expected shape \(\*, >=7\), got numpy array of shape \(2, 6\)"):
        corners(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="boxes: expected positive sizes"):
        bev_corners(np.array([[0, 0, 0, 1, -1, 1, 0.0]]))
    with pytest.raises(ValueError, match="boxes: expected finite"):
        corners(np.array([[0, 0, np.inf, 1, 1, 1, 0.0]]))
    with pytest.raises(ValueError, match="boxes: expected dtype float32 or float64"):
        corners(np.ones((1, 7), dtype=np.int64))
    with pytest.raises(ValueError, match="boxes: expected a numpy array or torch tensor"):
        corners([[0, 0, 0, 1, 1, 1, 0]])
    with pytest.raises(ValueError, match=r"angles: expected an array of shape \(2,\)"):
        rotate_points_z(np.zeros((2, 3, 3)), 0.5)
    with pytest.raises(ValueError, match=r"angles: expected shape \(2,\)"):
        rotate_points_z(np.zeros((2, 3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match=r"points: expected shape \(\*, >=3\)"):
        rotate_points_z(np.zeros((3, 2)), 0.5)
    with pytest.raises(ValueError, match="angles: expected the same array kind as points"):
        rotate_points_z(np.zeros((1, 3, 3)), torch.zeros(1, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"points: expected shape \(1, \*, >=3\)"):
        points_to_box_frame(np.zeros((2, 3, 3)), good)
    with pytest.raises(ValueError, match="boxes: expected the same array kind as points"):
        points_to_box_frame(np.zeros((3, 3)), torch.from_numpy(good))
    with pytest.raises(ValueError, match="val: expected a finite value"):
        limit_period(float("nan"))
    with pytest.raises(ValueError, match="period: expected a positive"):
        limit_period(1.0, period=0.0)
    with pytest.raises(ValueError, match="extra_xyz: enlarging by"):
        enlarge(good, -1.0)
    with pytest.raises(ValueError, match=r"extra_xyz: expected shape \(3,\)"):
        enlarge(good, np.zeros(2))


def test_zero_dim_angles():
    pts = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 3.0]])
    expected = [[0.0, 1.0, 2.0], [-1.0, 0.0, 3.0]]
    np.testing.assert_allclose(rotate_points_z(pts, np.array(math.pi / 2)), expected, atol=1e-12)
    out = rotate_points_z(torch.from_numpy(pts), torch.tensor(math.pi / 2, dtype=torch.float64))
    assert isinstance(out, torch.Tensor)
    np.testing.assert_allclose(out.numpy(), expected, atol=1e-12)


@pytest.mark.needs_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_tensors_stay_on_the_device(dtype):
    from apro3d.box_ops import PointResidualCoder, ResidualCoder

    rng = np.random.default_rng(8)
    boxes = torch.tensor(np.column_stack([rng.normal(size=(6, 3)), rng.uniform(1, 3, (6, 3)),
                                          rng.uniform(-3, 3, (6, 1))]), dtype=dtype)
    points = torch.tensor(rng.normal(size=(6, 5, 4)), dtype=dtype)
    gpu_b, gpu_p = boxes.cuda(), points.cuda()
    coder, pcoder = ResidualCoder(encode_angle_by_sincos=True), PointResidualCoder([[3.9, 1.6, 1.56]])
    labels = torch.zeros(6, dtype=torch.int64)
    pairs = [
        (corners(gpu_b), corners(boxes)),
        (bev_corners(gpu_b), bev_corners(boxes)),
        (rotate_points_z(gpu_p, gpu_b[:, 6]), rotate_points_z(points, boxes[:, 6])),
        (points_to_box_frame(gpu_p, gpu_b), points_to_box_frame(points, boxes)),
        (limit_period(gpu_b[:, 6]), limit_period(boxes[:, 6])),
        (enlarge(gpu_b, 0.5), enlarge(boxes, 0.5)),
        (coder.encode(gpu_b, gpu_b.flip(0)), coder.encode(boxes, boxes.flip(0))),
        (pcoder.encode(gpu_b, gpu_p[:, 0], labels.cuda()), pcoder.encode(boxes, points[:, 0], labels)),
    ]
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for gpu, cpu in pairs:
        assert gpu.is_cuda and gpu.dtype == dtype
        torch.testing.assert_close(gpu.cpu(), cpu, atol=tol, rtol=tol)
