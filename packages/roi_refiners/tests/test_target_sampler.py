"""ROI target sampling on constructed cases with known IoUs."""

from __future__ import annotations

import pytest
import torch

from apro3d.box_ops import iou_3d
from apro3d.box_ops.structures import GroundTruth
from apro3d.roi_refiners.target_sampler import RoiTargetConfig, RoiTargetSampler, normalised_iou

CAR = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]


def shifted(t: float) -> list[float]:
    """A copy of CAR moved by t along x: IoU = (4 - t) / (4 + t) for t < 4."""
    return [t] + CAR[1:]


def iou_of(t):
    return max(4 - t, 0) / (4 + t) if t < 4 else 0.0


def frame(shifts, labels=None, gt_label=0):
    k = len(shifts)
    boxes = torch.tensor([shifted(t) for t in shifts]).view(1, k, 7)
    labels = torch.tensor(labels if labels is not None else [0] * k).view(1, k)
    valid = torch.ones(1, k, dtype=torch.bool)
    scores = torch.rand(1, k)
    gt = GroundTruth(
        torch.tensor([CAR]).view(1, 1, 7), torch.tensor([[gt_label]]), torch.ones(1, 1, dtype=torch.bool)
    )
    return boxes, labels, valid, scores, gt


FG = [0.0, 0.0, 1.0, 1.0, 1.0]  # IoU 1, 1, 0.6, 0.6, 0.6
HARD = [2.667] * 9  # IoU 0.2
GAP = [1.714] * 4  # IoU 0.4: neither fg nor bg
EASY = [10.0] * 5  # IoU 0
# the non-official options (issue 5's reading): hard background below 0.25 only, GT boxes as candidates
GAP_AND_GT = dict(bg_iou=0.25, add_gt_to_candidates=True)


def test_sampling_counts_and_thresholds():
    torch.manual_seed(0)
    cfg = RoiTargetConfig(rois_per_frame=16, **GAP_AND_GT)
    t = RoiTargetSampler(cfg).sample(*frame(FG + HARD + GAP + EASY))
    iou = t.iou[0]
    assert t.valid.all() and t.rois.shape == (1, 16, 7)
    fg = iou >= 0.55
    assert int(fg.sum()) == 6  # 5 proposals + the added GT box (< round(0.5 * 16) = 8)
    # foreground drawn without replacement: 6 distinct boxes
    assert len(set(t.scores[0][fg].tolist())) == 6  # scores are distinct per candidate (GT: 1)
    assert int(((iou >= 0.1) & (iou < 0.25)).sum()) == 8  # int(10 * 0.8) hard background
    assert int((iou < 0.1).sum()) == 2
    assert int(((iou >= 0.25) & (iou < 0.55)).sum()) == 0  # the gap is never sampled
    # IoU reported is the real 3D IoU with the matched GT
    torch.testing.assert_close(iou, iou_3d(t.rois[0], torch.tensor([CAR]))[:, 0].to(iou.dtype))
    torch.testing.assert_close(t.cls_target[0], normalised_iou(iou, 0.25, 0.75))
    assert torch.equal(t.reg_mask[0], iou > 0.55)
    assert torch.equal(t.gt_boxes[0], torch.tensor([CAR]).expand(16, 7))


def test_default_is_the_official_sampler():
    """The official subsample_rois with swh_kitti.yaml's numbers, counted by hand: foreground IoU >=
    min(REG_FG_THRESH 0.55, CLS_FG_THRESH 0.75); hard background the whole band [CLS_BG_THRESH_LO 0.1,
    REG_FG_THRESH 0.55), here IoU 0.2 and 0.4 alike; the GT box is not a candidate."""
    cfg = RoiTargetConfig()
    assert (cfg.fg_iou, cfg.bg_iou, cfg.bg_iou_lo, cfg.reg_fg_iou, cfg.add_gt_to_candidates) == \
        (0.55, 0.55, 0.1, 0.55, False)
    torch.manual_seed(0)
    t = RoiTargetSampler(RoiTargetConfig(rois_per_frame=16)).sample(*frame(FG + HARD + GAP + EASY))
    iou = t.iou[0]
    assert t.valid.all()
    assert int((iou >= 0.55).sum()) == 5  # the 5 proposals; no added GT box
    assert float(t.scores[0].max()) < 1.0  # an added GT box would carry score 1
    # background quota 16 - 5 = 11: hard min(int(11 * 0.8), 13) = 8, easy 3
    hard = (iou >= 0.1) & (iou < 0.55)
    assert int(hard.sum()) == 8 and int((iou < 0.1).sum()) == 3


def test_hard_background_is_drawn_from_the_whole_band():
    """Over many draws the hard background holds the 0.2- and 0.4-IoU candidates in the proportion
    of their counts (9 : 4), as uniform draws from [0.1, 0.55) give."""
    torch.manual_seed(0)
    sampler = RoiTargetSampler(RoiTargetConfig(rois_per_frame=64))
    n_low = n_high = 0
    for _ in range(50):
        iou = sampler.sample(*frame(FG + HARD + GAP + EASY)).iou[0]
        n_low += int(((iou >= 0.1) & (iou < 0.25)).sum())
        n_high += int(((iou >= 0.25) & (iou < 0.55)).sum())
    # hard quota min(int(59 * 0.8), 13 candidates) = 13 per draw, with replacement; expected share of
    # the 0.4 ROIs 4 / 13 = 0.31 (sd 0.018 over 650 draws); the old [0.1, 0.25) band gives 0
    assert n_low + n_high == 50 * 13
    assert abs(n_high / (n_low + n_high) - 4 / 13) < 0.06


