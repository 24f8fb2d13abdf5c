"""ROI point pooling against a brute-force reference (CPU kernel and the CUDA kernel on the simulator)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.box_ops import points_in_boxes_mask
from apro3d.box_ops.structures import PointFeatures
from apro3d.roi_refiners.pooling import pool_point_indices, pool_points

EXTRA = (0.5, 0.5, 0.5)


def brute_force(xyz, batch_index, rois, roi_frame, m, extra):
    """Per ROI: original indices of the first m points (in index order) of its frame inside the
    enlarged ROI (strict in x/y, inclusive in z), repeated cyclically; None when empty."""
    out = []
    for r in range(rois.shape[0]):
        x, y, z, dx, dy, dz, h = [float(v) for v in rois[r, :7]]
        dx, dy, dz = dx + extra[0], dy + extra[1], dz + extra[2]
        found = []
        for j in range(xyz.shape[0]):
            if int(batch_index[j]) != int(roi_frame[r]):
                continue
            px, py, pz = [float(v) for v in xyz[j]]
            sx, sy = px - x, py - y
            lx = sx * math.cos(h) + sy * math.sin(h)
            ly = -sx * math.sin(h) + sy * math.cos(h)
            if abs(pz - z) <= dz / 2 and abs(lx) < dx / 2 and abs(ly) < dy / 2:
                found.append(j)
        out.append(
            None if not found else [found[k % len(found)] for k in range(m)] if len(found) < m else found[:m]
        )
    return out


def canonical(p, roi):
    x, y, z, _, _, _, h = [float(v) for v in roi[:7]]
    sx, sy = p[0] - x, p[1] - y
    return [sx * math.cos(h) + sy * math.sin(h), -sx * math.sin(h) + sy * math.cos(h), p[2] - z]


def scene(seed, n=300, b=2, r=6):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [10.0, 10.0, 3.0], dtype=torch.float64
    )
    bi = torch.randint(0, b, (n,), generator=g)
    rois = torch.cat(
        [
            torch.rand(r, 3, generator=g, dtype=torch.float64) * torch.tensor([10.0, 10.0, 3.0]),
            0.3 + torch.rand(r, 3, generator=g, dtype=torch.float64) * 3,
            (torch.rand(r, 1, generator=g, dtype=torch.float64) - 0.5) * 7,
        ],
        1,
    )
    frame = torch.randint(0, b, (r,), generator=g)
    return xyz, bi, rois, frame


def _pf(xyz, bi):
    # feature = original index, so the pooled features tell which points were taken
    feats = torch.arange(xyz.shape[0], dtype=xyz.dtype).unsqueeze(1).repeat(1, 2)
    return PointFeatures(xyz=xyz, features=feats, batch_index=bi, stride=1)


def check_against_brute_force(xyz, bi, rois, frame, m, b):
    pooled = pool_points(_pf(xyz, bi), rois, frame, m, EXTRA, b)
    ref = brute_force(xyz.numpy(), bi.numpy(), rois.numpy(), frame.numpy(), m, EXTRA)
    for r, want in enumerate(ref):
        if want is None:
            assert bool(pooled.empty[r]) and int(pooled.count[r]) == 0
            assert float(pooled.features[r].abs().sum()) == 0 and float(pooled.xyz[r].abs().sum()) == 0
            continue
        assert not bool(pooled.empty[r])
        assert pooled.features[r, :, 0].long().tolist() == want
        expect_xyz = np.array([canonical(xyz[j].tolist(), rois[r]) for j in want])
        np.testing.assert_allclose(pooled.xyz[r].numpy(), expect_xyz, atol=1e-9)


@pytest.mark.parametrize("m", [1, 5, 40])
def test_pooling_matches_brute_force(m):
    xyz, bi, rois, frame = scene(0)
    check_against_brute_force(xyz, bi, rois, frame, m, 2)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), m=st.integers(1, 12), b=st.integers(1, 3))
def test_pooling_matches_brute_force_property(seed, m, b):
    xyz, bi, rois, frame = scene(seed, n=80, b=b, r=5)
    bi = bi % b
    frame = frame % b
    check_against_brute_force(xyz, bi, rois, frame, m, b)


def test_points_at_the_corners_are_pooled_as_brute_force_says():
    """Points a hair inside and outside each enlarged ROI's BEV corners, where a point's distance to the
    centre is the half diagonal: the kernel's distance pre-test must not drop the inside ones."""
    g = torch.Generator().manual_seed(7)
    rois = torch.cat(
        [
            torch.rand(6, 3, generator=g, dtype=torch.float64) * 20 - 10,
            0.3 + torch.rand(6, 3, generator=g, dtype=torch.float64) * 4,
            (torch.rand(6, 1, generator=g, dtype=torch.float64) - 0.5) * 7,
        ],
        1,
    )
    pts = []
    for roi in rois.tolist():
        x, y, z, dx, dy, _, h = roi
        hx, hy = (dx + EXTRA[0]) / 2, (dy + EXTRA[1]) / 2
        c, s = math.cos(h), math.sin(h)
        for sx, sy in [(1, 1), (1, -1), (-1, 1), (-1, -1)]:
            for f in (1 - 1e-9, 1 - 1e-12, 1 + 1e-12, 1 + 1e-9):
                lx, ly = sx * hx * f, sy * hy * f
                pts.append([x + lx * c - ly * s, y + lx * s + ly * c, z])
    xyz = torch.tensor(pts, dtype=torch.float64)
    bi = torch.zeros(len(pts), dtype=torch.int64)
    frame = torch.zeros(6, dtype=torch.int64)
    ref = brute_force(xyz.numpy(), bi.numpy(), rois.numpy(), frame.numpy(), 40, EXTRA)
    assert all(want is not None for want in ref)
    assert sum(len(set(w)) for w in ref) >= 6 * 4  # the 1 - 1e-9 corners at least
    check_against_brute_force(xyz, bi, rois, frame, 40, 1)


