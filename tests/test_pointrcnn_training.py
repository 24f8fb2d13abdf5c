"""PointRCNN learns, end to end (``TwoStageDetector``), on 2 synthetic frames; and PointRCNN's RPN +
the ROI Feature Encoder refines its proposals.

The frames: the synthetic KITTI-like world (seed 3, frames 0 and 1) with cars only (4 in all, 900 to
3,800 LiDAR returns each), cropped to the 20.48 m x 20.48 m square in front of the sensor (~35,000
points per frame, ground included). A reduced but real configuration so that it runs on a CPU in
minutes: 2048 sampled points per frame instead of 16384 with SA levels of 512 / 128 / 32 / 8 centres
(radii, neighbour counts and every layer width as OpenPCDet's: 4,038,819 parameters), 64 pooled
points and 64 sampled ROIs per frame in PointRCNN's head (16 in the RFE's), with the GT boxes among
the ROI candidates (so that the head has foreground from the first step). BatchNorm momentum 0.5 (a
few dozen steps are too few for 0.1 to bring the running statistics used in eval mode near the
training batches'). One torch thread: on a shared 2-core machine two threads are several times slower
here.
"""

from __future__ import annotations

from dataclasses import replace

import numba
import numpy as np
import pytest
import torch

from apro3d.app.two_stage import TwoStageDetector
from apro3d.box_ops import iou_3d, iou_3d_aligned, iou_bev
from apro3d.box_ops.structures import GroundTruth
from apro3d.datasets3d.synthetic.dataset import generate_frame
from apro3d.datasets3d.synthetic.scene import SceneConfig
from apro3d.roi_refiners import PoolSource, RoiFeatureEncoder, RoiFeatureEncoderConfig, RoiTargetConfig
from apro3d.roi_refiners.pointrcnn_head import PointRCNNHead, PointRCNNHeadConfig
from apro3d.voxel_backbones.pointnet2_msg import PointNet2MSGConfig
from apro3d.voxel_backbones.pointrcnn import PointRCNNConfig, PointRCNNRPN, PointSamplingConfig
from apro3d.voxel_backbones.proposal_layer import NMSConfig, ProposalConfig

CLASSES = ("Car", "Pedestrian", "Cyclist")
RANGE = (0.0, -10.24, -3.0, 20.48, 10.24, 1.0)
STEPS = 350


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # numba's too: a parallel box_ops kernel sets the shared OpenMP thread count to numba's (all
    # cores unless NUMBA_NUM_THREADS says otherwise), which torch then uses as well
    before = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    yield
    torch.set_num_threads(before[0])
    numba.set_num_threads(before[1])


def _frames():
    scene = SceneConfig(cars=(2, 3), pedestrians=(0, 0), cyclists=(0, 0), trailers=(0, 0), poles=(0, 0),
                        bushes=(0, 0), outside_fraction=0.0, focus_region=(4.0, -8.0, 18.0, 8.0))
    pts, boxes, labels = [], [], []
    lo, hi = np.array(RANGE[:3]), np.array(RANGE[3:])
    for b in range(2):
        f = generate_frame(3, b, scene)
        p = f.points[((f.points[:, :3] > lo) & (f.points[:, :3] < hi)).all(1)]
        pts.append(np.concatenate([np.full((len(p), 1), b, np.float32), p], 1))
        names = np.asarray(f.labels.labels.type)
        bx = np.asarray(f.labels.boxes, dtype=np.float32)
        keep = np.isin(names, CLASSES) & np.all((bx[:, :2] > lo[:2]) & (bx[:, :2] < hi[:2]), axis=1)
        boxes.append(torch.from_numpy(bx[keep]))
        labels.append(torch.tensor([CLASSES.index(n) for n in names[keep]], dtype=torch.int64))
    m = max(len(b) for b in boxes)
    gt = GroundTruth(torch.zeros(2, m, 7), torch.zeros(2, m, dtype=torch.int64), torch.zeros(2, m, dtype=torch.bool))
    for b in range(2):
        n = len(boxes[b])
        gt.boxes[b, :n], gt.labels[b, :n], gt.valid[b, :n] = boxes[b], labels[b], True
    return torch.from_numpy(np.concatenate(pts)), gt


def _rpn() -> PointRCNNRPN:
    return PointRCNNRPN(PointRCNNConfig(
        point_cloud_range=RANGE,
        sampling=PointSamplingConfig(2048, 2048),
        backbone=replace(PointNet2MSGConfig(), npoints=(512, 128, 32, 8)),
        proposals=ProposalConfig(train=NMSConfig(2048, 64, 0.8), test=NMSConfig(2048, 32, 0.85)),
    ))


