"""The two attention operators of the Attention Module: ``vector`` (paper Eq. 4) and ``multihead``.

Both update one query per ROI (its current feature ``r``) from the ROI's pooled points ``f`` and
their position encodings ζ, with the same three projections φ (query), ψ (key), α (value).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .point_rows import PointRows, bn_act_linear, dense_rows, segment_softmax_sum

__all__ = ["VectorAttention", "MultiHeadAttention", "ATTENTION_TYPES"]

ATTENTION_TYPES = ("vector", "multihead")


def _effective(weight: Tensor, rows: PointRows) -> Tensor:
    """A projection of the rows' features: with ``rows.projection`` P the product ``weight @ P`` (d x C),
    applied to the raw features, which is cheaper than projecting them to d first when C < d."""
    return weight if rows.projection is None else weight @ rows.projection


def _add_per_roi_(t: Tensor, per_roi: Tensor, rows: PointRows) -> Tensor:
    """``t[u] += per_roi[rows.roi[u]]`` in place; t: (U, E), per_roi: (R, E)."""
    if rows.uniform is not None:
        t.view(rows.num_rois, rows.uniform, -1).add_(per_roi.unsqueeze(1))
        return t
    return t.add_(per_roi.index_select(0, rows.roi))


class VectorAttention(nn.Module):
    """``Σ_j softmax_j(γ(φ(r) - ψ(f_j) + ζ_j)) ⊙ (α(f_j) + ζ_j)``, softmax per channel over points.

    γ is a 1x1 MLP ``d -> hidden -> d`` with BatchNorm and ReLU (as the official implementation).
    """

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.query = nn.Linear(dim, dim, bias=False)  # φ
        self.key = nn.Linear(dim, dim, bias=False)  # ψ
        self.value = nn.Linear(dim, dim, bias=False)  # α
        self.weight_mlp = nn.Sequential(  # γ
            nn.Linear(dim, hidden, bias=False),
            nn.BatchNorm1d(hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, dim, bias=False),
        )

    def forward(self, roi: Tensor, points: Tensor, zeta: Tensor | None) -> Tensor:
        """roi: (R, d); points: (R, M, d); zeta: (R, M, d) or None. Returns (R, d)."""
        r, m, d = points.shape
        z = None if zeta is None else zeta.reshape(r * m, d)
        return self.forward_rows(roi, dense_rows(points, None), z)

    def forward_rows(self, roi: Tensor, rows: PointRows, zeta: Tensor | None) -> Tensor:
        """roi: (R, d); rows: the points; zeta: (U, d) per row or None. Returns (R, d)."""
        x = rows.features
        wk, wv = _effective(self.key.weight, rows), _effective(self.value.weight, rows)
        q = self.query(roi)
        if zeta is None:
            rel = _add_per_roi_(x @ -wk.T, q, rows)
            v = x @ wv.T
        else:  # the sums with ζ ride on the matmuls
            rel = _add_per_roi_(torch.addmm(zeta, x, wk.T, alpha=-1.0), q, rows)
            v = torch.addmm(zeta, x, wv.T)
        l1, bn, _, l2 = self.weight_mlp
        logits = bn_act_linear(rel, l1.weight, bn, "relu", l2.weight, rows)
        return segment_softmax_sum(logits, v.unsqueeze(-1), rows).squeeze(-1)


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention with ``heads`` heads, for the ablation.

    Per head h: ``Σ_j softmax_j(q_h · (k_hj - ζ_hj) / sqrt(d_h)) (v_hj + ζ_hj)``; the heads are
    concatenated (no output projection, so the projections are the same as ``vector``'s).
    ζ enters the keys with the sign it has in Eq. 4 (``φ(r) - (ψ(f) - ζ)``).
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if heads < 1 or dim % heads:
            raise ValueError(f"heads: expected a positive divisor of the attention dim {dim}, got {heads}")
        self.heads = heads
        self.query = nn.Linear(dim, dim, bias=False)
        self.key = nn.Linear(dim, dim, bias=False)
        self.value = nn.Linear(dim, dim, bias=False)

    def forward(self, roi: Tensor, points: Tensor, zeta: Tensor | None) -> Tensor:
        """roi: (R, d); points: (R, M, d); zeta: (R, M, d) or None. Returns (R, d)."""
        r, m, d = points.shape
        z = None if zeta is None else zeta.reshape(r * m, d)
        return self.forward_rows(roi, dense_rows(points, None), z)

    def forward_rows(self, roi: Tensor, rows: PointRows, zeta: Tensor | None) -> Tensor:
        """roi: (R, d); rows: the points; zeta: (U, d) per row or None. Returns (R, d)."""
        r, d = roi.shape
        h, dh = self.heads, d // self.heads
        x = rows.features
        wk, wv = _effective(self.key.weight, rows), _effective(self.value.weight, rows)
        if zeta is None:
            k, v = x @ wk.T, x @ wv.T
        else:
            k = torch.addmm(zeta, x, wk.T, beta=-1.0)  # ψ(f) - ζ
            v = torch.addmm(zeta, x, wv.T)
        u = k.shape[0]
        q = self.query(roi) / math.sqrt(dh)
        if rows.uniform is not None:
            m = rows.uniform
            logits = (k.view(r, m, h, dh) * q.view(r, 1, h, dh)).sum(-1).view(u, h)
        else:
            logits = (k * q.index_select(0, rows.roi)).view(u, h, dh).sum(-1)  # (U, H)
        return segment_softmax_sum(logits, v.view(u, h, dh), rows).reshape(r, d)
