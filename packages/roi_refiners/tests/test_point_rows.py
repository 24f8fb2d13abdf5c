"""Distinct-row computation of the Attention Module against the dense layout and torch's own modules.

Oracles: ``nn.Sequential(Linear, BatchNorm1d, act, Linear)`` for the fused BatchNorm operator (values,
gradients, running statistics), explicitly repeated rows for the multiplicity weights, and the dense
(R, M) pooled layout for the whole encoder.
"""

from __future__ import annotations

from dataclasses import replace
from functools import partial
from types import SimpleNamespace

import pytest
import torch
from torch import nn

from apro3d.roi_refiners import PoolSource, RoiFeatureEncoder
from apro3d.roi_refiners.attention_module import AttentionModule
from apro3d.roi_refiners.point_rows import (
    PointRows,
    bn_act_linear,
    dense_rows,
    narrow_bn_act_linear,
    segment_softmax_sum,
)
from apro3d.roi_refiners.pooling import PooledPoints
from apro3d.roi_refiners.position_encoding import position_mlp_input, position_mlp_terms
from apro3d.roi_refiners.roi_feature_encoder import distinct_rows

from .conftest import small_config


def _reference_mlp(c_in, hidden, c_out, act):
    return nn.Sequential(
        nn.Linear(c_in, hidden, bias=False),
        nn.BatchNorm1d(hidden),
        nn.ReLU() if act == "relu" else nn.GELU(),
        nn.Linear(hidden, c_out, bias=False),
    ).double()


def _randomise(mlp, g):
    bn = mlp[1]
    bn.weight.data.copy_(torch.randn(bn.num_features, generator=g, dtype=torch.float64))
    bn.bias.data.copy_(torch.randn(bn.num_features, generator=g, dtype=torch.float64))
    bn.running_mean.copy_(torch.randn(bn.num_features, generator=g, dtype=torch.float64))
    bn.running_var.copy_(torch.rand(bn.num_features, generator=g, dtype=torch.float64) + 0.5)


@pytest.mark.parametrize("act", ["relu", "gelu"])
@pytest.mark.parametrize("train", [True, False])
def test_bn_act_linear_equals_torch_modules(act, train):
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    ref = _reference_mlp(5, 7, 4, act)
    _randomise(ref, g)
    ours = _reference_mlp(5, 7, 4, act)
    ours.load_state_dict(ref.state_dict())
    ref.train(train)
    ours.train(train)
    x = torch.randn(30, 5, generator=g, dtype=torch.float64, requires_grad=True)
    x2 = x.detach().clone().requires_grad_(True)
    rows = dense_rows(x.detach().view(3, 10, 5), None)
    want = ref(x)
    got = bn_act_linear(x2, ours[0].weight, ours[1], act, ours[3].weight, rows)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    up = torch.randn(30, 4, generator=g, dtype=torch.float64)
    (want * up).sum().backward()
    (got * up).sum().backward()
    torch.testing.assert_close(x2.grad, x.grad, rtol=1e-10, atol=1e-12)
    for (name, a), b in zip(ref.named_parameters(), ours.parameters(), strict=True):
        torch.testing.assert_close(b.grad, a.grad, rtol=1e-10, atol=1e-12, msg=name)
    for a, b in zip(ref.buffers(), ours.buffers(), strict=True):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)
    if train:
        assert int(ours[1].num_batches_tracked) == 1
        with pytest.raises(ValueError, match="more than 1 value"):
            bn_act_linear(x2[:1], ours[0].weight, ours[1], act, ours[3].weight, dense_rows(x[:1, None], None))


def _weighted_rows(g, n_rois, d, d_pos):
    """Random rows with multiplicities, and the same rows repeated explicitly (uniform weight 1)."""
    counts = torch.randint(1, 4, (n_rois, 3), generator=g)  # 3 distinct rows per ROI, 1-3 copies each
    feats = torch.randn(n_rois, 3, d, generator=g, dtype=torch.float64)
    pos = torch.randn(n_rois, 3, d_pos, generator=g, dtype=torch.float64)
    roi = torch.arange(n_rois).repeat_interleave(3)
    rows = PointRows(
        feats.reshape(-1, d),
        pos.reshape(-1, d_pos),
        roi,
        counts.reshape(-1).double(),
        n_rois,
        int(counts.sum()),
        None,
    )
    rep = counts.reshape(-1)
    exp_roi = roi.repeat_interleave(rep)
    expanded = PointRows(
        feats.reshape(-1, d).repeat_interleave(rep, 0),
        pos.reshape(-1, d_pos).repeat_interleave(rep, 0),
        exp_roi,
        None,
        n_rois,
        int(counts.sum()),
        None,
    )
    return rows, expanded, rep


