"""The training shuffle before the voxel cap (OpenPCDet's ``shuffle_points``, train only).

A frame at the cap: 3,000 scene voxels, then GT sampling pastes 10 objects holding 1,000 more voxels
at the end of the point list; the SECOND voxeliser keeps 2,000. Without the shuffle the pasted
objects lose every voxel (first come, first served); with it they keep their share, 2,000 / 4,000.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("spconv")

from apro3d.app.experiment import AugmentConfig, prepare_training_frame  # noqa: E402
from apro3d.datasets3d.augment import GTDatabase, GTSampler, ShufflePoints  # noqa: E402
from apro3d.datasets3d.frame import Frame  # noqa: E402
from apro3d.voxel_backbones.voxelizer import Voxelizer, VoxelizerConfig  # noqa: E402

RANGE = (0.0, -25.6, -3.0, 51.2, 25.6, 1.0)
VOXEL = (0.16, 0.16, 0.1)
CAP = 2000


def _voxel_centres(ijk: np.ndarray) -> np.ndarray:
    return np.asarray(RANGE[:3]) + (ijk + 0.5) * np.asarray(VOXEL)


def _world():
    rng = np.random.default_rng(0)
    # scene: one point in each of 3,000 distinct voxels of x < 20 m
    cells = rng.choice(120 * 320 * 40, 3000, replace=False)
    scene_ijk = np.c_[cells // (320 * 40), (cells // 40) % 320, cells % 40]
    scene = np.c_[_voxel_centres(scene_ijk), np.zeros(3000)].astype(np.float32)
    frame = Frame("cap", scene, np.zeros((0, 7), np.float32), np.array([], dtype=str), np.zeros(0, np.int8),
                  annotations={"label": np.zeros(0, np.int64)})
    # database: 10 cars beyond x = 30 m, 100 points each in 100 distinct voxels of their 1.6 m cube
    boxes, points = [], []
    for k in range(10):
        corner = np.array([200 + 12 * (k % 5), 40 + 12 * (k // 5) + 100, 15])  # voxel indices
        local = rng.choice(10 * 10 * 10, 100, replace=False)
        ijk = corner + np.c_[local // 100, (local // 10) % 10, local % 10]
        points.append(np.c_[_voxel_centres(ijk), np.ones(100)])
        centre = _voxel_centres(corner + 5) - np.asarray(VOXEL) / 2
        boxes.append([*centre, 1.6, 1.6, 1.0, 0.0])
    database = GTDatabase(names=np.array(["Car"] * 10), boxes=np.array(boxes, np.float32),
                          difficulty=np.zeros(10, np.int8), frame_ids=np.array(["db"] * 10),
                          points=np.concatenate(points).astype(np.float32),
                          offsets=np.arange(11, dtype=np.int64) * 100)
    sampler = GTSampler(database, ("Car",), {"Car": 10}, min_points=5, limit_whole_scene=False)
    return frame, sampler


def _kept_pasted_fraction(shuffle, seed: int) -> float:
    frame, sampler = _world()
    out = prepare_training_frame(frame, sampler, RANGE, shuffle, np.random.default_rng(seed))
    pasted = out.points[:, 3] == 1.0
    assert int(pasted.sum()) == 1000 and out.num_boxes == 10
    voxelizer = Voxelizer(VoxelizerConfig(RANGE, VOXEL, max_points_per_voxel=5, max_voxels_train=CAP), 4)
    voxelizer.train()
    pts = torch.from_numpy(np.c_[np.zeros(len(out.points)), out.points]).float()
    vb = voxelizer(pts, 1)
    assert vb.coords.shape[0] == CAP  # the frame is at the cap
    return float((vb.points[:, 0, 3] == 1.0).float().mean()) * CAP / 1000


def test_without_the_shuffle_the_pasted_objects_are_dropped_first():
    assert _kept_pasted_fraction(None, 0) == 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_shuffle_keeps_the_pasted_voxels_in_proportion(seed):
    # expected share 2,000 / 4,000 = 0.5; hypergeometric sd 0.014: 0.5 +- 0.07 is five sd
    assert abs(_kept_pasted_fraction(ShufflePoints(), seed) - 0.5) < 0.07


def test_the_shuffle_is_on_by_default_and_seeded():
    assert AugmentConfig().shuffle_points
    frame, _ = _world()
    a = ShufflePoints()(frame, np.random.default_rng(3))
    b = ShufflePoints()(frame, np.random.default_rng(3))
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, frame.points)
    np.testing.assert_array_equal(np.sort(a.points, axis=0), np.sort(frame.points, axis=0))
