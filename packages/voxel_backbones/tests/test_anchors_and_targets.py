"""Anchors and target assignment against hand computations."""

from __future__ import annotations

import math

import pytest
import torch

from apro3d.box_ops import ResidualCoder
from apro3d.box_ops.structures import GroundTruth
from apro3d.voxel_backbones.anchor_generator import AnchorClassConfig, AnchorGenerator
from apro3d.voxel_backbones.presets import KITTI_CLASSES
from apro3d.voxel_backbones.target_assigner import AnchorTargetAssigner, _match


def test_anchors_by_hand_kitti_layout():
    gen = AnchorGenerator((0.0, -40.0, -3.0, 70.4, 40.0, 1.0), KITTI_CLASSES)
    a = gen.generate(200, 176)
    assert a.shape == (200, 176, 6, 7)
    # corner to corner: x step 70.4 / 175, y step 80 / 199
    row, col = 37, 101
    x, y = 0 + col * 70.4 / 175, -40 + row * 80 / 199
    want = torch.tensor([
        [x, y, -1.78 + 1.56 / 2, 3.9, 1.6, 1.56, 0.0], [x, y, -1.78 + 1.56 / 2, 3.9, 1.6, 1.56, 1.57],
        [x, y, -0.6 + 1.73 / 2, 0.8, 0.6, 1.73, 0.0], [x, y, -0.6 + 1.73 / 2, 0.8, 0.6, 1.73, 1.57],
        [x, y, -0.6 + 1.73 / 2, 1.76, 0.6, 1.73, 0.0], [x, y, -0.6 + 1.73 / 2, 1.76, 0.6, 1.73, 1.57]])
    torch.testing.assert_close(a[row, col], want)
    torch.testing.assert_close(a[-1, -1, 0, :2], torch.tensor([70.4, 40.0]))
    torch.testing.assert_close(a[0, 0, 0, :2], torch.tensor([0.0, -40.0]))
    assert gen.class_of_anchor().tolist() == [0, 0, 1, 1, 2, 2]
    assert gen.anchors_per_location == 6


def test_anchor_order_size_then_rotation():
    cls = AnchorClassConfig("A", ((1.0, 1.0, 1.0), (2.0, 2.0, 2.0)), (0.0, 1.0, 2.0), 0.0)
    a = AnchorGenerator((0, 0, 0, 1, 1, 1), (cls,)).generate(2, 2)
    assert a.shape == (2, 2, 6, 7)
    assert a[0, 0, :, 3].tolist() == [1, 1, 1, 2, 2, 2]
    assert a[0, 0, :, 6].tolist() == [0, 1, 2, 0, 1, 2]
    assert a[1, 0, 0, :2].tolist() == [0.0, 1.0]  # row = y, column = x


def test_anchor_config_errors():
    with pytest.raises(ValueError, match="sizes"):
        AnchorClassConfig("A", ((1.0, -1.0, 1.0),))
    with pytest.raises(ValueError, match="unmatched_threshold"):
        AnchorClassConfig("A", ((1.0, 1.0, 1.0),), matched_threshold=0.3, unmatched_threshold=0.5)
    with pytest.raises(ValueError, match="2 x 2"):
        AnchorGenerator((0, 0, 0, 1, 1, 1), KITTI_CLASSES).generate(1, 5)


def test_match_rules_by_hand():
    # 5 anchors x 2 boxes: thresholds 0.6 / 0.45
    iou = torch.tensor([[0.70, 0.10],   # positive for box 0
                        [0.50, 0.00],   # between thresholds: ignored
                        [0.20, 0.30],   # best anchor of box 1 (forced positive although < 0.45)
                        [0.00, 0.30],   # ties box 1's maximum: forced as well
                        [0.10, 0.05]])  # negative
    pos, neg, match = _match(iou, 0.6, 0.45)
    assert pos.tolist() == [True, False, True, True, False]
    assert neg.tolist() == [False, False, False, False, True]
    # a forced anchor is labelled with its own best box (OpenPCDet's rule): anchor 2's best is box 1
    assert match[pos].tolist() == [0, 1, 1]


