"""The Attention Module (the official code's ``MetaFormer``).

pre-BatchNorm -> attention -> residual (drop-path) -> BatchNorm -> MLP (GELU) -> residual (drop-path).
Only the ROI feature is normalised; the pooled point features enter the attention as they are.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .attention import ATTENTION_TYPES, MultiHeadAttention, VectorAttention
from .point_rows import PointRows, dense_rows, position_mlp

__all__ = ["AttentionModule", "DropPath"]


class DropPath(nn.Module):
    """Stochastic depth per ROI: in training, zero a residual branch with probability ``p`` and
    scale the kept ones by ``1 / (1 - p)``; identity in eval."""

    def __init__(self, p: float):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"drop_path: expected a probability in [0, 1), got {p}")
        self.p = float(p)

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = torch.rand((x.shape[0],) + (1,) * (x.ndim - 1), dtype=x.dtype, device=x.device)
        return x * (mask < keep).to(x.dtype) / keep

    def extra_repr(self) -> str:
        return f"p={self.p}"


class AttentionModule(nn.Module):
    """Update ROI features from one set of pooled points.

    dim: attention width d_a; hidden: MLP width; position_dim: width of the position MLP's input
    (0: no position encoding); attention: ``vector`` or ``multihead``.
    """

    def __init__(
        self,
        dim: int,
        hidden: int,
        position_dim: int,
        drop_path: float,
        attention: str = "vector",
        heads: int = 4,
    ):
        super().__init__()
        if attention not in ATTENTION_TYPES:
            raise ValueError(f"attention: expected one of {ATTENTION_TYPES}, got {attention!r}")
        self.norm_attention = nn.BatchNorm1d(dim)
        self.attention = (
            VectorAttention(dim, hidden) if attention == "vector" else MultiHeadAttention(dim, heads)
        )
        self.norm_mlp = nn.BatchNorm1d(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.position_mlp = None
        if position_dim > 0:
            self.position_mlp = nn.Sequential(
                nn.Linear(position_dim, hidden, bias=False),
                nn.BatchNorm1d(hidden),
                nn.GELU(),
                nn.Linear(hidden, dim, bias=False),
            )
        self.drop_path = DropPath(drop_path)

    def forward(self, roi: Tensor, points: Tensor, position: Tensor | None) -> Tensor:
        """roi: (R, d); points: (R, M, d); position: (R, M, D) or None. Returns (R, d)."""
        return self.forward_rows(roi, dense_rows(points, position))

    def forward_rows(self, roi: Tensor, rows: PointRows) -> Tensor:
        """roi: (R, d); rows: the pooled points (see ``point_rows``). Returns (R, d)."""
        zeta = None
        if self.position_mlp is not None:
            if rows.position is None:
                raise ValueError("position: this module has a position MLP and needs its input, got None")
            zeta = position_mlp(self.position_mlp, rows)
        roi = roi + self.drop_path(self.attention.forward_rows(self.norm_attention(roi), rows, zeta))
        return roi + self.drop_path(self.mlp(self.norm_mlp(roi)))
