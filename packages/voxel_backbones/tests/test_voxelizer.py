"""Voxelisation against a brute-force numpy voxeliser; MeanVFE against the mean; input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.voxel_backbones.mean_vfe import MeanVFE
from apro3d.voxel_backbones.voxelizer import Voxelizer, VoxelizerConfig, grid_size_of

CFG = VoxelizerConfig(point_cloud_range=(0.0, -2.0, -1.0, 4.0, 2.0, 1.0), voxel_size=(0.5, 0.5, 0.5),
                      max_points_per_voxel=3, max_voxels_train=50, max_voxels_test=100)


def brute_force(points: np.ndarray, cfg: VoxelizerConfig, max_voxels: int):
    """First-come voxels and points, exactly as documented, with plain Python loops."""
    lo = np.array(cfg.point_cloud_range[:3])
    size = np.array(cfg.voxel_size)
    voxels: dict[tuple, list] = {}
    order = []
    dropped = 0
    for p in points:
        b = int(p[0])
        xyz = p[1:4]
        idx = np.floor((xyz - lo) / size).astype(int)
        if np.any(idx < 0) or np.any(idx >= np.array(cfg.grid_size)):
            continue
        key = (b, idx[2], idx[1], idx[0])
        if key not in voxels:
            if sum(1 for k in order if k[0] == b) >= max_voxels:
                dropped += 1
                continue
            voxels[key] = []
            order.append(key)
        if len(voxels[key]) < cfg.max_points_per_voxel:
            voxels[key].append(p[1:])
        else:
            dropped += 1
    return order, voxels, dropped


def _points(rng, n, batch_size):
    xyz = rng.uniform([-0.5, -2.5, -1.5], [4.5, 2.5, 1.5], size=(n, 3))
    # repeat some points so that voxels overflow max_points_per_voxel
    xyz[n // 2:] = np.round(xyz[n // 2:] * 2) / 2 + 0.1
    feats = rng.uniform(size=(n, 1))
    frame = rng.integers(0, batch_size, size=(n, 1)).astype(float)
    pts = np.concatenate([frame, xyz, feats], axis=1)
    return pts[np.argsort(pts[:, 0], kind="stable")]


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300), batch_size=st.integers(1, 3),
       training=st.booleans())
def test_matches_brute_force(seed, n, batch_size, training):
    rng = np.random.default_rng(seed)
    pts = _points(rng, n, batch_size)
    vox = Voxelizer(CFG, 4)
    vox.train(training)
    out = vox(torch.from_numpy(pts).float(), batch_size)
    max_v = CFG.max_voxels_train if training else CFG.max_voxels_test
    order, voxels, dropped = brute_force(pts.astype(np.float32).astype(np.float64), CFG, max_v)
    got = [tuple(c) for c in out.coords.tolist()]
    assert sorted(got) == sorted(order)
    for row, key in enumerate(got):
        want = np.array(voxels[key])
        k = int(out.num_points[row])
        assert k == len(want)
        np.testing.assert_allclose(out.points[row, :k].numpy(), want, rtol=1e-6, atol=1e-6)
        assert torch.all(out.points[row, k:] == 0)
    assert int(out.dropped_points.sum()) == dropped
    assert out.coords.dtype == torch.int32


def test_voxel_cap_counts_dropped_points():
    cfg = VoxelizerConfig(point_cloud_range=(0, 0, 0, 4, 4, 4), voxel_size=(1, 1, 1), max_points_per_voxel=2,
                          max_voxels_train=3, max_voxels_test=3)
    pts = torch.tensor([[0, 0.5, 0.5, 0.5, 1], [0, 0.6, 0.5, 0.5, 2], [0, 0.7, 0.5, 0.5, 3],  # 3rd: voxel full
                        [0, 3.5, 2.5, 1.5, 4], [0, 5.0, 0.0, 0.0, 5],  # outside the range: not "dropped"
                        [0, 1.5, 0.5, 0.5, 6], [0, 2.5, 0.5, 0.5, 7]])  # 4th voxel: over the cap
    out = Voxelizer(cfg, 4).eval()(pts, 1)
    assert out.coords.tolist() == [[0, 0, 0, 0], [0, 1, 2, 3], [0, 0, 0, 1]]
    assert out.num_points.tolist() == [2, 1, 1]
    assert out.dropped_points.tolist() == [2]


def test_upper_bound_is_exclusive():
    pts = torch.tensor([[0, 4.0, 0.0, 0.0, 1.0], [0, 3.999, 0.0, 0.0, 1.0]])
    out = Voxelizer(CFG, 4)(pts, 1)
    assert out.coords.tolist() == [[0, 2, 4, 7]]


def test_mean_vfe_is_the_mean_of_real_points():
    pts = torch.tensor([[[1.0, 2.0], [3.0, 4.0], [0.0, 0.0]], [[5.0, 6.0], [0.0, 0.0], [0.0, 0.0]]])
    out = MeanVFE(2)(pts, torch.tensor([2, 1]))
    torch.testing.assert_close(out, torch.tensor([[2.0, 3.0], [5.0, 6.0]]))
    with pytest.raises(ValueError, match="voxel_points"):
        MeanVFE(3)(pts, torch.tensor([2, 1]))
    with pytest.raises(ValueError, match="num_points"):
        MeanVFE(2)(pts, torch.tensor([2]))


@pytest.mark.parametrize("bad, match", [
    (torch.zeros(3, 4), r"points: expected a float tensor of shape \(N, 5\)"),
    (torch.zeros(3, 5, dtype=torch.int64), "float tensor"),
    (torch.tensor([[0.5, 1, 1, 0, 0.0]]), "integer frame indices"),
    (torch.tensor([[2.0, 1, 1, 0, 0.0]]), r"\[0, 2\)"),
    (torch.tensor([[0.0, float("nan"), 1, 0, 0.0]]), "finite"),
])
def test_input_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        Voxelizer(CFG, 4)(bad, 2)


def test_batch_size_error():
    with pytest.raises(ValueError, match="batch_size"):
        Voxelizer(CFG, 4)(torch.zeros(0, 5), 0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(point_cloud_range=(0, 0, 0, -1, 1, 1), voxel_size=(1, 1, 1)), "min < max"),
    (dict(point_cloud_range=(0, 0, 0, 1, 1, 1), voxel_size=(0, 1, 1)), "voxel_size"),
    (dict(point_cloud_range=(0, 0, 0, 1.05, 1, 1), voxel_size=(0.1, 1, 1)), "whole positive number"),
    (dict(point_cloud_range=(0, 0, 0, 1, 1, 1), voxel_size=(1, 1, 1), max_points_per_voxel=0),
     "max_points_per_voxel"),
])
def test_config_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VoxelizerConfig(**kwargs)


def test_grid_sizes_of_presets():
    assert grid_size_of((0, -40, -3, 70.4, 40, 1), (0.05, 0.05, 0.1)) == (1408, 1600, 40)
    assert grid_size_of((-51.2, -51.2, -5, 51.2, 51.2, 3), (0.1, 0.1, 0.2)) == (1024, 1024, 40)
    assert grid_size_of((0, -25.6, -3, 51.2, 25.6, 1), (0.1, 0.1, 0.1)) == (512, 512, 40)