def test_counts_agree_with_box_ops_points_in_boxes():
    xyz, bi, rois, frame = scene(3, n=400, b=1, r=8)
    frame = torch.zeros_like(frame)
    pooled = pool_points(_pf(xyz, torch.zeros_like(bi)), rois, frame, 4, EXTRA, 1)
    mask = points_in_boxes_mask(xyz, rois, torch.tensor(EXTRA, dtype=torch.float64))
    assert pooled.count.tolist() == mask.sum(0).tolist()


def test_empty_and_single_point_rois():
    xyz = torch.tensor([[1.0, 1.0, 0.0], [5.0, 5.0, 0.0], [5.2, 5.0, 0.1]])
    bi = torch.zeros(3, dtype=torch.int64)
    rois = torch.tensor(
        [
            [1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.3],  # holds point 0 only
            [-9.0, -9.0, 0.0, 1.0, 1.0, 1.0, 0.0],  # holds nothing
            [5.1, 5.0, 0.0, 1.0, 1.0, 1.0, 0.0],
        ]
    )  # holds points 1, 2
    pooled = pool_points(_pf(xyz, bi), rois, torch.zeros(3, dtype=torch.int64), 4, EXTRA, 1)
    assert pooled.empty.tolist() == [False, True, False]
    assert pooled.count.tolist() == [1, 0, 2]
    assert pooled.features[0, :, 0].tolist() == [0, 0, 0, 0]
    np.testing.assert_allclose(pooled.xyz[0].numpy(), 0.0, atol=1e-6)  # the point is the ROI centre
    assert pooled.features[1].abs().sum() == 0 and pooled.xyz[1].abs().sum() == 0
    assert pooled.features[2, :, 0].tolist() == [1, 2, 1, 2]


def test_points_of_other_frames_are_not_pooled():
    xyz = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    bi = torch.tensor([1, 0])
    roi = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    pooled = pool_points(_pf(xyz, bi), roi, torch.tensor([0]), 2, EXTRA, 2)
    assert pooled.features[0, :, 0].tolist() == [1, 1]


def test_shuffle_draws_distinct_random_subsets():
    xyz, bi, rois, frame = scene(5, n=600, b=1, r=3)
    bi, frame = torch.zeros_like(bi), torch.zeros_like(frame)
    rois[:, 3:6] = 4.0
    ref = brute_force(xyz.numpy(), bi.numpy(), rois.numpy(), frame.numpy(), 10_000, EXTRA)
    torch.manual_seed(0)
    draws = [pool_points(_pf(xyz, bi), rois, frame, 6, EXTRA, 1, shuffle=True) for _ in range(2)]
    for r in range(3):
        inside = set(ref[r])
        assert len(inside) > 6
        picks = [set(d.features[r, :, 0].long().tolist()) for d in draws]
        assert all(len(p) == 6 and p <= inside for p in picks)
    assert any(draws[0].features[r, :, 0].tolist() != draws[1].features[r, :, 0].tolist() for r in range(3))