def _train(det: TwoStageDetector, points, gt, steps: int, rpn_lr: float, refiner_lr: float) -> list[float]:
    for m in det.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = 0.5
    opt = torch.optim.AdamW([{"params": det.rpn.parameters(), "lr": rpn_lr},
                             {"params": det.refiner.parameters(), "lr": refiner_lr}], weight_decay=0.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=[rpn_lr, refiner_lr], total_steps=steps, pct_start=0.3)
    det.train()
    losses = []
    for _ in range(steps):
        out = det(points, 2, gt)
        opt.zero_grad()
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(det.parameters(), 10.0)
        opt.step()
        sched.step()
        losses.append(float(out.loss.detach()))
    return losses


def _recall(frame_boxes, gt, threshold: float, iou=iou_3d) -> tuple[float, list[float]]:
    """Share of the GT boxes whose best IoU with a box of their frame is strictly above ``threshold``,
    and each GT box's best IoU. With ``iou_3d`` (the default), on the proposals and on every proposal's
    refined box (before the score threshold and NMS), this is OpenPCDet's ``recall_roi_<t>`` /
    ``recall_rcnn_<t>`` for two-stage models (``Detector3DTemplate.generate_recall_record``: 3D IoU of
    ``rois`` and of the pre-NMS box predictions with the GT, ``max over boxes > t``)."""
    hit, total, best = 0, 0, []
    for b, d in enumerate(frame_boxes):
        g = gt.boxes[b][gt.valid[b]]
        total += len(g)
        if len(g):
            m = iou(d[:, :7], g).max(0).values if len(d) else torch.zeros(len(g))
            hit += int((m > threshold).sum())
            best += m.tolist()
    return hit / total, best


@pytest.mark.slow
@pytest.mark.heavy(minutes=10.4)
def test_pointrcnn_overfits_two_frames():
    """PointRCNN (RPN + its own head) trained 350 steps end to end: the loss falls below a quarter of
    its start; OpenPCDet's recall at 0.7 is 1.0 (``recall_roi_0.7`` and ``recall_rcnn_0.7`` of
    ``generate_recall_record``: every car has an eval-mode proposal, and a refined box of some proposal
    before the score threshold and NMS, at 3D IoU strictly above 0.7); and after post-processing
    (score >= 0.1, NMS 0.1) every car is still detected at BEV IoU above 0.5 (not an OpenPCDet record).
    The figures in the next paragraph were BEV IoU (this test's earlier definition); the 3D figures of
    this definition, and why 64 ROIs per frame, are in the comment before the assertions.

    Why not 0.7 after NMS: the head's confidence is PointRCNN's ``cls`` type (label 1 above 3D IoU
    0.6, 0 below 0.45, no loss in between), so it says "car or not" and does not rank localisation;
    an ROI in the unsupervised 0.45-0.6 band can outscore the tight ones and survive NMS 0.1. Measured
    on earlier code states with 16 ROIs per frame and BEV IoU (a run of one code state is reproducible on
    one machine: the 13:45 and 16:41 runs of 2026-12-17 agree to the third decimal), best refined box per
    car before NMS: 0.94 / 0.83 / 0.86 / 0.91 with this
    setting, 0.93 / 0.77 / 0.93 / 0.86 with a head learning rate of 0.01, 0.93 / 0.90 / 0.87 / 0.91
    with 32 ROIs per frame (lowest best proposal 0.75); after NMS the lowest car was 0.63-0.73 in each,
    and 0.63 in both runs of the previous session. With 140 steps one car was missed even at
    0.5: PointNet++'s point-wise boxes need far longer than SECOND's anchors (test_second_learning.py:
    100 steps). About 2 minutes on an idle 2-core machine (~0.35 s a step) with 16 ROIs per frame; 64
    cost more in the head (not timed idle: 9.5 minutes at load ~5, 26 at load ~10 beside another run)."""
    torch.manual_seed(0)
    points, gt = _frames()
    head = PointRCNNHead(PointRCNNHeadConfig(
        num_points=64, sa_npoints=(16, 4, None),
        targets=replace(PointRCNNHeadConfig().targets, rois_per_frame=64, add_gt_to_candidates=True)))
    det = TwoStageDetector(_rpn(), head)
    losses = _train(det, points, gt, STEPS, rpn_lr=0.01, refiner_lr=0.003)
    loss_fell = np.mean(losses[-10:]) < 0.25 * np.mean(losses[:3])
    det.eval()
    with torch.no_grad():
        out = det(points, 2)
    props, refined = out.rpn.proposals, out.refined
    recall_roi, best_roi = _recall([props.boxes[b][props.valid[b]] for b in range(2)], gt, 0.7)
    recall_rcnn, best_rcnn = _recall([refined.boxes[b][refined.valid[b]] for b in range(2)], gt, 0.7)
    recall_final, best_final = _recall([d.boxes for d in det.predict(points, 2)], gt, 0.5, iou=iou_bev)
    assert loss_fell, (np.mean(losses[:3]), np.mean(losses[-10:]))
    # 64 ROIs per frame, not 16: with 16 (8 foreground), frame 1 splits its foreground over three cars
    # (measured on the trained model: 1.8 sampled foreground ROIs per step on its first car that are not
    # its GT box, 7.2 on frame 0's lone car; 4.9 with 64), and that car's best refined box stayed at 3D IoU 0.695
    # (proposals 0.886 / 0.724 / 0.833 / 0.754, refined 0.914 / 0.695 / 0.805 / 0.876); with 32 the same
    # car was lost (proposal 0.341, refined 0.392, none after NMS). With 64: proposals 0.884 / 0.810 /
    # 0.820 / 0.797, refined 0.957 / 0.773 / 0.933 / 0.934, after NMS (BEV) 0.807 / 0.867 / 0.968 / 0.774,
    # and all above the thresholds at step 300 too (2026-12-17, one run per setting)
    assert recall_roi == 1.0, f"recall_roi_0.7 {recall_roi}: best proposal per car {best_roi}"
    assert recall_rcnn == 1.0, f"recall_rcnn_0.7 {recall_rcnn}: best refined box per car {best_rcnn}"
    assert recall_final == 1.0, f"BEV 0.5 after NMS {recall_final}: {best_final}"


