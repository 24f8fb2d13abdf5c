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


def _keys_values(key: nn.Linear, value: nn.Linear, rows: PointRows) -> tuple[Tensor, Tensor]:
    """ψ(f) and α(f) of every row, (U, d) each; with ``rows.projection`` P the products ψP and αP
    (d x C) are applied to the raw features, which is cheaper than projecting them first when C < d."""
    w = torch.cat([key.weight, value.weight])
    if rows.projection is not None:
        w = w @ rows.projection
    kv = rows.features @ w.T
    d = key.weight.shape[0]
    return kv[:, :d], kv[:, d:]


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
        k, v = _keys_values(self.key, self.value, rows)
        rel = self.query(roi).index_select(0, rows.roi) - k
        if zeta is not None:
            rel = rel + zeta
            v = v + zeta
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
        k, v = _keys_values(self.key, self.value, rows)
        if zeta is not None:
            k = k - zeta
            v = v + zeta
        u = k.shape[0]
        q = self.query(roi).index_select(0, rows.roi)
        logits = (q * k).view(u, h, dh).sum(-1) / math.sqrt(dh)  # (U, H)
        return segment_softmax_sum(logits, v.view(u, h, dh), rows).reshape(r, d)
