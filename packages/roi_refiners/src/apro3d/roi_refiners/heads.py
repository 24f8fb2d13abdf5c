"""The refinement heads: shared FC -> classification FC -> 1 logit, regression FC -> 7 residuals.

Each FC block is Linear (no bias) + BatchNorm + ReLU (the official 1x1 Conv1d, written as Linear).
Dropout, as the official heads place it: after every shared block but the last, and after the first
block of each branch.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

__all__ = ["FCBlock", "FCStack", "RefinementHeads"]


class FCBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, dropout: float):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=False)
        self.norm = nn.BatchNorm1d(c_out)
        self.act = nn.ReLU(inplace=True)
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.act(self.norm(self.linear(x))))


class FCStack(nn.Module):
    """``len(widths)`` FC blocks; ``dropout_after[i]`` says whether block i is followed by dropout;
    an optional final biased Linear to ``out_channels``."""

    def __init__(
        self,
        c_in: int,
        widths: Sequence[int],
        dropout: float,
        dropout_after: Sequence[bool],
        out_channels: int | None = None,
    ):
        super().__init__()
        blocks = []
        for w, drop in zip(widths, dropout_after, strict=True):
            blocks.append(FCBlock(c_in, w, dropout if drop else 0.0))
            c_in = w
        self.blocks = nn.Sequential(*blocks)
        self.out_channels = c_in if out_channels is None else out_channels
        self.out = nn.Linear(c_in, out_channels) if out_channels is not None else None

    def forward(self, x: Tensor) -> Tensor:
        x = self.blocks(x)
        return x if self.out is None else self.out(x)


class RefinementHeads(nn.Module):
    def __init__(
        self,
        in_dim: int,
        shared: Sequence[int],
        cls: Sequence[int],
        reg: Sequence[int],
        dropout: float,
        code_size: int = 7,
    ):
        super().__init__()
        n = len(shared)
        self.shared = FCStack(in_dim, shared, dropout, [i != n - 1 for i in range(n)])
        c = self.shared.out_channels
        self.cls = FCStack(c, cls, dropout, [i == 0 for i in range(len(cls))], out_channels=1)
        self.reg = FCStack(c, reg, dropout, [i == 0 for i in range(len(reg))], out_channels=code_size)

    def forward(self, roi_features: Tensor) -> tuple[Tensor, Tensor]:
        """roi_features: (R, d). Returns cls logits (R,) and residuals (R, code_size)."""
        x = self.shared(roi_features)
        return self.cls(x).squeeze(-1), self.reg(x)