def test_detach_flag_controls_gradient_to_features():
    xyz, bi, rois, frame = scene(1)
    feats = torch.randn(xyz.shape[0], 3, dtype=torch.float64, requires_grad=True)
    pf = PointFeatures(xyz=xyz, features=feats, batch_index=bi, stride=1)
    pooled = pool_points(pf, rois, frame, 4, EXTRA, 2, detach=True)
    assert not pooled.features.requires_grad
    pooled = pool_points(pf, rois, frame, 4, EXTRA, 2, detach=False)
    pooled.features.sum().backward()
    assert feats.grad is not None and float(feats.grad.abs().sum()) > 0


def test_input_errors():
    xyz, bi, rois, frame = scene(2)
    pf = _pf(xyz, bi)
    with pytest.raises(ValueError, match="rois"):
        pool_points(pf, rois[:, :5], frame, 4, EXTRA, 2)
    with pytest.raises(ValueError, match="roi_frame"):
        pool_points(pf, rois, frame.int(), 4, EXTRA, 2)
    with pytest.raises(ValueError, match="num_samples"):
        pool_points(pf, rois, frame, 0, EXTRA, 2)
    with pytest.raises(ValueError, match="batch_index"):
        pool_points(pf, rois, frame, 4, EXTRA, 1)
    with pytest.raises(ValueError, match="extra_width"):
        pool_points(pf, rois, frame, 4, (0.5, -1.0, 0.5), 2)
    with pytest.raises(ValueError, match="box_frame"):
        pool_point_indices(xyz, torch.tensor([0, 300]), rois, frame + 5, 4)


def test_zero_rois():
    xyz, bi, rois, frame = scene(2)
    pooled = pool_points(_pf(xyz, bi), rois[:0], frame[:0], 4, EXTRA, 2)
    assert pooled.xyz.shape == (0, 4, 3) and pooled.features.shape == (0, 4, 2) and pooled.empty.shape == (0,)


_SIM_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from apro3d.roi_refiners._pool_cuda import pool_indices_cuda
    args = json.loads(sys.stdin.read())
    xyz = np.array(args["xyz"], dtype=np.float32)
    start = np.array(args["start"], dtype=np.int64)
    boxes = np.array(args["boxes"], dtype=np.float32)
    frame = np.array(args["frame"], dtype=np.int64)
    idx = np.zeros((boxes.shape[0], args["m"]), dtype=np.int64)
    cnt = np.zeros(boxes.shape[0], dtype=np.int64)
    pool_indices_cuda(xyz, start, boxes, frame, args["m"], idx, cnt)
    print(json.dumps({"idx": idx.tolist(), "count": cnt.tolist()}))
""")


def test_cuda_kernel_on_simulator_matches_cpu_kernel():
    g = torch.Generator().manual_seed(7)
    n = 300  # > 2 chunks of 128 threads
    xyz = (torch.rand(n, 3, generator=g) * torch.tensor([6.0, 6.0, 2.0])).float()
    start = torch.tensor([0, 170, n])  # two frames, points sorted by frame
    boxes = torch.tensor(
        [
            [3.0, 3.0, 1.0, 3.0, 2.0, 2.0, 0.4],
            [1.0, 1.0, 1.0, 2.0, 2.0, 2.0, -0.3],
            [-5.0, -5.0, 0.0, 1.0, 1.0, 1.0, 0.0],
            [4.0, 2.0, 1.0, 0.6, 0.6, 2.0, 1.0],
        ]
    )
    frame = torch.tensor([0, 1, 0, 1])
    m = 7
    cpu_idx, cpu_cnt = pool_point_indices(xyz, start, boxes, frame, m)
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1")
    args = {
        "xyz": xyz.tolist(),
        "start": start.tolist(),
        "boxes": boxes.tolist(),
        "frame": frame.tolist(),
        "m": m,
    }
    res = subprocess.run(
        [sys.executable, "-c", _SIM_SCRIPT],
        input=json.dumps(args),
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["count"] == cpu_cnt.tolist()
    assert got["idx"] == cpu_idx.tolist()
    assert min(cpu_cnt.tolist()) == 0 and max(cpu_cnt.tolist()) > m  # empty, cyclic and truncated cases


@pytest.mark.needs_cuda
def test_cuda_pooling_matches_cpu():
    xyz, bi, rois, frame = scene(11, n=5000, b=2, r=50)
    cpu = pool_points(_pf(xyz, bi), rois, frame, 16, EXTRA, 2)
    gpu = pool_points(_pf(xyz.cuda(), bi.cuda()), rois.cuda(), frame.cuda(), 16, EXTRA, 2)
    assert torch.equal(gpu.features.cpu(), cpu.features)
    assert torch.equal(gpu.count.cpu(), cpu.count)
