"""Vector / multi-head attention against naive loops of their equations; point-order invariance."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from apro3d.roi_refiners.attention import MultiHeadAttention, VectorAttention
from apro3d.roi_refiners.attention_module import AttentionModule, DropPath


def _randomise_bn(module, g):
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g, dtype=torch.float64))
            m.running_var.copy_(torch.rand(m.num_features, generator=g, dtype=torch.float64) + 0.5)
            m.weight.data.copy_(torch.randn(m.num_features, generator=g, dtype=torch.float64))
            m.bias.data.copy_(torch.randn(m.num_features, generator=g, dtype=torch.float64))


def naive_vector_attention(att: VectorAttention, roi, pts, zeta):
    """Eq. 4 written out: loops over ROIs, points and channels, python floats."""
    Wq, Wk, Wv = att.query.weight.tolist(), att.key.weight.tolist(), att.value.weight.tolist()
    l1, bn, _, l2 = att.weight_mlp
    W1, W2 = l1.weight.tolist(), l2.weight.tolist()
    mean, var, gam, bet, eps = (
        bn.running_mean.tolist(),
        bn.running_var.tolist(),
        bn.weight.tolist(),
        bn.bias.tolist(),
        bn.eps,
    )
    R, M, d = pts.shape
    h = len(W1)
    out = np.zeros((R, d))
    for r in range(R):
        q = [sum(Wq[c][i] * float(roi[r, i]) for i in range(d)) for c in range(d)]
        logits = [[0.0] * d for _ in range(M)]
        vals = [[0.0] * d for _ in range(M)]
        for j in range(M):
            k = [sum(Wk[c][i] * float(pts[r, j, i]) for i in range(d)) for c in range(d)]
            v = [sum(Wv[c][i] * float(pts[r, j, i]) for i in range(d)) for c in range(d)]
            a = [q[c] - k[c] + float(zeta[r, j, c]) for c in range(d)]
            hid = []
            for u in range(h):
                z = sum(W1[u][c] * a[c] for c in range(d))
                z = (z - mean[u]) / math.sqrt(var[u] + eps) * gam[u] + bet[u]
                hid.append(max(z, 0.0))
            logits[j] = [sum(W2[c][u] * hid[u] for u in range(h)) for c in range(d)]
            vals[j] = [v[c] + float(zeta[r, j, c]) for c in range(d)]
        for c in range(d):  # softmax over the points, separately for every channel
            mx = max(logits[j][c] for j in range(M))
            e = [math.exp(logits[j][c] - mx) for j in range(M)]
            s = sum(e)
            out[r, c] = sum(e[j] / s * vals[j][c] for j in range(M))
    return out


def naive_multihead(att: MultiHeadAttention, roi, pts, zeta):
    R, M, d = pts.shape
    H = att.heads
    dh = d // H
    q = (roi @ att.query.weight.T).tolist()
    k = (pts @ att.key.weight.T - zeta).tolist()
    v = (pts @ att.value.weight.T + zeta).tolist()
    out = np.zeros((R, d))
    for r in range(R):
        for hh in range(H):
            cs = range(hh * dh, (hh + 1) * dh)
            logits = [sum(q[r][c] * k[r][j][c] for c in cs) / math.sqrt(dh) for j in range(M)]
            mx = max(logits)
            e = [math.exp(x - mx) for x in logits]
            for c in cs:
                out[r, c] = sum(e[j] / sum(e) * v[r][j][c] for j in range(M))
    return out


def test_vector_attention_equals_naive_loop():
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    att = VectorAttention(6, 10).double().eval()
    _randomise_bn(att, g)
    roi = torch.randn(3, 6, generator=g, dtype=torch.float64)
    pts = torch.randn(3, 5, 6, generator=g, dtype=torch.float64)
    zeta = torch.randn(3, 5, 6, generator=g, dtype=torch.float64)
    with torch.no_grad():
        got = att(roi, pts, zeta).numpy()
    np.testing.assert_allclose(got, naive_vector_attention(att, roi, pts, zeta), rtol=1e-10, atol=1e-12)
    # zeta = None means ζ = 0
    with torch.no_grad():
        np.testing.assert_allclose(
            att(roi, pts, None).numpy(),
            naive_vector_attention(att, roi, pts, torch.zeros_like(zeta)),
            rtol=1e-10,
        )


def test_multihead_attention_equals_naive_loop():
    g = torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    att = MultiHeadAttention(8, 4).double()
    roi = torch.randn(2, 8, generator=g, dtype=torch.float64)
    pts = torch.randn(2, 7, 8, generator=g, dtype=torch.float64)
    zeta = torch.randn(2, 7, 8, generator=g, dtype=torch.float64)
    with torch.no_grad():
        np.testing.assert_allclose(
            att(roi, pts, zeta).numpy(), naive_multihead(att, roi, pts, zeta), rtol=1e-10
        )
    with pytest.raises(ValueError, match="heads"):
        MultiHeadAttention(8, 3)


@pytest.mark.parametrize("attention", ["vector", "multihead"])
@pytest.mark.parametrize("train", [False, True])
def test_attention_module_is_invariant_to_point_order(attention, train):
    g = torch.Generator().manual_seed(2)
    torch.manual_seed(2)
    mod = AttentionModule(8, 16, 27, drop_path=0.0, attention=attention, heads=2).double()
    _randomise_bn(mod, g)
    mod.train(train)
    roi = torch.randn(4, 8, generator=g, dtype=torch.float64)
    pts = torch.randn(4, 9, 8, generator=g, dtype=torch.float64)
    pos = torch.randn(4, 9, 27, generator=g, dtype=torch.float64)
    perm = torch.stack([torch.randperm(9, generator=g) for _ in range(4)])
    rows = torch.arange(4).unsqueeze(1)
    a = mod(roi, pts, pos)
    b = mod(roi, pts[rows, perm], pos[rows, perm])
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_position_input_is_required_when_the_module_has_a_position_mlp():
    mod = AttentionModule(8, 16, 3, drop_path=0.0)
    with pytest.raises(ValueError, match="position"):
        mod(torch.randn(2, 8), torch.randn(2, 3, 8), None)


def test_drop_path_statistics_and_eval_identity():
    dp = DropPath(0.3)
    x = torch.ones(20000, 2)
    dp.train()
    torch.manual_seed(0)
    y = dp(x)
    kept = (y[:, 0] > 0).double().mean().item()
    assert abs(kept - 0.7) < 0.02
    assert torch.allclose(y[y > 0], torch.full_like(y[y > 0], 1 / 0.7))
    assert torch.equal(y[:, 0], y[:, 1])  # one decision per ROI
    dp.eval()
    assert torch.equal(dp(x), x)
    with pytest.raises(ValueError, match="drop_path"):
        DropPath(1.0)
