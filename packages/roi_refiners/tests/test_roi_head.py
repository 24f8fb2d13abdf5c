"""The RoI-head skeleton: a refiner built from parts only (DESIGN.md, "Adding a fourth refiner")
keeps the whole Refiner contract, and the three refiners of the package are such builds."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from apro3d.box_ops.structures import FeatureSpec, Refiner, RPNOutput
from apro3d.roi_refiners import PartA2FCHead, PointRCNNHead, RoiFeatureEncoder
from apro3d.roi_refiners.extractors import PointPoolExtractor
from apro3d.roi_refiners.losses import RefinementLossConfig
from apro3d.roi_refiners.roi_feature_encoder import PoolSource
from apro3d.roi_refiners.roi_head import RoiExtractor, RoiHead, check_rpn_features
from apro3d.roi_refiners.target_sampler import RoiTargetConfig

from .conftest import DummyRPN, make_gt
from .refiner_contract import RefinerContract


class MeanPoolHead(RoiHead):
    """A fourth refiner written as the DESIGN recipe says: an extractor (the RFE's point pooling of
    one map), an encoder (mean of the pooled features, masked by emptiness) and two linear heads."""

    def __init__(self):
        super().__init__(3, RoiTargetConfig(rois_per_frame=8, bg_iou=0.25, add_gt_to_candidates=True),
                         RefinementLossConfig())
        self.extractor = PointPoolExtractor((PoolSource("x_conv3", 8, 6),), (0.5, 0.5, 0.5), detach=False)
        self.required_features = list(self.extractor.required_features)
        self.encoder = nn.Linear(8 + 3, 16)
        self.cls = nn.Linear(16, 1)
        self.reg = nn.Linear(16, 7)

    def encode_rois(self, extracted, rois, labels):
        p = extracted["x_conv3"]
        x = torch.cat([p.features, p.xyz], dim=-1).mean(dim=1) * (~p.empty).unsqueeze(-1).to(p.features.dtype)
        return torch.relu(self.encoder(x))

    def run_heads(self, encoded):
        return self.cls(encoded).reshape(-1), self.reg(encoded)


class TestMeanPoolHeadContract(RefinerContract):
    def make_refiner(self):
        return MeanPoolHead()

    def make_rpn_output(self, gt, num_proposals, seed=0):
        return DummyRPN().make_output(gt, num_proposals, seed)


def test_the_skeleton_checks_the_declared_features():
    head = MeanPoolHead().eval()
    assert isinstance(head, Refiner)
    out = DummyRPN().make_output(make_gt(), 3)
    feats = {k: v for k, v in out.features.items() if k != "x_conv3"}
    with pytest.raises(ValueError, match=r"expected maps \['x_conv3'\], missing \['x_conv3'\]; offered"):
        head(RPNOutput(out.proposals, feats))
    with pytest.raises(ValueError, match=r"rpn_output.features\['x_conv1'\]: expected 5 channels, got 4"):
        check_rpn_features([FeatureSpec("x_conv1", 5)], out.features)


def test_a_batch_without_rois_gives_every_parameter_a_zero_gradient():
    head = MeanPoolHead().train()
    gt = make_gt()
    out = DummyRPN().make_output(gt, 3)
    p = out.proposals
    none = RPNOutput(type(p)(p.boxes, p.scores, p.labels, torch.zeros_like(p.valid)), out.features)
    no_gt = type(gt)(gt.boxes, gt.labels, torch.zeros_like(gt.valid))
    losses = head(none, no_gt).losses
    assert set(losses) == {"refine_cls", "refine_reg", "refine_corner"}
    sum(losses.values()).backward()
    for name, prm in head.named_parameters():
        assert prm.grad is not None and float(prm.grad.abs().sum()) == 0.0, name


@pytest.mark.parametrize("cls", [RoiFeatureEncoder, PartA2FCHead, PointRCNNHead])
def test_the_three_refiners_are_built_from_parts(cls):
    assert issubclass(cls, RoiHead)
    # the flow is the skeleton's: no refiner writes forward, refine or the losses again
    for name in ("forward", "refine", "loss_anchor"):
        assert name not in cls.__dict__, name
    assert "encode_rois" in cls.__dict__ and "run_heads" in cls.__dict__


def test_extractors_hold_no_parameters():
    from apro3d.roi_refiners.extractors import PointRCNNPoolExtractor, RoiAwareExtractor

    for ex in (PointPoolExtractor((PoolSource("a", 4, 2),), (0.0, 0.0, 0.0), True),
               RoiAwareExtractor("up_x1", 16, "point_parts", 3, 4, 0.3, False),
               PointRCNNPoolExtractor("f", 8, "s", 16, (0.0, 0.0, 0.0), 70.0)):
        assert isinstance(ex, RoiExtractor) and not list(ex.parameters()) and not ex.state_dict()
        assert ex.required_features
