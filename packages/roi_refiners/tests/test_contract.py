"""The RFE fulfils the Refiner contract on a hand-written dummy RPN (no spconv anywhere)."""

from __future__ import annotations

import pytest
import torch

from apro3d.box_ops.structures import FeatureSpec, Refiner, RPNOutput, check_feature_specs
from apro3d.roi_refiners import RoiFeatureEncoder

from .conftest import DummyRPN, make_gt, small_config
from .refiner_contract import RefinerContract


class TestRoiFeatureEncoderContract(RefinerContract):
    def make_refiner(self):
        return RoiFeatureEncoder(small_config())

    def make_rpn_output(self, gt, num_proposals, seed=0):
        return DummyRPN().make_output(gt, num_proposals, seed)


class TestRoiFeatureEncoderAblationsContract(RefinerContract):
    """The ablation variants keep the contract: multi-head attention, all-at-once, `vertices`."""

    def make_refiner(self):
        return RoiFeatureEncoder(
            small_config(
                attention="multihead",
                heads=2,
                scheme="all_at_once",
                depth=2,
                position_encoding="vertices",
                auxiliary=None,
            )
        )

    def make_rpn_output(self, gt, num_proposals, seed=0):
        return DummyRPN().make_output(gt, num_proposals, seed)


def test_is_a_refiner_and_declares_its_features():
    rfe = RoiFeatureEncoder(small_config())
    assert isinstance(rfe, Refiner)
    assert {s.name for s in rfe.required_features} == {"x_conv1", "x_conv3", "x_conv4"}
    check_feature_specs(rfe.required_features, DummyRPN.feature_channels)
    with pytest.raises(ValueError, match="x_conv3"):
        check_feature_specs(rfe.required_features, {"x_conv1": 4, "x_conv4": 8})


def test_missing_or_mismatched_feature_maps_fail_clearly():
    rfe = RoiFeatureEncoder(small_config()).eval()
    out = DummyRPN().make_output(make_gt(), 4)
    feats = dict(out.features)
    del feats["x_conv3"]
    with pytest.raises(ValueError, match="missing \\['x_conv3'\\]"):
        rfe(RPNOutput(out.proposals, feats))
    wrong = RoiFeatureEncoder(
        small_config(sources=(small_config().sources[0].__class__("x_conv4", 5, 4),), auxiliary=None)
    ).eval()
    with pytest.raises(ValueError, match="expected 5 channels, got 8"):
        wrong(out)
    assert wrong.required_features == [FeatureSpec("x_conv4", 5)]


def test_bad_labels_fail():
    rfe = RoiFeatureEncoder(small_config()).eval()
    out = DummyRPN().make_output(make_gt(), 4)
    out.proposals.labels[0, 0] = 3
    with pytest.raises(ValueError, match="labels"):
        rfe(out)


def test_backbone_gradient_through_pooling_is_a_flag():
    gt = make_gt()
    for detach, expect in ((True, False), (False, True)):
        torch.manual_seed(0)
        rpn = DummyRPN()
        rfe = RoiFeatureEncoder(small_config(detach_pooled_features=detach, auxiliary=None)).train()
        out = rfe(rpn.make_output(gt, 6), gt)
        sum(out.losses.values()).backward()
        got = rpn.scale.grad is not None and float(rpn.scale.grad.abs()) > 0
        assert got == expect


def test_eval_with_gt_gives_losses_on_the_proposals():
    torch.manual_seed(0)
    rfe = RoiFeatureEncoder(small_config()).eval()
    gt = make_gt()
    out = rfe(DummyRPN().make_output(gt, 5), gt)
    assert out.boxes.shape[:2] == (2, 5)
    assert {"refine_cls", "refine_reg", "refine_corner", "aux_cls", "aux_part", "aux_center"} == set(
        out.losses
    )


def test_config_errors():
    with pytest.raises(ValueError, match="attention"):
        small_config(attention="dot")
    with pytest.raises(ValueError, match="scheme"):
        small_config(scheme="parallel")
    with pytest.raises(ValueError, match="heads"):
        small_config(attention="multihead", heads=3)
    with pytest.raises(ValueError, match="distinct"):
        small_config(sources=small_config().sources[:1] * 2)


def test_no_roi_at_all_gives_zero_refinement_losses():
    rfe = RoiFeatureEncoder(small_config()).train()
    gt = make_gt()
    out = DummyRPN().make_output(gt, 4)
    out.proposals.valid[:] = False
    no_gt = type(gt)(gt.boxes, gt.labels, torch.zeros_like(gt.valid))
    res = rfe(out, no_gt)
    assert all(float(res.losses[k].detach()) == 0.0 for k in ("refine_cls", "refine_reg", "refine_corner"))
    assert float(res.losses["aux_cls"].detach()) > 0  # the point head still learns background
