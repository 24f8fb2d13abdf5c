"""points_in_boxes / points_in_boxes_mask against the brute-force check in each box's frame of
``apro3d.box_ops.testing`` (itself checked against trimesh face planes in test_testing.py)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings

from apro3d.box_ops import enlarge, points_in_boxes, points_in_boxes_mask
from apro3d.box_ops.testing import boxes as box_strategy
from apro3d.box_ops.testing import reference_points_in_boxes, reference_points_in_boxes_mask, scenes


def random_scene(rng: np.random.Generator, n_boxes: int, n_points: int, dtype=np.float64):
    """Car/pedestrian-sized rotated boxes, half of the points sampled inside (or near) them."""
    boxes = np.column_stack([
        rng.uniform(0, 40, n_boxes), rng.uniform(-20, 20, n_boxes), rng.uniform(-2, 0, n_boxes),
        rng.uniform(0.5, 5, n_boxes), rng.uniform(0.5, 2.5, n_boxes), rng.uniform(1, 2, n_boxes),
        rng.uniform(-4, 4, n_boxes),
    ])
    uniform = np.column_stack([rng.uniform(-2, 42, n_points), rng.uniform(-22, 22, n_points),
                               rng.uniform(-3, 1, n_points)])
    if n_boxes:
        which = rng.integers(0, n_boxes, n_points)
        local = rng.uniform(-0.6, 0.6, (n_points, 3)) * boxes[which, 3:6]
        c, s = np.cos(boxes[which, 6]), np.sin(boxes[which, 6])
        near = boxes[which, :3] + np.column_stack([local[:, 0] * c - local[:, 1] * s,
                                                   local[:, 0] * s + local[:, 1] * c, local[:, 2]])
        uniform[::2] = near[::2]
    points = np.column_stack([uniform, rng.uniform(0, 1, n_points)])  # x, y, z, intensity
    return points.astype(dtype), boxes.astype(dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_random_scenes_equal_brute_force(dtype, kind):
    rng = np.random.default_rng(7)
    # 40000 points take the multi-threaded path (16384 and more), the others the calling thread's
    for n_boxes, n_points in [(1, 500), (13, 3000), (64, 4000), (64, 40000)]:
        points, boxes = random_scene(rng, n_boxes, n_points, dtype)
        ref = reference_points_in_boxes_mask(points, boxes)
        assert 0 < ref.sum() < ref.size  # the scene exercises both outcomes
        p, b = (points, boxes) if kind == "numpy" else (torch.from_numpy(points), torch.from_numpy(boxes))
        idx, mask = points_in_boxes(p, b), points_in_boxes_mask(p, b)
        if kind == "torch":
            assert isinstance(idx, torch.Tensor) and idx.dtype == torch.int64
            assert isinstance(mask, torch.Tensor) and mask.dtype == torch.bool
            idx, mask = idx.numpy(), mask.numpy()
        else:
            assert idx.dtype == np.int64 and mask.dtype == np.bool_
        np.testing.assert_array_equal(mask, ref)
        np.testing.assert_array_equal(idx, reference_points_in_boxes(points, boxes))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scene=scenes(boxes=box_strategy(count=(0, 20), size=(0.01, 50.0), centre=(-20.0, 40.0), z=(-2.0, 0.0),
                                       layout="clustered", degenerate=True), points=(0, 300)))
def test_property_equals_brute_force(scene):
    # 1 cm boxes to 50 m boxes in one grid; points on faces, edges and corners
    points, boxes = scene
    ref = reference_points_in_boxes_mask(points, boxes)
    np.testing.assert_array_equal(points_in_boxes_mask(points, boxes), ref)
    np.testing.assert_array_equal(points_in_boxes(points, boxes), reference_points_in_boxes(points, boxes))


def face_scene(extra=(0.0, 0.0, 0.0)):
    """Axis-aligned boxes at dyadic coordinates, points exactly on the faces, edges and corners of
    the boxes grown by ``extra`` and 2**-40 m outside them. All coordinates are dyadic and small, so
    the subtraction of the centre and every comparison in the check are exact."""
    boxes = np.array([[1.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.0],
                      [-3.25, 0.5, 0.25, 0.5, 1.0, 2.0, 0.0]])
    pts, inside = [], []
    for b in boxes:
        c, h = b[:3], (b[3:6] + np.asarray(extra)) / 2
        for sx in (-1, 0, 1):
            for sy in (-1, 0, 1):
                for sz in (-1, 0, 1):
                    on = c + np.array([sx, sy, sz]) * h
                    pts.append(on)
                    inside.append(True)
                    for axis in range(3):
                        sign = (sx, sy, sz)[axis]
                        if sign == 0:
                            continue
                        out = on.copy()
                        out[axis] += sign * 2.0**-40
                        pts.append(out)
                        inside.append(False)
    return np.array(pts), boxes, np.array(inside)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
@pytest.mark.parametrize("extra", [0.0, 0.5, (0.5, 0.25, 1.0)])
def test_points_on_faces_are_inside(kind, extra):
    points, boxes, inside = face_scene(extra)
    ref = reference_points_in_boxes_mask(points, boxes, extra)
    assert (ref.any(axis=1) == inside).all()  # the oracle agrees with the construction
    p, b = (points, boxes) if kind == "numpy" else (torch.from_numpy(points), torch.from_numpy(boxes))
    mask = np.asarray(points_in_boxes_mask(p, b, extra=extra))
    np.testing.assert_array_equal(mask, ref)
    np.testing.assert_array_equal(np.asarray(points_in_boxes(p, b, extra=extra)) >= 0, inside)


@pytest.mark.parametrize("extra", [0.3, (0.2, 0.0, 1.0), np.array([0.5, 0.25, 0.125])])
def test_extra_is_added_to_the_size(extra):
    rng = np.random.default_rng(3)
    points, boxes = random_scene(rng, 10, 2000)
    grown = enlarge(boxes, np.broadcast_to(np.asarray(extra, dtype=np.float64), (3,)).copy())
    ref = reference_points_in_boxes_mask(points, grown)
    np.testing.assert_array_equal(points_in_boxes_mask(points, boxes, extra=extra), ref)
    np.testing.assert_array_equal(points_in_boxes(points, boxes, extra=extra), reference_points_in_boxes(points, grown))
    assert ref.sum() > reference_points_in_boxes_mask(points, boxes).sum()


def test_overlapping_boxes_lowest_index_wins():
    boxes = np.array([[0, 0, 0, 4, 4, 4, 0.3], [0, 0, 0, 2, 2, 2, 0.0], [0.5, 0, 0, 4, 4, 4, 1.0]])
    points = np.array([[0.0, 0, 0], [1.9, 0, 0], [2.4, 0.1, 0], [9, 9, 9]])
    idx = points_in_boxes(points, boxes[::-1].copy())
    mask = points_in_boxes_mask(points, boxes[::-1].copy())
    ref = reference_points_in_boxes_mask(points, boxes[::-1])
    np.testing.assert_array_equal(mask, ref)
    assert idx.tolist() == reference_points_in_boxes(points, boxes[::-1]).tolist()
    assert idx[0] == 0 and idx[3] == -1  # the centre lies in all three boxes


def test_far_apart_tiny_boxes():
    # boxes 1 cm wide spread over 10 km: the grid's cell count is capped, results stay exact
    rng = np.random.default_rng(5)
    centres = rng.uniform(-5000, 5000, (50, 3))
    boxes = np.column_stack([centres, np.full((50, 3), 0.01), rng.uniform(-3, 3, 50)])
    points = np.concatenate([centres + rng.uniform(-0.006, 0.006, (50, 3)),
                             rng.uniform(-5000, 5000, (500, 3))])
    ref = reference_points_in_boxes_mask(points, boxes)
    assert ref.sum() >= 10
    np.testing.assert_array_equal(points_in_boxes_mask(points, boxes), ref)
    np.testing.assert_array_equal(points_in_boxes(points, boxes), reference_points_in_boxes(points, boxes))


def test_strided_points_and_mixed_dtypes():
    rng = np.random.default_rng(11)
    points, boxes = random_scene(rng, 8, 1000, np.float32)
    view = points[:, [3, 0, 1, 2]][:, 1:]  # a non-contiguous view
    assert not view.flags.c_contiguous
    ref = reference_points_in_boxes_mask(points, boxes.astype(np.float64))
    np.testing.assert_array_equal(points_in_boxes_mask(view, boxes.astype(np.float64)), ref)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_empty_inputs(kind):
    conv = (lambda a: a) if kind == "numpy" else torch.from_numpy
    pts = conv(np.zeros((0, 4), np.float32))
    boxes = conv(np.array([[0, 0, 0, 1, 1, 1, 0]], np.float32))
    no_boxes = conv(np.zeros((0, 7), np.float32))
    some = conv(np.zeros((5, 3), np.float32))
    assert tuple(points_in_boxes(pts, boxes).shape) == (0,)
    assert tuple(points_in_boxes_mask(pts, boxes).shape) == (0, 1)
    assert np.asarray(points_in_boxes(some, no_boxes)).tolist() == [-1] * 5
    assert tuple(points_in_boxes_mask(some, no_boxes).shape) == (5, 0)


def test_input_errors_name_the_argument():
    pts = np.zeros((4, 3))
    boxes = np.array([[0, 0, 0, 1, 1, 1, 0.0]])
    with pytest.raises(ValueError, match=r"points: expected shape \(\*, >=3\)"):
        points_in_boxes(np.zeros((4, 2)), boxes)
    with pytest.raises(ValueError, match=r"boxes: expected shape \(\*, >=7\)"):
        points_in_boxes(pts, np.zeros((2, 6)))
    with pytest.raises(ValueError, match="boxes: expected positive sizes"):
        points_in_boxes(pts, np.array([[0, 0, 0, 1, 0, 1, 0.0]]))
    with pytest.raises(ValueError, match="points: expected finite"):
        points_in_boxes(np.array([[np.nan, 0, 0]]), boxes)
    with pytest.raises(ValueError, match="points: expected dtype float32 or float64"):
        points_in_boxes(np.zeros((4, 3), np.int32), boxes)
    with pytest.raises(ValueError, match="boxes: expected the same array kind as points"):
        points_in_boxes(pts, torch.from_numpy(boxes))
    with pytest.raises(ValueError, match="extra: expected a finite scalar or \\(3,\\)"):
        points_in_boxes(pts, boxes, extra=(1.0, 2.0))
    with pytest.raises(ValueError, match="extra: expected a finite scalar"):
        points_in_boxes(pts, boxes, extra="wide")
    with pytest.raises(ValueError, match="extra: expected a finite scalar"):
        points_in_boxes(pts, boxes, extra=float("inf"))
    with pytest.raises(ValueError, match="extra: a margin"):
        points_in_boxes_mask(pts, boxes, extra=-3.0)


@pytest.mark.needs_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_tensors_equal_cpu(dtype):
    rng = np.random.default_rng(2)
    points, boxes = random_scene(rng, 40, 20000)
    p = torch.from_numpy(points).to(dtype)
    b = torch.from_numpy(boxes).to(dtype)
    idx = points_in_boxes(p.cuda(), b.cuda(), extra=0.2)
    mask = points_in_boxes_mask(p.cuda(), b.cuda(), extra=0.2)
    assert idx.is_cuda and idx.dtype == torch.int64 and mask.is_cuda and mask.dtype == torch.bool
    ref = reference_points_in_boxes_mask(p.double().numpy(), b.double().numpy(), extra=0.2)
    # cos/sin come from torch on the GPU and numpy in the oracle: allow boundary ulps to differ
    assert (mask.cpu().numpy() != ref).sum() <= 2
    agree = (idx.cpu() == points_in_boxes(p, b, extra=0.2)).float().mean().item()
    assert agree > 0.9995


def test_cpu_use_imports_neither_numba_cuda_nor_torch():
    code = ("import sys, numpy as np\n"
            "from apro3d.box_ops import points_in_boxes, points_in_boxes_mask\n"
            "b = np.array([[0, 0, 0, 2, 2, 2, 0.3]])\n"
            "assert points_in_boxes(np.zeros((2, 3)), b).tolist() == [0, 0]\n"
            "assert points_in_boxes_mask(np.zeros((1, 3)), b).tolist() == [[True]]\n"
            "bad = [m for m in sys.modules if m.startswith('numba.cuda') or m == 'torch']\n"
            "assert not bad, bad\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_mixed_tiny_and_huge_boxes():
    # the median box is 2 cm wide, yet a few 50 m boxes must not blow the grid up
    rng = np.random.default_rng(9)
    tiny = np.column_stack([rng.uniform(-50, 50, (60, 3)), np.full((60, 3), 0.02), rng.uniform(-3, 3, 60)])
    huge = np.column_stack([rng.uniform(-50, 50, (40, 3)), rng.uniform(30, 50, (40, 3)),
                            rng.uniform(-3, 3, 40)])
    boxes = np.concatenate([tiny, huge])[rng.permutation(100)]
    points = np.concatenate([tiny[:, :3] + rng.uniform(-0.01, 0.01, (60, 3)),
                             rng.uniform(-60, 60, (3000, 3))])
    ref = reference_points_in_boxes_mask(points, boxes)
    np.testing.assert_array_equal(points_in_boxes_mask(points, boxes), ref)
    np.testing.assert_array_equal(points_in_boxes(points, boxes), reference_points_in_boxes(points, boxes))
