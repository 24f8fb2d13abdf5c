"""TwoStageDetector composes any contract RPN with any contract refiner (a dummy RPN, no spconv)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from apro3d.app.two_stage import TwoStageDetector
from apro3d.box_ops import iou_bev
from apro3d.box_ops.structures import Detections, GroundTruth, PointFeatures, Proposals, RPNOutput
from apro3d.roi_refiners import PoolSource, RoiFeatureEncoder, RoiFeatureEncoderConfig, RoiTargetConfig


class TinyRPN(nn.Module):
    """Proposals: one box per frame around the frame's points; features: the points themselves
    through a learnt linear layer (so the RPN has a loss and parameters)."""

    feature_channels = {"f": 4}

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 4)

    def forward(self, points, batch_size, gt=None):
        bi = points[:, 0].long()
        xyz = points[:, 1:4]
        feats = self.lin(xyz)
        boxes = torch.zeros(batch_size, 2, 7)
        for b in range(batch_size):
            p = xyz[bi == b]
            centre = p.mean(0).detach()
            boxes[b, :, 0:3] = centre
            boxes[b, :, 3:6] = 2.0
            boxes[b, 1, 0] += 0.3
        props = Proposals(
            boxes,
            torch.full((batch_size, 2), 0.9),
            torch.zeros(batch_size, 2, dtype=torch.int64),
            torch.ones(batch_size, 2, dtype=torch.bool),
        )
        losses = {"dummy": feats.pow(2).mean()} if gt is not None else {}
        return RPNOutput(props, {"f": PointFeatures(xyz, feats, bi, stride=1)}, losses)


def _refiner(channels=4):
    cfg = RoiFeatureEncoderConfig(
        num_classes=1,
        sources=(PoolSource("f", channels, 8),),
        attention_dim=8,
        hidden_dim=16,
        repetitions=1,
        shared_fc=(16,),
        cls_fc=(16,),
        reg_fc=(16,),
        targets=RoiTargetConfig(rois_per_frame=8, bg_iou=0.25, add_gt_to_candidates=True),
        auxiliary=None,
    )
    return RoiFeatureEncoder(cfg)


def _points():
    g = torch.Generator().manual_seed(0)
    pts = [
        torch.cat([torch.full((60, 1), float(b)), torch.randn(60, 3, generator=g) * 0.5 + 5.0 * b], 1)
        for b in range(2)
    ]
    return torch.cat(pts)


def test_mismatched_features_fail_at_construction():
    with pytest.raises(ValueError, match="offers"):
        TwoStageDetector(TinyRPN(), _refiner(channels=5))
    with pytest.raises(ValueError, match="refiner"):
        TwoStageDetector(TinyRPN(), object())


def test_end_to_end_losses_and_predict():
    torch.manual_seed(0)
    det = TwoStageDetector(TinyRPN(), _refiner())
    gt = GroundTruth(
        torch.tensor([[[0.0, 0.0, 0.0, 1.5, 1.5, 1.5, 0.0]], [[5.0, 5.0, 5.0, 1.5, 1.5, 1.5, 0.0]]]),
        torch.zeros(2, 1, dtype=torch.int64),
        torch.ones(2, 1, dtype=torch.bool),
    )
    det.train()
    out = det(_points(), 2, gt)
    assert "rpn.dummy" in out.losses and "refiner.refine_cls" in out.losses
    torch.testing.assert_close(out.loss, sum(out.losses.values()))
    out.loss.backward()
    assert det.rpn.lin.weight.grad is not None  # the sum trains the RPN too
    assert det.refiner.class_embedding.weight.grad is not None
    dets = det.predict(_points(), 2)
    assert det.training  # mode restored
    assert len(dets) == 2 and all(isinstance(d, Detections) for d in dets)
    for d in dets:
        assert bool((d.scores >= 0.1).all()) and len(d) <= 2
        if len(d) == 2:  # class-agnostic NMS at 0.1 BEV IoU
            assert float(iou_bev(d.boxes[:1], d.boxes[1:])) <= 0.1
