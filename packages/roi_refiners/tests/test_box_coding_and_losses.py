"""Canonical residuals (heading flip), decoding, and the refinement losses by hand."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.roi_refiners.box_coding import canonical_boxes, decode_residuals, encode_residuals
from apro3d.roi_refiners.losses import RefinementLoss, RefinementLossConfig, corner_loss, smooth_l1
from apro3d.roi_refiners.target_sampler import RoiTargets

box = st.tuples(
    st.floats(-50, 50),
    st.floats(-50, 50),
    st.floats(-3, 3),
    st.floats(0.2, 6),
    st.floats(0.2, 4),
    st.floats(0.2, 3),
    st.floats(-7, 7),
)


def test_canonical_boxes_by_hand():
    roi = torch.tensor([[10.0, 5.0, 1.0, 4.0, 2.0, 1.5, math.pi / 2]])
    # GT 1 m ahead of the ROI along its heading (+y in LiDAR), heading +0.1 relative
    gt = torch.tensor([[10.0, 6.0, 1.5, 4.2, 2.1, 1.4, math.pi / 2 + 0.1]])
    c = canonical_boxes(gt, roi)[0]
    torch.testing.assert_close(c, torch.tensor([1.0, 0.0, 0.5, 4.2, 2.1, 1.4, 0.1]), atol=1e-5, rtol=0)
    # a GT pointing backwards is flipped by pi towards the ROI heading
    gt_back = gt.clone()
    gt_back[0, 6] += math.pi
    c = canonical_boxes(gt_back, roi)[0]
    assert abs(float(c[6]) - 0.1) < 1e-5
    # residuals: offsets over the ROI's BEV diagonal, dz over dz, log size ratios, heading difference
    t = encode_residuals(gt, roi)[0]
    diag = math.hypot(4.0, 2.0)
    want = [1.0 / diag, 0.0, 0.5 / 1.5, math.log(4.2 / 4.0), math.log(2.1 / 2.0), math.log(1.4 / 1.5), 0.1]
    torch.testing.assert_close(t, torch.tensor(want), atol=1e-5, rtol=0)


@settings(max_examples=50, deadline=None)
@given(gt=box, roi=box)
def test_decode_inverts_encode_up_to_the_flip(gt, roi):
    g = torch.tensor([gt], dtype=torch.float64)
    r = torch.tensor([roi], dtype=torch.float64)
    dec = decode_residuals(encode_residuals(g, r), r)[0]
    torch.testing.assert_close(dec[:6], g[0, :6], atol=1e-8, rtol=1e-8)
    d = (float(dec[6]) - gt[6]) % math.pi  # equal heading up to a half turn (box symmetry)
    assert min(d, math.pi - d) < 1e-8
    rel = float(dec[6]) - roi[6]
    assert -math.pi / 2 - 1e-9 <= rel <= math.pi / 2 + 1e-9


def test_decode_keeps_batch_shape_and_zero_residuals_give_the_roi():
    rois = torch.tensor([[[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.7]] * 3] * 2)
    torch.testing.assert_close(decode_residuals(torch.zeros(2, 3, 7), rois), rois)


def test_smooth_l1_by_hand():
    d = torch.tensor([0.0, 0.05, -0.05, 0.5, -2.0])
    beta = 0.1
    torch.testing.assert_close(smooth_l1(d, beta), torch.tensor([0.0, 0.0125, 0.0125, 0.45, 1.95]))


def test_corner_loss_zero_for_same_and_reversed_box():
    b = torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3]])
    rev = b.clone()
    rev[0, 6] += math.pi
    assert float(corner_loss(b, b)[0]) == 0.0
    assert float(corner_loss(b, rev)[0]) < 1e-10
    shifted = b.clone()
    shifted[0, 0] += 0.5  # every corner moves 0.5 m: Huber 0.5 * 0.5^2
    torch.testing.assert_close(corner_loss(shifted, b)[0], torch.tensor(0.125), atol=1e-6, rtol=0)
    far = b.clone()
    far[0, 2] += 3.0  # linear part: 3 - 0.5 (the reversed box is farther for every corner)
    torch.testing.assert_close(corner_loss(far, b)[0], torch.tensor(2.5), atol=1e-6, rtol=0)


def _targets(rois, gt, iou, valid):
    from apro3d.roi_refiners.target_sampler import normalised_iou

    return RoiTargets(
        rois=rois,
        labels=torch.zeros(valid.shape, dtype=torch.int64),
        valid=valid,
        scores=torch.ones(valid.shape),
        iou=iou,
        gt_boxes=gt,
        cls_target=normalised_iou(iou, 0.25, 0.75) * valid,
        reg_mask=(iou > 0.55) & valid,
    )


def test_refinement_loss_by_hand():
    rois = torch.tensor([[[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]] * 3])
    gt = rois.clone()
    gt[0, 0, 0] = 0.3
    iou = torch.tensor([[0.9, 0.5, 0.1]])
    valid = torch.tensor([[True, True, False]])
    cls = torch.tensor([[2.0, -1.0, 5.0]], requires_grad=True)
    reg = torch.zeros(1, 3, 7, requires_grad=True)
    loss = RefinementLoss(RefinementLossConfig())(
        cls, reg, _targets(rois, gt, iou, valid), anchor=torch.zeros(())
    )
    sig = torch.sigmoid(torch.tensor([2.0, -1.0]))
    want_cls = -(torch.log(sig[0]) + (0.5 * torch.log(sig[1]) + 0.5 * torch.log(1 - sig[1]))) / 2
    torch.testing.assert_close(loss["refine_cls"], want_cls)
    t = 0.3 / math.hypot(4, 2)  # only the first ROI is foreground; residual target x only
    torch.testing.assert_close(
        loss["refine_reg"], torch.tensor(0.5 * t * t * 9), atol=1e-6, rtol=0
    )  # t < beta
    torch.testing.assert_close(loss["refine_corner"], torch.tensor(0.5 * 0.3**2), atol=1e-6, rtol=0)
    sum(loss.values()).backward()
    assert float(cls.grad[0, 2]) == 0.0  # the invalid ROI gets no gradient


def test_refinement_loss_without_foreground_is_zero_and_attached():
    rois = torch.tensor([[[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]])
    anchor = torch.zeros((), requires_grad=True) * 1.0
    reg = torch.zeros(1, 1, 7, requires_grad=True)
    loss = RefinementLoss()(
        torch.zeros(1, 1, requires_grad=True),
        reg,
        _targets(rois, rois, torch.tensor([[0.0]]), torch.tensor([[True]])),
        anchor,
    )
    assert float(loss["refine_reg"].detach()) == 0.0 and float(loss["refine_corner"].detach()) == 0.0
    assert loss["refine_reg"].requires_grad


def test_loss_config_errors():
    with pytest.raises(ValueError, match="code_weights"):
        RefinementLossConfig(code_weights=(1.0,) * 6)