def test_box_without_overlap_forces_nothing():
    iou = torch.tensor([[0.0, 0.0], [0.7, 0.0]])
    pos, neg, _ = _match(iou, 0.6, 0.45)
    assert pos.tolist() == [False, True] and neg.tolist() == [True, False]


def _square_anchor(x, y, size=2.0, cls_z=0.0, heading=0.0):
    return [x, y, cls_z, size, size, 1.0, heading]


def test_assign_per_class_with_hand_ious():
    classes = (AnchorClassConfig("A", ((2.0, 2.0, 1.0),), (0.0,), 0.0, 0.6, 0.45),
               AnchorClassConfig("B", ((2.0, 2.0, 1.0),), (0.0,), 0.0, 0.5, 0.35))
    anchors = torch.tensor([_square_anchor(0, 0), _square_anchor(0.5, 0), _square_anchor(1.5, 0),
                            _square_anchor(0, 0), _square_anchor(5, 5)])
    anchor_class = torch.tensor([0, 0, 0, 1, 1])
    # box of class A at the origin: IoU with anchors 0, 1, 2 = 1, 1.5/2.5 = 0.6, 0.5/3.5 = 1/7
    gt = GroundTruth(boxes=torch.tensor([[[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0],
                                          [9.0, 9.0, 0.0, 2.0, 2.0, 1.0, 0.0]]]),
                     labels=torch.tensor([[0, 1]]), valid=torch.tensor([[True, False]]))
    coder = ResidualCoder()
    t = AnchorTargetAssigner(classes, coder).assign(anchors, anchor_class, gt)
    assert t.positive[0].tolist() == [True, True, False, False, False]
    # class B has no valid box in the frame: all its anchors are negative
    assert t.negative[0].tolist() == [False, False, True, True, True]
    assert t.labels[0, :2].tolist() == [0, 0]
    assert t.gt_index[0, :2].tolist() == [0, 0]
    torch.testing.assert_close(t.box_targets[0, 1], coder.encode(gt.boxes[0, :1], anchors[1:2])[0])
    torch.testing.assert_close(t.box_targets[0, 0], torch.zeros(7))
    assert torch.all(t.box_targets[0, 2:] == 0)


def test_assign_rotated_iou_is_used():
    classes = (AnchorClassConfig("A", ((4.0, 1.0, 1.0),), (0.0,), 0.0, 0.6, 0.45),)
    anchors = torch.tensor([[0.0, 0.0, 0.0, 4.0, 1.0, 1.0, 0.0], [0.0, 0.0, 0.0, 4.0, 1.0, 1.0, math.pi / 2],
                            [20.0, 0.0, 0.0, 4.0, 1.0, 1.0, 0.0]])
    # the box lies at 90 degrees: only the rotated anchor matches it (IoU 1); the 0-degree anchor
    # overlaps it in a 1 x 1 square: IoU 1 / 7 -> negative
    gt = GroundTruth(boxes=torch.tensor([[[0.0, 0.0, 0.0, 4.0, 1.0, 1.0, math.pi / 2]]]),
                     labels=torch.tensor([[0]]), valid=torch.tensor([[True]]))
    t = AnchorTargetAssigner(classes, ResidualCoder()).assign(anchors, torch.zeros(3, dtype=torch.int64), gt)
    assert t.positive[0].tolist() == [False, True, False]
    assert t.negative[0].tolist() == [True, False, True]


def test_assign_label_errors():
    anchors = torch.tensor([_square_anchor(0, 0)])
    gt = GroundTruth(boxes=torch.tensor([[[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]]]), labels=torch.tensor([[3]]),
                     valid=torch.tensor([[True]]))
    with pytest.raises(ValueError, match=r"gt.labels: expected 0-based class ids in \[0, 3\)"):
        AnchorTargetAssigner(KITTI_CLASSES, ResidualCoder()).assign(anchors, torch.tensor([0]), gt)
