"""Anchor-head losses against their formulas; the head's total loss against an explicit per-anchor loop;
decoding with the direction classifier."""

from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.voxel_backbones import anchor_head_losses as L
from apro3d.voxel_backbones.anchor_head import AnchorHead, AnchorHeadConfig, HeadPredictions
from apro3d.voxel_backbones.presets import KITTI_CLASSES
from apro3d.voxel_backbones.target_assigner import AnchorTargets


def test_focal_loss_formula():
    x = torch.tensor([-3.0, -0.5, 0.0, 0.7, 4.0], dtype=torch.float64)
    for t in (0.0, 1.0):
        tt = torch.full_like(x, t)
        got = L.sigmoid_focal_loss(x, tt, alpha=0.25, gamma=2.0)
        p = 1 / (1 + torch.exp(-x))
        if t == 1.0:
            want = -0.25 * (1 - p) ** 2 * torch.log(p)
        else:
            want = -0.75 * p ** 2 * torch.log(1 - p)
        torch.testing.assert_close(got, want)


def test_focal_loss_is_stable_for_large_logits():
    x = torch.tensor([-200.0, 200.0])
    out = L.sigmoid_focal_loss(x, torch.tensor([1.0, 0.0]))
    # (1 - pt)^2 = 1 and BCE = 200: alpha 0.25 for the positive, 0.75 for the negative
    torch.testing.assert_close(out, torch.tensor([50.0, 150.0]))


def test_smooth_l1_formula():
    d = torch.tensor([-1.0, -0.1, 0.0, 0.05, 0.5])
    beta = 1 / 9
    want = torch.tensor([1 - 0.5 / 9, 0.5 * 0.01 * 9, 0.0, 0.5 * 0.0025 * 9, 0.5 - 0.5 / 9])
    torch.testing.assert_close(L.smooth_l1(d, beta), want)
    torch.testing.assert_close(L.smooth_l1(d, 0.0), d.abs())


@settings(max_examples=50, deadline=None)
@given(a=st.floats(-10, 10), b=st.floats(-10, 10))
def test_sin_difference_property(a, b):
    p = torch.tensor([[1.0, 2, 3, 4, 5, 6, a]], dtype=torch.float64)
    t = torch.tensor([[0.5, 1, 1, 1, 1, 1, b]], dtype=torch.float64)
    pe, te = L.add_sin_difference(p, t)
    torch.testing.assert_close(pe[0, :6], p[0, :6])
    torch.testing.assert_close(te[0, :6], t[0, :6])
    assert abs(float(pe[0, 6] - te[0, 6]) - math.sin(a - b)) < 1e-9
    # a half-turn flip of the prediction costs the same
    pf, tf = L.add_sin_difference(p + torch.tensor([0, 0, 0, 0, 0, 0, math.pi], dtype=torch.float64), t)
    assert abs(abs(float(pf[0, 6] - tf[0, 6])) - abs(math.sin(a - b))) < 1e-9


def test_direction_bins_by_hand():
    off = math.pi / 4
    h = torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2, off - 1e-6, off + 1e-6, off + math.pi + 1e-6])
    assert L.direction_bins(h, off, 2).tolist() == [1, 0, 0, 1, 1, 0, 1]


def _random_preds(head: AnchorHead, b: int, gen: torch.Generator) -> HeadPredictions:
    anchors, cls = head.anchors(torch.device("cpu"), torch.float32)
    n = anchors.shape[0]
    return HeadPredictions(cls_logits=torch.randn(b, n, 3, generator=gen, dtype=torch.float64),
                           box_codes=torch.randn(b, n, 7, generator=gen, dtype=torch.float64) * 0.3,
                           dir_logits=torch.randn(b, n, 2, generator=gen, dtype=torch.float64),
                           anchors=anchors.double(), anchor_class=cls)