@pytest.mark.parametrize("act", ["relu", "gelu"])
def test_weighted_rows_equal_repeated_rows(act):
    g = torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    rows, expanded, rep = _weighted_rows(g, 4, 6, 3)
    mlp_a = _reference_mlp(6, 8, 6, act)
    _randomise(mlp_a, g)
    mlp_b = _reference_mlp(6, 8, 6, act)
    mlp_b.load_state_dict(mlp_a.state_dict())
    xa = rows.features.clone().requires_grad_(True)
    xb = expanded.features.clone().requires_grad_(True)
    la = bn_act_linear(xa, mlp_a[0].weight, mlp_a[1], act, mlp_a[3].weight, rows)
    lb = bn_act_linear(xb, mlp_b[0].weight, mlp_b[1], act, mlp_b[3].weight, expanded)
    torch.testing.assert_close(la.repeat_interleave(rep, 0), lb, rtol=1e-12, atol=1e-12)
    va = torch.randn(rows.features.shape[0], 2, 3, generator=g, dtype=torch.float64)
    oa = segment_softmax_sum(la[:, :2], va, rows)
    ob = segment_softmax_sum(lb[:, :2], va.repeat_interleave(rep, 0), expanded)
    torch.testing.assert_close(oa, ob, rtol=1e-12, atol=1e-12)
    # against a plain softmax over the explicit rows of each ROI
    for r in range(rows.num_rois):
        sel = expanded.roi == r
        s = torch.softmax(lb[sel, :2], dim=0)
        want = (s.unsqueeze(-1) * va.repeat_interleave(rep, 0)[sel]).sum(0)
        torch.testing.assert_close(ob[r], want, rtol=1e-12, atol=1e-12)
    oa.square().sum().backward()
    ob.square().sum().backward()
    # a distinct row's gradient is the sum over its copies
    summed = torch.zeros_like(xa).index_add_(0, torch.arange(xa.shape[0]).repeat_interleave(rep), xb.grad)
    torch.testing.assert_close(xa.grad, summed, rtol=1e-10, atol=1e-12)
    for a, b in zip(mlp_a.parameters(), mlp_b.parameters(), strict=True):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-10, atol=1e-12)
    for a, b in zip(mlp_a.buffers(), mlp_b.buffers(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_distinct_rows_by_hand():
    # M = 5. ROI 0: 2 distinct points -> slots 0, 1 occur 3 and 2 times; ROI 1 empty -> one row of
    # weight 5; ROI 2: 7 points inside -> all 5 slots once.
    feats = torch.arange(3 * 5 * 2, dtype=torch.float32).view(3, 5, 2)
    pooled = PooledPoints(
        xyz=torch.zeros(3, 5, 3),
        features=feats,
        empty=torch.tensor([False, True, False]),
        count=torch.tensor([2, 0, 7]),
        cyclic=True,
    )
    rows = distinct_rows(pooled, None, None)
    assert rows.roi.tolist() == [0, 0, 1, 2, 2, 2, 2, 2]
    assert rows.weight.tolist() == [3, 2, 5, 1, 1, 1, 1, 1]
    assert rows.num_dense == 15 and rows.uniform is None
    torch.testing.assert_close(rows.features[:3], feats[[0, 0, 1], [0, 1, 0]])
    # without the cyclic promise every slot is a row
    dense = distinct_rows(PooledPoints(pooled.xyz, feats, pooled.empty, pooled.count), None, None)
    assert dense.weight is None and dense.uniform == 5 and dense.features.shape == (15, 2)


SOURCES = (PoolSource("x_conv4", 8, 4), PoolSource("x_conv3", 8, 6), PoolSource("x_conv1", 4, 8))


def _cyclic_pooled(g, r):
    """Pooled points laid out as pool_points lays them out: counts below, at and above M, and 0."""
    out = {}
    for s in SOURCES:
        m = s.num_points
        count = torch.randint(0, m + 3, (r,), generator=g)
        count[0], count[1] = 0, 1
        slot = torch.arange(m).unsqueeze(0) % count.clamp(min=1).unsqueeze(1)
        base_xyz = torch.randn(r, m, 3, generator=g, dtype=torch.float64)
        base_f = torch.randn(r, m, s.channels, generator=g, dtype=torch.float64)
        rows = torch.arange(r).unsqueeze(1)
        keep = (count > 0).double().view(-1, 1, 1)
        out[s.name] = PooledPoints(
            xyz=base_xyz[rows, slot] * keep,
            features=base_f[rows, slot] * keep,
            empty=count == 0,
            count=count,
            cyclic=True,
        )
    return out


@pytest.mark.parametrize(
    "kw",
    [
        dict(attention="vector", position_encoding="center_and_vertices"),
        dict(attention="vector", position_encoding="none"),
        dict(attention="multihead", heads=2, position_encoding="vertices"),
        dict(attention="multihead", heads=2, position_encoding="center", scheme="all_at_once", depth=2),
        dict(attention="vector", position_encoding="vertices", scheme="all_at_once", depth=2),
    ],
)
def test_encoder_on_distinct_rows_equals_the_dense_layout(kw):
    g = torch.Generator().manual_seed(3)
    pooled = _cyclic_pooled(g, 7)
    dense = {k: PooledPoints(p.xyz, p.features, p.empty, p.count) for k, p in pooled.items()}
    sizes = torch.rand(7, 3, generator=g, dtype=torch.float64) * 3 + 0.5
    labels = torch.randint(0, 3, (7,), generator=g)
    cfg = small_config(sources=SOURCES, auxiliary=None, max_drop_path=0.0, **kw)
    torch.manual_seed(0)
    a = RoiFeatureEncoder(cfg).double().train()
    b = RoiFeatureEncoder(cfg).double().train()
    b.load_state_dict(a.state_dict())
    fa = a.encode(pooled, sizes, labels)
    fb = b.encode(dense, sizes, labels)
    torch.testing.assert_close(fa, fb, rtol=1e-10, atol=1e-12)
    up = torch.randn(fa.shape, generator=g, dtype=torch.float64)
    (fa * up).sum().backward()
    (fb * up).sum().backward()
    n_grads = 0
    for (name, pa), pb in zip(a.named_parameters(), b.parameters(), strict=True):
        if pb.grad is None:
            assert pa.grad is None, name
            continue
        n_grads += 1
        torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-9, atol=1e-11, msg=name)
    assert n_grads > 10
    for (name, ba), bb in zip(a.named_buffers(), b.buffers(), strict=True):
        torch.testing.assert_close(ba, bb, rtol=1e-12, atol=1e-12, msg=name)
    a.eval()
    b.eval()
    with torch.no_grad():
        torch.testing.assert_close(
            a.encode(pooled, sizes, labels), b.encode(dense, sizes, labels), rtol=1e-10, atol=1e-12
        )
    # the rows really are fewer than the dense slots
    p = pooled["x_conv1"]
    pos = position_mlp_input(p.xyz, sizes, p.empty, "vertices")
    assert distinct_rows(p, pos, None).features.shape[0] < p.features.shape[0] * p.features.shape[1]


@pytest.mark.parametrize("act", ["relu", "gelu"])
@pytest.mark.parametrize("op", [bn_act_linear, narrow_bn_act_linear, partial(narrow_bn_act_linear, chunk=4)],
                         ids=["bn_act_linear", "narrow", "narrow_chunk4"])
def test_fused_operators_pass_gradcheck(act, op):
    g = torch.Generator().manual_seed(4)
    roi = torch.tensor([0, 0, 1, 1, 1, 2])
    weight = torch.tensor([2.0, 1.0, 1.0, 3.0, 1.0, 4.0], dtype=torch.float64)
    rows = PointRows(torch.zeros(6, 1), None, roi, weight, 3, int(weight.sum()), None)
    mlp = _reference_mlp(3, 5, 2, act).train()
    _randomise(mlp, g)
    x = torch.randn(6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    bn = mlp[1]

    def f(x, w1, gamma, beta, w2):
        # batch statistics, no running ones (gradcheck calls forward many times)
        norm = SimpleNamespace(weight=gamma, bias=beta, eps=bn.eps, training=True, running_mean=None,
                               track_running_stats=False)
        out = op(x, w1, norm, act, w2, rows)
        return segment_softmax_sum(out, out.unsqueeze(-1) * 0.5 + 1.0, rows)

    params = [p.detach().clone().requires_grad_(True) for p in (mlp[0].weight, bn.weight, bn.bias, mlp[3].weight)]
    assert torch.autograd.gradcheck(f, (x, *params), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("mode", ["center", "center_and_vertices", "vertices"])
def test_compact_position_terms_equal_the_full_input(mode):
    g = torch.Generator().manual_seed(5)
    empty = torch.tensor([False, True, False])
    pts = torch.randn(3, 4, 3, generator=g, dtype=torch.float64) * (~empty).double().view(-1, 1, 1)
    sizes = torch.rand(3, 3, generator=g, dtype=torch.float64) + 0.5
    full = position_mlp_input(pts, sizes, empty, mode)
    per_point, tile, per_roi = position_mlp_terms(pts, sizes, empty, mode)
    rebuilt = per_point.repeat(1, 1, tile) + (0.0 if per_roi is None else per_roi.unsqueeze(1))
    torch.testing.assert_close(rebuilt, full, rtol=0, atol=1e-15)
    # and the module gives the same values and gradients from either form, in training
    torch.manual_seed(0)
    a = AttentionModule(8, 16, full.shape[-1], drop_path=0.0).double().train()
    b = AttentionModule(8, 16, full.shape[-1], drop_path=0.0).double().train()
    b.load_state_dict(a.state_dict())
    roi = torch.randn(3, 8, generator=g, dtype=torch.float64)
    feats = torch.randn(3, 4, 8, generator=g, dtype=torch.float64)
    rows = replace(dense_rows(feats, per_point), position_tile=tile, position_roi=per_roi)
    out_a = a(roi, feats, full)
    out_b = b.forward_rows(roi, rows)
    torch.testing.assert_close(out_b, out_a, rtol=1e-10, atol=1e-12)
    out_a.square().sum().backward()
    out_b.square().sum().backward()
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(pb.grad, pa.grad, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("act", ["relu", "gelu"])
@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("chunk", [None, 5, 1])  # one chunk; 5 + 5 + 2 rows; a row at a time
def test_narrow_bn_act_linear_equals_torch_modules_on_repeated_rows(act, weighted, chunk):
    # oracle: nn.Sequential on the dense rows (every distinct row repeated by its multiplicity), in
    # float64: values, gradients of x and of every parameter, running statistics; then eval
    g = torch.Generator().manual_seed(6)
    n_rows, k = 12, 4
    x = (torch.randn(n_rows, k, generator=g, dtype=torch.float64) * 3 + 5).requires_grad_(True)
    rep = torch.randint(1, 4, (n_rows,), generator=g) if weighted else torch.ones(n_rows, dtype=torch.int64)
    roi = torch.arange(n_rows) // 4
    rows = PointRows(torch.zeros(n_rows, 1), None, roi, rep.double() if weighted else None, 3, int(rep.sum()),
                     None)
    ref = _reference_mlp(k, 9, 5, act)
    _randomise(ref, g)
    ours = _reference_mlp(k, 9, 5, act)
    ours.load_state_dict(ref.state_dict())
    xd = x.detach().repeat_interleave(rep, 0).requires_grad_(True)
    want = ref(xd)
    got = narrow_bn_act_linear(x, ours[0].weight, ours[1], act, ours[3].weight, rows, chunk=chunk)
    torch.testing.assert_close(got.repeat_interleave(rep, 0), want, rtol=1e-10, atol=1e-12)
    up = torch.randn(n_rows, 5, generator=g, dtype=torch.float64)
    (want * up.repeat_interleave(rep, 0)).sum().backward()
    (got * up * rep.double().unsqueeze(1)).sum().backward()
    summed = torch.zeros_like(x).index_add_(0, torch.arange(n_rows).repeat_interleave(rep), xd.grad)
    torch.testing.assert_close(x.grad, summed, rtol=1e-9, atol=1e-11)
    for (name, a), b in zip(ref.named_parameters(), ours.parameters(), strict=True):
        torch.testing.assert_close(b.grad, a.grad, rtol=1e-9, atol=1e-11, msg=name)
    for a, b in zip(ref.buffers(), ours.buffers(), strict=True):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)
    ref.eval()
    ours.eval()
    with torch.no_grad():
        torch.testing.assert_close(
            narrow_bn_act_linear(x, ours[0].weight, ours[1], act, ours[3].weight, rows), ref(x), rtol=1e-12,
            atol=1e-12
        )
    with pytest.raises(ValueError, match="more than 1 value"):
        ours.train()
        narrow_bn_act_linear(x[:1], ours[0].weight, ours[1], act, ours[3].weight, dense_rows(x[:1, None], None))
