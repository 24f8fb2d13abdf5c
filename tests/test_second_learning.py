"""SECOND learns: it overfits two synthetic frames until every Car is found at BEV IoU >= 0.7.

Uses ``apro3d.datasets3d.synthetic`` (the KITTI-like synthetic world) and the ``SYNTHETIC`` preset with
one change: its range is cropped to the 25.6 x 25.6 m square x in [12.8, 38.4), y in [-12.8, 12.8)
(grid 256 x 256 x 40, BEV 32 x 32) where these frames' cars are, so that 100 Adam steps fit the
3-minute CPU budget (the full 512 x 512 grid costs ~5x more per step). Everything else — layers,
anchors, losses, post-processing — is the preset's.
"""

from __future__ import annotations

import dataclasses
import time

import numba
import numpy as np
import pytest
import torch

from apro3d.box_ops import iou_bev
from apro3d.box_ops.structures import GroundTruth
from apro3d.voxel_backbones.presets import SYNTHETIC
from apro3d.voxel_backbones.second_detector import SECONDDetector

CLASSES = ("Car", "Pedestrian", "Cyclist")
MIN_POINTS = 10  # Cars with fewer LiDAR returns are not counted in the recall (still trained on)
RANGE = (12.8, -12.8, -3.0, 38.4, 12.8, 1.0)
STEPS = 100


def _frames(seed: int, indices):
    from apro3d.datasets3d.synthetic import generate_frame

    lo = np.array(RANGE[:3])
    hi = np.array(RANGE[3:])
    out = []
    for i in indices:
        f = generate_frame(seed, i)
        names = np.asarray(f.labels.labels.type)
        boxes = np.asarray(f.labels.boxes, dtype=np.float32)
        keep = np.isin(names, CLASSES) & np.all((boxes[:, :2] >= lo[:2]) & (boxes[:, :2] < hi[:2]), axis=1)
        labels = np.array([CLASSES.index(n) for n in names[keep]], dtype=np.int64)
        out.append((f.points.astype(np.float32), boxes[keep], labels, np.asarray(f.labels.num_points)[keep]))
    return out


def _batch(frames):
    pts = torch.cat([torch.cat([torch.full((len(p), 1), float(b)), torch.from_numpy(p)], 1)
                     for b, (p, _, _, _) in enumerate(frames)])
    m = max(len(bx) for _, bx, _, _ in frames)
    boxes = torch.zeros(len(frames), m, 7)
    labels = torch.zeros(len(frames), m, dtype=torch.int64)
    valid = torch.zeros(len(frames), m, dtype=torch.bool)
    for b, (_, bx, lb, _) in enumerate(frames):
        boxes[b, :len(bx)] = torch.from_numpy(bx)
        labels[b, :len(bx)] = torch.from_numpy(lb)
        valid[b, :len(bx)] = True
    return pts, GroundTruth(boxes=boxes, labels=labels, valid=valid)


@torch.no_grad()
def _recalibrate_batch_norm(model, points, batch_size):
    """Running BN statistics = the exact mean over the training batch (momentum 0.01 would need
    hundreds of steps to forget the initial statistics)."""
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
            m.momentum = None
    model.train()
    model(points, batch_size)


@pytest.fixture
def one_torch_thread():
    # on the shared 2-core CI machine two intra-op threads are slower than one (contention)
    # numba's too: a parallel box_ops kernel sets the shared OpenMP thread count to numba's (all
    # cores unless NUMBA_NUM_THREADS says otherwise), which torch then uses as well
    before = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    yield
    torch.set_num_threads(before[0])
    numba.set_num_threads(before[1])


@pytest.mark.slow
@pytest.mark.heavy(minutes=3.9)
def test_second_overfits_two_synthetic_frames_to_full_car_recall(one_torch_thread):
    start = time.monotonic()
    torch.manual_seed(0)
    frames = _frames(seed=0, indices=(1, 2))
    points, gt = _batch(frames)
    cars = [(bx[lb == 0], npts[lb == 0]) for _, bx, lb, npts in frames]
    assert sum(int((n >= MIN_POINTS).sum()) for _, n in cars) >= 3  # the test has something to find
    # the same voxels in training and evaluation (train cap = test cap)
    cfg = dataclasses.replace(SYNTHETIC, voxelizer=dataclasses.replace(
        SYNTHETIC.voxelizer, point_cloud_range=RANGE, max_voxels_train=SYNTHETIC.voxelizer.max_voxels_test))
    model = SECONDDetector(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[80], gamma=0.1)  # settle at the end
    history = []
    model.train()
    for _ in range(STEPS):
        loss = sum(model(points, 2, gt).losses.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append(float(loss))
    steps = STEPS
    _recalibrate_batch_norm(model, points, 2)
    model.eval()
    with torch.no_grad():
        detections = model(points, 2).detections
    found = total = 0
    for (boxes, npts), det in zip(cars, detections, strict=True):
        boxes = torch.from_numpy(boxes[npts >= MIN_POINTS])
        total += len(boxes)
        car_det = det.boxes[det.labels == 0]
        if len(boxes) and len(car_det):
            found += int((iou_bev(boxes, car_det).max(dim=1).values >= 0.7).sum())
    elapsed = time.monotonic() - start
    assert history[-1] < 0.25 * history[0], f"loss did not fall: {history[0]:.3f} -> {history[-1]:.3f}"
    # a fixed number of steps keeps the result deterministic; wall time (about 1 minute on an idle
    # 2-core machine) is reported rather than asserted, since the CI machine's CPU is shared
    assert found == total, f"recall {found}/{total} after {steps} steps ({elapsed:.0f} s); losses {history[::10]}"