def test_gap_option_never_samples_between_bg_and_fg():
    """bg_iou = 0.25 (an option): the 0.4-IoU candidates are neither background nor foreground."""
    torch.manual_seed(0)
    t = RoiTargetSampler(RoiTargetConfig(rois_per_frame=16, bg_iou=0.25)).sample(*frame(FG + GAP + EASY))
    iou = t.iou[0]
    assert int((iou >= 0.55).sum()) == 5
    assert int(((iou >= 0.25) & (iou < 0.55)).sum()) == 0 and int((iou < 0.1).sum()) == 11


def test_fg_quota_caps_foreground():
    torch.manual_seed(0)
    t = RoiTargetSampler(RoiTargetConfig(rois_per_frame=8)).sample(*frame([0.0] * 3 + [1.0] * 6 + EASY))
    assert int((t.iou[0] >= 0.55).sum()) == 4  # round(0.5 * 8)
    assert int((t.iou[0] < 0.1).sum()) == 4


def test_only_easy_background_fills_all_background_slots():
    torch.manual_seed(0)
    t = RoiTargetSampler(RoiTargetConfig(rois_per_frame=8)).sample(*frame(FG + EASY))
    assert int((t.iou[0] >= 0.55).sum()) == 4 and int((t.iou[0] < 0.1).sum()) == 4


def test_same_class_matching():
    """A proposal on top of the GT box but of another class is background (IoU 0)."""
    torch.manual_seed(0)
    t = RoiTargetSampler(RoiTargetConfig(rois_per_frame=4, add_gt_to_candidates=False)).sample(
        *frame([0.0, 0.0], labels=[1, 1], gt_label=0)
    )
    assert t.valid.all() and float(t.iou.max()) == 0.0 and (t.labels == 1).all()


def test_no_background_draws_foreground_with_replacement():
    torch.manual_seed(0)
    t = RoiTargetSampler(RoiTargetConfig(rois_per_frame=10)).sample(*frame([0.0, 1.0]))
    assert t.valid.all() and bool((t.iou[0] >= 0.55).all())


def test_gt_only_frame_and_empty_frame():
    boxes, labels, valid, scores, gt = frame([0.0])
    valid[:] = False  # no valid proposal: with the option, the GT box alone is the candidate
    with_gt = RoiTargetSampler(RoiTargetConfig(rois_per_frame=5, add_gt_to_candidates=True))
    t = with_gt.sample(boxes, labels, valid, scores, gt)
    assert t.valid.all() and torch.allclose(t.iou, torch.ones(1, 5))
    t = RoiTargetSampler(RoiTargetConfig(rois_per_frame=5)).sample(boxes, labels, valid, scores, gt)
    assert not t.valid.any()  # the official sampler: proposals only, none here
    empty_gt = GroundTruth(gt.boxes, gt.labels, torch.zeros(1, 1, dtype=torch.bool))
    t = with_gt.sample(boxes, labels, valid, scores, empty_gt)
    assert not t.valid.any()  # nothing to sample from


def test_frame_without_gt_is_all_background():
    torch.manual_seed(0)
    boxes, labels, valid, scores, gt = frame(FG)
    no_gt = GroundTruth(gt.boxes, gt.labels, torch.zeros(1, 1, dtype=torch.bool))
    t = RoiTargetSampler(RoiTargetConfig(rois_per_frame=6)).sample(boxes, labels, valid, scores, no_gt)
    assert t.valid.all() and float(t.iou.abs().max()) == 0.0 and not t.reg_mask.any()
    assert float(t.cls_target.abs().max()) == 0.0


def test_assign_keeps_the_proposal_layout():
    boxes, labels, valid, scores, gt = frame([0.0, 1.0, 10.0, 1.714])
    valid[0, 2] = False
    t = RoiTargetSampler().assign(boxes, labels, valid, scores, gt)
    assert t.rois.shape == (1, 4, 7) and torch.equal(t.valid, valid)
    torch.testing.assert_close(t.iou[0], torch.tensor([1.0, 0.6, 0.0, iou_of(1.714)]), atol=1e-3, rtol=0)
    torch.testing.assert_close(
        t.cls_target[0], torch.tensor([1.0, 0.7, 0.0, (iou_of(1.714) - 0.25) / 0.5]), atol=2e-3, rtol=0
    )


def test_normalised_iou_by_hand():
    iou = torch.tensor([0.0, 0.25, 0.5, 0.75, 0.9])
    torch.testing.assert_close(normalised_iou(iou, 0.25, 0.75), torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0]))


def test_config_errors():
    with pytest.raises(ValueError, match="rois_per_frame"):
        RoiTargetConfig(rois_per_frame=0)
    with pytest.raises(ValueError, match="IoU thresholds"):
        RoiTargetConfig(bg_iou=0.6)
    with pytest.raises(ValueError, match="fg_ratio"):
        RoiTargetConfig(fg_ratio=1.5)
