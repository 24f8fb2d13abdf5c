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


def _adamw_by_hand(p0, grads, lrs, beta1s, beta2, wd, eps=1e-8):
    """AdamW written out in float64 (Loshchilov & Hutter, decoupled decay; torch's bias correction)."""
    p = p0.double().clone()
    m = torch.zeros_like(p)
    v = torch.zeros_like(p)
    for t, (g, lr, b1) in enumerate(zip(grads, lrs, beta1s, strict=True), start=1):
        g = g.double()
        p = p * (1 - lr * wd)
        m = b1 * m + (1 - b1) * g
        v = beta2 * v + (1 - beta2) * g * g
        m_hat = m / (1 - b1**t)
        v_hat = v / (1 - beta2**t)
        p = p - lr * m_hat / (v_hat.sqrt() + eps)
    return p


def test_the_step_is_fused_on_cpu_and_equals_adamw_by_hand():
    """build_optimizer takes torch's fused AdamW for CPU parameters; 30 steps under the one-cycle
    schedule (betas moving every step) land where AdamW written out by hand does."""
    cfg = OptimConfig(lr=0.05, weight_decay=0.1)
    gen = torch.Generator().manual_seed(0)
    p0 = torch.randn(2, 7, generator=gen)
    grads = [torch.randn(2, 7, generator=gen) for _ in range(30)]
    p = torch.nn.Parameter(p0.clone())
    opt, sched = build_optimizer([p], cfg, 30)
    assert opt.defaults["fused"] is True
    lrs, beta1s = [], []
    for g in grads:
        lrs.append(opt.param_groups[0]["lr"])
        beta1s.append(opt.param_groups[0]["betas"][0])
        p.grad = g.clone()
        opt.step()
        sched.step()
    want = _adamw_by_hand(p0, grads, lrs, beta1s, 0.99, cfg.weight_decay)
    torch.testing.assert_close(p.detach().double(), want, rtol=1e-5, atol=1e-6)
    # param-group dicts too, and a parameter fused AdamW cannot take falls back to the loop
    opt2, _ = build_optimizer([{"params": [torch.nn.Parameter(torch.zeros(2))]}], cfg, 5)
    assert opt2.defaults["fused"] is True
    opt3, _ = build_optimizer([torch.nn.Parameter(torch.zeros(2, device="meta"))], cfg, 5)
    assert not opt3.defaults["fused"]
