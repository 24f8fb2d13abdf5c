"""The auxiliary point head: targets on a constructed scene, loss semantics, parameter count."""

from __future__ import annotations

import math

import torch

from apro3d.box_ops.structures import GroundTruth, PointFeatures
from apro3d.roi_refiners.point_head import AuxiliaryPointHead, AuxiliaryPointHeadConfig, sigmoid_focal_loss


def _gt():
    return GroundTruth(
        torch.tensor([[[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, math.pi / 2]]]),
        torch.tensor([[1]]),
        torch.ones(1, 1, dtype=torch.bool),
    )


POINTS = torch.tensor(
    [
        [0.5, -0.25, 0.5],  # inside
        [1.05, 0.0, 0.0],  # only inside the box enlarged by 0.2: ignored
        [3.0, 0.0, 0.0],
    ]
)  # background


def test_parameter_count_is_the_official_one():
    assert sum(p.numel() for p in AuxiliaryPointHead().parameters()) == 34_439


def test_targets_by_hand():
    head = AuxiliaryPointHead()
    fg, ignore, part, center = head.targets(POINTS, torch.zeros(3, dtype=torch.int64), _gt())
    assert fg.tolist() == [True, False, False]
    assert ignore.tolist() == [False, True, False]
    # heading pi/2: box frame x = LiDAR y, box frame y = -LiDAR x
    local = torch.tensor([-0.25, -0.5, 0.5])
    torch.testing.assert_close(part[0], local / 2.0 + 0.5)
    assert float(part[1:].abs().sum()) == 0
    diag = math.hypot(0.8, 0.6)  # class 1 mean size (pedestrian) 0.8 x 0.6 x 1.73
    torch.testing.assert_close(center[0], torch.tensor([-0.5 / diag, 0.25 / diag, -0.5 / 1.73]))


def test_losses_ignore_margin_points_and_normalise_by_positives():
    torch.manual_seed(0)
    cfg = AuxiliaryPointHeadConfig(sources=(("a", 4),), unified_dim=4, hidden=8)
    head = AuxiliaryPointHead(cfg).eval()
    feats = torch.randn(3, 4)
    pf = {"a": PointFeatures(POINTS, feats, torch.zeros(3, dtype=torch.int64), stride=4)}
    losses = head(pf, _gt())
    assert set(losses) == {"aux_cls", "aux_part", "aux_center"}
    _, _, cls, part, center = head.predict(pf)
    want_cls = sigmoid_focal_loss(cls[[0, 2]], torch.tensor([1.0, 0.0]), 0.25, 2.0).sum() / 1
    torch.testing.assert_close(losses["aux_cls"], want_cls)
    # the ignored point's features do not change the classification loss; the background's do
    pf2 = {
        "a": PointFeatures(
            POINTS,
            torch.cat([feats[:1], feats[1:2] * 5, feats[2:]]),
            torch.zeros(3, dtype=torch.int64),
            stride=4,
        )
    }
    torch.testing.assert_close(head(pf2, _gt())["aux_cls"], losses["aux_cls"])
    assert losses["aux_part"] > 0 and losses["aux_center"] > 0


def test_focal_loss_by_hand():
    x = torch.tensor([0.0, 2.0])
    t = torch.tensor([1.0, 0.0])
    p = torch.sigmoid(x)
    want = torch.stack([0.25 * (1 - p[0]) ** 2 * -torch.log(p[0]), 0.75 * p[1] ** 2 * -torch.log(1 - p[1])])
    torch.testing.assert_close(sigmoid_focal_loss(x, t, 0.25, 2.0), want)


def test_no_gt_gives_finite_losses():
    head = AuxiliaryPointHead(AuxiliaryPointHeadConfig(sources=(("a", 4),), unified_dim=4, hidden=8)).eval()
    pf = {"a": PointFeatures(POINTS, torch.randn(3, 4), torch.zeros(3, dtype=torch.int64), stride=4)}
    no_gt = GroundTruth(
        torch.zeros(1, 0, 7), torch.zeros(1, 0, dtype=torch.int64), torch.zeros(1, 0, dtype=torch.bool)
    )
    losses = head(pf, no_gt)
    assert all(torch.isfinite(v) for v in losses.values())
    assert float(losses["aux_part"].detach()) == 0.0
