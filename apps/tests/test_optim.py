"""The one-cycle schedule against its hand-computed shape."""

import math

import pytest
import torch

from apro3d.app.optim import OptimConfig, build_optimizer


def test_one_cycle_matches_hand_computation():
    cfg = OptimConfig()
    p = torch.nn.Parameter(torch.zeros(3))
    total = 100
    opt, sched = build_optimizer([p], cfg, total)
    lrs, betas = [], []
    for _ in range(total):
        lrs.append(opt.param_groups[0]["lr"])
        betas.append(opt.param_groups[0]["betas"][0])
        p.grad = torch.ones(3)
        opt.step()
        sched.step() if len(lrs) < total else None
    assert lrs[0] == pytest.approx(0.001)
    peak = int(cfg.pct_start * total) - 1  # torch counts the warm-up phase end at pct*total - 1
    assert max(lrs) == pytest.approx(0.01) and lrs.index(max(lrs)) == peak
    assert betas[0] == pytest.approx(0.95) and betas[peak] == pytest.approx(0.85)
    # cosine annealing half-way through the second phase: midpoint of max and min lr
    mid = peak + (total - 1 - peak) // 2
    frac = (mid - peak) / (total - 1 - peak)
    lo = 0.001 / 1e4
    want = lo + (0.01 - lo) * (1 + math.cos(math.pi * frac)) / 2
    assert lrs[mid] == pytest.approx(want, rel=1e-6)
    assert lrs[-1] == pytest.approx(lo, rel=1e-6)
    # decoupled weight decay
    assert opt.param_groups[0]["weight_decay"] == 0.01


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="lr"):
        OptimConfig(lr=0)
    with pytest.raises(ValueError, match="total_steps"):
        build_optimizer([torch.nn.Parameter(torch.zeros(1))], OptimConfig(), 0)
