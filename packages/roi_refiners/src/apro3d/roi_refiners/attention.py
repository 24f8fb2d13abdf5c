"""The two attention operators of the Attention Module: ``vector`` (paper Eq. 4) and ``multihead``.

Both update one query per ROI (its current feature ``r``) from the ROI's pooled points ``f`` and
their position encodings ζ, with the same three projections φ (query), ψ (key), α (value).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["VectorAttention", "MultiHeadAttention", "ATTENTION_TYPES"]

ATTENTION_TYPES = ("vector", "multihead")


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
        q = self.query(roi)
        k = self.key(points)
        v = self.value(points)
        rel = q.unsqueeze(1) - k
        if zeta is not None:
            rel = rel + zeta
            v = v + zeta
        r, m, d = rel.shape
        logits = self.weight_mlp(rel.reshape(r * m, d)).reshape(r, m, d)
        return (torch.softmax(logits, dim=1) * v).sum(dim=1)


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
        r, m, d = points.shape
        h, dh = self.heads, d // self.heads
        q = self.query(roi).view(r, 1, h, dh)
        k = self.key(points)
        v = self.value(points)
        if zeta is not None:
            k = k - zeta
            v = v + zeta
        k = k.view(r, m, h, dh)
        v = v.view(r, m, h, dh)
        logits = (q * k).sum(-1) / math.sqrt(dh)  # (R, M, H)
        w = torch.softmax(logits, dim=1).unsqueeze(-1)
        return (w * v).sum(dim=1).reshape(r, d)