def _matched_iou(out, gt):
    """3D IoU of every eval-mode proposal that found a GT box (IoU > 0.3) and of its refined box."""
    props, refined = out.rpn.proposals, out.refined
    iou_props, iou_refined = [], []
    for b in range(2):
        v = props.valid[b]
        g = gt.boxes[b][gt.valid[b]]
        best, arg = iou_3d(props.boxes[b][v][:, :7], g).max(1)
        found = best > 0.3
        iou_props += best[found].tolist()
        iou_refined += iou_3d_aligned(refined.boxes[b][v][found], g[arg[found]]).tolist()
    return np.array(iou_props), np.array(iou_refined)


@pytest.mark.slow
@pytest.mark.heavy(minutes=2.1)
def test_pointrcnn_rpn_plus_rfe_refines_its_proposals():
    """PointRCNN's RPN + a small RFE (one source, ``point_features``: 128 channels, 64 points per ROI;
    d_a 32, one sweep; 16 sampled ROIs per frame; auxiliary head off) trained 120 steps end to end:
    in eval mode the refined boxes overlap their cars better than the proposals they came from, in
    the mean and for most proposals. Measured (shared 2-core CPU, three runs of 80-120 steps): mean
    3D IoU 0.47 -> 0.57, 0.49 -> 0.62, 0.47 -> 0.60 over 46-49 matched proposals, 88-96 % improved.
    Unlike SECOND's (see test_two_stage_learning.py), PointRCNN's point-wise proposals are still
    imprecise on two frames after this budget, so there is something to refine."""
    torch.manual_seed(0)
    points, gt = _frames()
    rfe = RoiFeatureEncoder(RoiFeatureEncoderConfig(
        sources=(PoolSource("point_features", 128, 64),), attention_dim=32, hidden_dim=64, repetitions=1,
        shared_fc=(64, 64), cls_fc=(64,), reg_fc=(64,), dropout=0.0, max_drop_path=0.0,
        targets=RoiTargetConfig(rois_per_frame=16, bg_iou=0.25, add_gt_to_candidates=True),
        auxiliary=None))
    det = TwoStageDetector(_rpn(), rfe)
    losses = _train(det, points, gt, 120, rpn_lr=0.01, refiner_lr=0.003)
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:3])
    det.eval()
    with torch.no_grad():
        out = det(points, 2)
    iou_props, iou_refined = _matched_iou(out, gt)
    assert len(iou_props) >= 20, "the RPN found too few cars to judge the refinement"
    improved = float(np.mean(iou_refined > iou_props))
    assert iou_refined.mean() > iou_props.mean() + 0.03, (iou_refined.mean(), iou_props.mean(), improved)
    assert improved > 0.6, improved
