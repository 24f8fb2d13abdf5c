"""The auxiliary point head: targets on a constructed scene, loss semantics, parameter count."""

from __future__ import annotations

import math

import torch

from apro3d.box_ops.structures import GroundTruth, PointFeatures
from apro3d.roi_refiners.point_head import (
    AuxiliaryPointHead,
    AuxiliaryPointHeadConfig,
    branch_on_rows,
    sigmoid_focal_loss,
)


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
    no_gt = GroundTruth(torch.zeros(1, 0, 7), torch.zeros(1, 0, dtype=torch.int64), torch.zeros(1, 0, dtype=torch.bool))
    losses = head(pf, no_gt)
    assert all(torch.isfinite(v) for v in losses.values())
    assert float(losses["aux_part"].detach()) == 0.0


def _reference_losses(head, pf, gt):
    """The head's losses computed the plain way: every branch over every point, then masked."""
    cfg = head.config
    xyz, bi, cls, part, center = head.predict(pf)
    fg, ignore, part_t, center_t = head.targets(xyz.detach(), bi, gt)
    n_pos = max(int(fg.sum()), 1)
    fgw = fg.to(cls.dtype)
    w = (~ignore).to(cls.dtype) / n_pos
    bce = torch.nn.functional.binary_cross_entropy_with_logits(part, part_t.clamp(0, 1), reduction="none")
    d = (center - center_t).abs()
    b = cfg.smooth_l1_beta
    sl1 = torch.where(d < b, 0.5 * d * d / b, d - 0.5 * b)
    return {
        "aux_cls": (sigmoid_focal_loss(cls, fgw, cfg.focal_alpha, cfg.focal_gamma) * w).sum(),
        "aux_part": (bce.sum(-1) * fgw).sum() / (3 * n_pos),
        "aux_center": (sl1.sum(-1) * fgw).sum() / n_pos,
    }


def _scene(n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    xyz = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([8.0, 8.0, 2.5])
    gt = GroundTruth(
        torch.tensor([[[0.0, 0.0, 0.0, 3.0, 2.0, 2.0, 0.3], [2.5, 2.5, 0.0, 1.0, 1.0, 2.0, 1.0]]], dtype=torch.float64),
        torch.tensor([[0, 1]]),
        torch.ones(1, 2, dtype=torch.bool),
    )
    cfg = AuxiliaryPointHeadConfig(sources=(("a", 5), ("b", 6)), unified_dim=8, hidden=16)
    feats = {
        "a": PointFeatures(
            xyz[:150],
            torch.randn(150, 5, generator=g, dtype=torch.float64),
            torch.zeros(150, dtype=torch.int64),
            stride=4,
        ),
        "b": PointFeatures(
            xyz[150:],
            torch.randn(n - 150, 6, generator=g, dtype=torch.float64),
            torch.zeros(n - 150, dtype=torch.int64),
            stride=8,
        ),
    }
    return cfg, feats, gt


def test_losses_grads_and_running_stats_match_the_all_points_head_in_training():
    """The head runs its part/centre branches on foreground points only; against the plain head
    (every branch over every point, masked): same losses, gradients of every parameter and input,
    and BatchNorm running statistics, in float64 over three training steps."""
    cfg, feats, gt = _scene()
    torch.manual_seed(1)
    fast = AuxiliaryPointHead(cfg).double().train()
    plain = AuxiliaryPointHead(cfg).double().train()
    plain.load_state_dict(fast.state_dict())
    with torch.no_grad():  # non-trivial BN affine parameters
        for m in list(fast.modules()):
            if isinstance(m, torch.nn.BatchNorm1d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
    plain.load_state_dict(fast.state_dict())
    fg, *_ = fast.targets(torch.cat([f.xyz for f in feats.values()]), torch.zeros(400, dtype=torch.int64), gt)
    assert 10 < int(fg.sum()) < 200  # a real subset
    for _ in range(3):
        fa = {
            k: PointFeatures(v.xyz, v.features.clone().requires_grad_(), v.batch_index, v.stride)
            for k, v in feats.items()
        }
        fb = {
            k: PointFeatures(v.xyz, v.features.clone().requires_grad_(), v.batch_index, v.stride)
            for k, v in feats.items()
        }
        got, want = fast(fa, gt), _reference_losses(plain, fb, gt)
        for k in want:
            torch.testing.assert_close(got[k], want[k], rtol=1e-10, atol=1e-12)
        sum(got.values()).backward()
        sum(want.values()).backward()
        for (name, p), q in zip(fast.named_parameters(), plain.parameters(), strict=True):
            torch.testing.assert_close(p.grad, q.grad, rtol=1e-9, atol=1e-12, msg=name)
        for k in feats:
            torch.testing.assert_close(fa[k].features.grad, fb[k].features.grad, rtol=1e-9, atol=1e-12)
        for (name, b), c in zip(fast.named_buffers(), plain.buffers(), strict=True):
            torch.testing.assert_close(b, c, rtol=1e-10, atol=1e-12, msg=name)
        with torch.no_grad():
            for p, q in zip(fast.parameters(), plain.parameters(), strict=True):
                p.sub_(0.1 * p.grad)
                q.sub_(0.1 * q.grad)
                p.grad = q.grad = None
    fast.eval(), plain.eval()
    got, want = fast(feats, gt), _reference_losses(plain, feats, gt)
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=1e-10, atol=1e-12)


def test_branch_on_rows_fails_without_moments_in_training():
    cfg, feats, gt = _scene()
    head = AuxiliaryPointHead(cfg).double().train()
    x = torch.randn(10, 8, dtype=torch.float64)
    try:
        branch_on_rows(head.part, x, torch.arange(3), (None, None))
    except ValueError as e:
        assert "moments" in str(e)
    else:
        raise AssertionError("expected a ValueError")