def test_head_loss_equals_explicit_loop():
    cfg = AnchorHeadConfig(classes=KITTI_CLASSES)
    head = AnchorHead(512, cfg, (0.0, -3.2, -3.0, 6.4, 3.2, 1.0), (64, 64, 40))
    g = torch.Generator().manual_seed(3)
    b = 2
    preds = _random_preds(head, b, g)
    n = preds.anchors.shape[0]
    u = torch.rand(b, n, generator=g)
    positive, negative = u < 0.05, u > 0.5
    targets = AnchorTargets(positive=positive, negative=negative,
                            labels=torch.randint(0, 3, (b, n), generator=g),
                            gt_index=torch.zeros(b, n, dtype=torch.int64),
                            box_targets=torch.randn(b, n, 7, generator=g, dtype=torch.float64) * positive[..., None])
    got = head.loss_from_targets(preds, targets)

    cls_sum = loc_sum = dir_sum = 0.0
    for i in range(b):
        npos = max(1, int(positive[i].sum()))
        for j in range(n):
            x = preds.cls_logits[i, j]
            if positive[i, j] or negative[i, j]:
                for c in range(3):
                    t = 1.0 if (positive[i, j] and targets.labels[i, j] == c) else 0.0
                    p = torch.sigmoid(x[c])
                    pt = p if t else 1 - p
                    a = 0.25 if t else 0.75
                    cls_sum += float(-a * (1 - pt) ** 2 * torch.log(pt)) / npos
            if positive[i, j]:
                d = preds.box_codes[i, j] - targets.box_targets[i, j]
                pa, ta = float(preds.box_codes[i, j, 6]), float(targets.box_targets[i, j, 6])
                d[6] = math.sin(pa) * math.cos(ta) - math.cos(pa) * math.sin(ta)
                for v in d.abs().tolist():
                    loc_sum += (0.5 * v * v * 9 if v < 1 / 9 else v - 0.5 / 9) / npos
                heading = ta + float(preds.anchors[j, 6])
                k = int(((heading - math.pi / 4) % (2 * math.pi)) // math.pi)
                logp = torch.log_softmax(preds.dir_logits[i, j], dim=0)[k]
                dir_sum += float(-logp) / npos
    torch.testing.assert_close(got["rpn_cls"], torch.tensor(cls_sum / b, dtype=torch.float64) * 1.0)
    torch.testing.assert_close(got["rpn_loc"], torch.tensor(loc_sum / b, dtype=torch.float64) * 2.0)
    torch.testing.assert_close(got["rpn_dir"], torch.tensor(dir_sum / b, dtype=torch.float64) * 0.2)


def test_decode_uses_direction_classifier():
    cfg = AnchorHeadConfig(classes=KITTI_CLASSES)
    head = AnchorHead(512, cfg, (0.0, -3.2, -3.0, 6.4, 3.2, 1.0), (64, 64, 40))
    anchors, cls = head.anchors(torch.device("cpu"), torch.float64)
    n = anchors.shape[0]
    codes = torch.zeros(1, n, 7, dtype=torch.float64)
    codes[0, :, 6] = torch.linspace(-3, 3, n, dtype=torch.float64)
    for label in (0, 1):
        dir_logits = torch.zeros(1, n, 2, dtype=torch.float64)
        dir_logits[..., label] = 5.0
        boxes = head.decode(HeadPredictions(torch.zeros(1, n, 3, dtype=torch.float64), codes, dir_logits,
                                            anchors, cls))
        raw = codes[0, :, 6] + anchors[:, 6]
        h = boxes[0, :, 6]
        # same axis as the regressed heading (differs by a multiple of pi) ...
        k = (h - raw) / math.pi
        torch.testing.assert_close(k, k.round())
        # ... on the half-turn chosen by the classifier: h - pi/4 in [label * pi, (label + 1) * pi)
        assert torch.all(L.direction_bins(h, math.pi / 4, 2) == label)
        torch.testing.assert_close(boxes[0, :, :6], head.box_coder.decode(codes[0], anchors)[:, :6])


def test_head_parameter_count_and_init():
    head = AnchorHead(512, AnchorHeadConfig(classes=KITTI_CLASSES), (0.0, -40.0, -3.0, 70.4, 40.0, 1.0),
                      (1408, 1600, 40))
    assert sum(p.numel() for p in head.parameters()) == 36936
    assert head.map_size == (200, 176)
    torch.testing.assert_close(torch.sigmoid(head.conv_cls.bias), torch.full((18,), 0.01))
