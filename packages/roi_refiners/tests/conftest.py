"""Shared builders for the roi_refiners tests: small configs and a hand-written dummy RPN."""

from __future__ import annotations

import math

import pytest
import torch

from apro3d.box_ops.structures import GroundTruth, PointFeatures, Proposals, RPNOutput
from apro3d.roi_refiners import PoolSource, RoiFeatureEncoderConfig
from apro3d.roi_refiners.point_head import AuxiliaryPointHeadConfig
from apro3d.roi_refiners.target_sampler import RoiTargetConfig

SMALL_SOURCES = (PoolSource("x_conv4", 8, 4), PoolSource("x_conv3", 8, 6), PoolSource("x_conv1", 4, 8))


def small_config(**kw) -> RoiFeatureEncoderConfig:
    base = dict(
        num_classes=3,
        sources=SMALL_SOURCES,
        attention_dim=16,
        hidden_dim=32,
        repetitions=2,
        shared_fc=(24, 24),
        cls_fc=(20,),
        reg_fc=(20,),
        targets=RoiTargetConfig(rois_per_frame=16, bg_iou=0.25, add_gt_to_candidates=True),
        auxiliary=AuxiliaryPointHeadConfig(sources=(("x_conv3", 8), ("x_conv4", 8)), unified_dim=8, hidden=8),
    )
    base.update(kw)
    return RoiFeatureEncoderConfig(**base)


class DummyRPN(torch.nn.Module):
    """A hand-written RPN: proposals are the GT boxes jittered; feature maps are random points
    spread over the scene and inside the objects, with random (learnable-scale) features."""

    feature_channels = {"x_conv1": 4, "x_conv3": 8, "x_conv4": 8}
    strides = {"x_conv1": 1, "x_conv3": 4, "x_conv4": 8}

    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.ones(()))

    def make_output(
        self, gt: GroundTruth, num_proposals: int, seed: int = 0, points_per_map: int = 120
    ) -> RPNOutput:
        g = torch.Generator().manual_seed(seed)
        b = gt.boxes.shape[0]
        feats = {}
        for name, ch in self.feature_channels.items():
            xyz, bi = [], []
            for f in range(b):
                bg = torch.rand(points_per_map, 3, generator=g) * torch.tensor(
                    [40.0, 40.0, 3.0]
                ) - torch.tensor([0.0, 20.0, 2.0])
                pts = [bg]
                for box in gt.boxes[f][gt.valid[f]]:
                    local = (torch.rand(30, 3, generator=g) - 0.5) * box[3:6]
                    c, s = math.cos(box[6]), math.sin(box[6])
                    rot = torch.stack(
                        [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], 1
                    )
                    pts.append(rot + box[:3])
                p = torch.cat(pts)
                xyz.append(p)
                bi.append(torch.full((p.shape[0],), f, dtype=torch.int64))
            xyz = torch.cat(xyz)
            feats[name] = PointFeatures(
                xyz=xyz,
                features=torch.randn(xyz.shape[0], ch, generator=g) * self.scale,
                batch_index=torch.cat(bi),
                stride=self.strides[name],
            )
        boxes = torch.zeros(b, num_proposals, 7)
        labels = torch.zeros(b, num_proposals, dtype=torch.int64)
        valid = torch.zeros(b, num_proposals, dtype=torch.bool)
        for f in range(b):
            gb = gt.boxes[f][gt.valid[f]]
            gl = gt.labels[f][gt.valid[f]]
            for k in range(num_proposals):
                if gb.shape[0] == 0:
                    break
                j = k % gb.shape[0]
                jitter = torch.randn(7, generator=g) * torch.tensor([0.3, 0.3, 0.1, 0.1, 0.1, 0.05, 0.1])
                boxes[f, k] = gb[j] + jitter
                labels[f, k] = gl[j]
                valid[f, k] = True
        boxes[..., 3:6] = boxes[..., 3:6].clamp_min(0.3)
        scores = torch.rand(b, num_proposals, generator=g)
        return RPNOutput(Proposals(boxes, scores, labels, valid), feats, {})


def make_gt(b: int = 2) -> GroundTruth:
    boxes = torch.tensor(
        [
            [
                [10.0, 2.0, -1.0, 3.9, 1.6, 1.5, 0.3],
                [20.0, -5.0, -0.8, 0.8, 0.6, 1.7, -1.2],
                [15.0, 8.0, -1.0, 1.8, 0.6, 1.7, 2.5],
            ],
            [
                [12.0, -3.0, -1.0, 4.2, 1.7, 1.6, -2.9],
                [25.0, 4.0, -0.9, 3.8, 1.6, 1.5, 1.4],
                [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0],
            ],
        ]
    )[:b]
    labels = torch.tensor([[0, 1, 2], [0, 0, 0]])[:b]
    valid = torch.tensor([[True, True, True], [True, True, False]])[:b]
    return GroundTruth(boxes, labels, valid)


@pytest.fixture
def gt() -> GroundTruth:
    return make_gt()


@pytest.fixture
def rpn() -> DummyRPN:
    return DummyRPN()
