"""Batching frames for a model: flat points with a batch index, padded boxes with a valid mask."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apro3d.box_ops.structures import GroundTruth
from apro3d.datasets3d.augment import Compose, RandomFlipX, RandomRotation, RandomScaling
from apro3d.datasets3d.batching import FrameBatch, TorchFrameDataset, collate_frames, frame_loader
from apro3d.datasets3d.frame import Frame
from apro3d.datasets3d.kitti import KittiDataset


def _frame(i, n_points, n_boxes):
    rng = np.random.default_rng(i)
    return Frame(f"{i:06d}", rng.normal(size=(n_points, 4)).astype(np.float32),
                 np.c_[rng.normal(size=(n_boxes, 3)), rng.uniform(1, 2, (n_boxes, 3)),
                       rng.normal(size=n_boxes)].astype(np.float32),
                 np.array(["Car"] * n_boxes), annotations={"label": np.arange(n_boxes) % 2})


def test_collate_pads_and_indexes():
    frames = [_frame(0, 5, 2), _frame(1, 0, 0), _frame(2, 3, 4)]
    b = collate_frames(frames)
    assert isinstance(b, FrameBatch) and b.batch_size == 3
    assert b.frame_ids == ("000000", "000001", "000002")
    assert b.points.shape == (8, 4) and b.points.dtype == torch.float32
    assert b.batch_index.tolist() == [0, 0, 0, 0, 0, 2, 2, 2]
    torch.testing.assert_close(b.points[5:], torch.from_numpy(frames[2].points))
    assert b.boxes.shape == (3, 4, 7)
    assert b.valid.tolist() == [[True, True, False, False], [False] * 4, [True] * 4]
    torch.testing.assert_close(b.boxes[0, :2], torch.from_numpy(frames[0].boxes))
    assert torch.all(b.boxes[~b.valid] == 0) and torch.all(b.labels[~b.valid] == 0)
    assert b.labels[2].tolist() == [0, 1, 0, 1]
    with_index = b.points_with_batch_index()
    assert with_index.shape == (8, 5) and with_index[:, 0].tolist() == [0, 0, 0, 0, 0, 2, 2, 2]
    gt = b.ground_truth()
    assert isinstance(gt, GroundTruth) and gt.boxes.shape == (3, 4, 7)


def test_collate_errors():
    with pytest.raises(ValueError, match="frames"):
        collate_frames([])
    f = _frame(0, 3, 1)
    no_label = Frame(f.frame_id, f.points, f.boxes, f.names)
    with pytest.raises(ValueError, match="label"):
        collate_frames([no_label])
    wide = Frame("x", np.zeros((2, 5), np.float32), f.boxes, f.names, annotations={"label": np.zeros(1)})
    with pytest.raises(ValueError, match="point widths"):
        collate_frames([f, wide])


def test_torch_dataset_with_kitti_and_dataloader(kitti_samples):
    ds = KittiDataset(kitti_samples, split="sample", velodyne="velodyne_reduced")
    aug = Compose([RandomFlipX(), RandomRotation(), RandomScaling()])
    pcr = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    t = TorchFrameDataset(ds, aug, seed=3, point_cloud_range=pcr)
    a, b = t[4], t[4]
    np.testing.assert_array_equal(a.points, b.points)  # (seed, epoch, index) fixes the draw
    t.set_epoch(1)
    c = t[4]
    assert not np.array_equal(a.points, c.points)
    p = c.points
    assert np.all((p[:, 0] >= 0) & (p[:, 0] < 70.4) & (np.abs(p[:, 1]) <= 40))
    assert np.all((p[:, 2] >= -3) & (p[:, 2] < 1))
    loader = torch.utils.data.DataLoader(t, batch_size=4, collate_fn=collate_frames, shuffle=False)
    batch = next(iter(loader))
    assert batch.batch_size == 4 and batch.boxes.shape[0] == 4
    assert int(batch.valid.sum()) == sum(t[i].num_boxes for i in range(4))
    plain = TorchFrameDataset(ds)
    np.testing.assert_array_equal(plain[0].points, ds[0].points)
    with pytest.raises(ValueError, match="source"):
        TorchFrameDataset(3)
    with pytest.raises(ValueError, match="point_cloud_range"):
        TorchFrameDataset(ds, point_cloud_range=(0, 0, 0, 0, 0, 0))


def _sampling_pipeline(kitti_samples):
    from apro3d.datasets3d.augment import GTSampler, build_gt_database

    ds = KittiDataset(kitti_samples, split="sample", velodyne="velodyne_reduced")
    small = [ds[i] for i in range(3)]
    db = build_gt_database(small, classes=ds.classes)  # runs numba's parallel kernels in this process
    return TorchFrameDataset(small, Compose([GTSampler(db, ds.classes, {"Car": 8}), RandomFlipX()]), seed=2)


@pytest.mark.slow
def test_frame_loader_workers_survive_numba_parallel_in_the_parent(kitti_samples):
    # with a "fork" context this dies ("fork() called from a process already using GNU OpenMP")
    # wherever numba runs on GNU OpenMP, as on our CI machine
    t = _sampling_pipeline(kitti_samples)
    serial = [b.boxes for b in frame_loader(t, batch_size=2)]
    with_workers = [b.boxes for b in frame_loader(t, batch_size=2, num_workers=1)]
    assert len(serial) == len(with_workers) == 2
    for a, b in zip(serial, with_workers, strict=True):
        torch.testing.assert_close(a, b)  # same (seed, epoch, index) draws in the worker
    with pytest.raises(ValueError, match="batch_size"):
        frame_loader(t, batch_size=0)
