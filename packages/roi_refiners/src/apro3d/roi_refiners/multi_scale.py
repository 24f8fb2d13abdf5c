"""Multi-scale schemes (paper Alg. 1): how Attention Modules visit the pooled sources.

``sequential``   one module per source, visited in the configured order (coarse to fine); the
                 whole sweep is repeated ``repetitions`` times with separate weights.
``all_at_once``  the pooled points of all sources are concatenated; a stack of ``depth`` modules
                 each attends to all of them.
Drop-path rises linearly from 0 to ``max_drop_path`` over all the modules.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from .attention_module import AttentionModule
from .point_rows import PointRows

__all__ = ["SCHEMES", "SequentialScheme", "AllAtOnceScheme", "concat_rows", "drop_path_schedule"]

SCHEMES = ("sequential", "all_at_once")

# pooled source -> its points as rows (features, position MLP input, projection to d_a)
Pooled = dict[str, PointRows]


def drop_path_schedule(n: int, max_drop_path: float) -> list[float]:
    """``n`` probabilities rising linearly from 0 to ``max_drop_path`` (``[max]`` for n = 1)."""
    if n == 1:
        return [float(max_drop_path)]
    return torch.linspace(0.0, max_drop_path, n, dtype=torch.float64).tolist()


class SequentialScheme(nn.Module):
    def __init__(
        self,
        sources: Sequence[str],
        repetitions: int,
        max_drop_path: float,
        make_module: Callable[[float], AttentionModule],
    ):
        super().__init__()
        if repetitions < 1:
            raise ValueError(f"repetitions: expected >= 1, got {repetitions}")
        self.sources = list(sources)
        probs = drop_path_schedule(len(self.sources) * repetitions, max_drop_path)
        n = len(self.sources)
        self.sweeps = nn.ModuleList(
            nn.ModuleList(make_module(probs[i * n + j]) for j in range(n)) for i in range(repetitions)
        )

    def forward(self, roi: Tensor, pooled: Pooled) -> Tensor:
        for sweep in self.sweeps:
            for src, module in zip(self.sources, sweep, strict=True):
                roi = module.forward_rows(roi, pooled[src])
        return roi


class AllAtOnceScheme(nn.Module):
    def __init__(
        self,
        sources: Sequence[str],
        depth: int,
        max_drop_path: float,
        make_module: Callable[[float], AttentionModule],
    ):
        super().__init__()
        if depth < 1:
            raise ValueError(f"depth: expected >= 1, got {depth}")
        self.sources = list(sources)
        self.stack = nn.ModuleList(make_module(p) for p in drop_path_schedule(depth, max_drop_path))

    def forward(self, roi: Tensor, pooled: Pooled) -> Tensor:
        rows = concat_rows([pooled[s] for s in self.sources])
        for module in self.stack:
            roi = module.forward_rows(roi, rows)
        return roi


def concat_rows(parts: Sequence[PointRows]) -> PointRows:
    """The rows of several sources of the same ROIs as one set (projected to d_a first)."""
    feats = [p.features if p.projection is None else p.features @ p.projection.T for p in parts]
    pos, tile = None, parts[0].position_tile
    if parts[0].position is not None:
        if len({p.position_tile for p in parts}) == 1 and all(p.position_roi is None for p in parts):
            pos = torch.cat([p.position for p in parts])
        else:  # per-ROI terms differ between sources (emptiness is per source): spell the input out
            pos, tile = torch.cat([_full_position(p) for p in parts]), 1
    weights = None
    if any(p.weight is not None for p in parts):
        weights = torch.cat(
            [p.weight if p.weight is not None else p.features.new_ones(p.features.shape[0]) for p in parts]
        )
    return PointRows(
        features=torch.cat(feats),
        position=pos,
        roi=torch.cat([p.roi for p in parts]),
        weight=weights,
        num_rois=parts[0].num_rois,
        num_dense=sum(p.num_dense for p in parts),
        uniform=None,
        position_tile=tile,
    )


def _full_position(rows: PointRows) -> Tensor:
    pos = rows.position.repeat(1, rows.position_tile)
    return pos if rows.position_roi is None else pos + rows.position_roi.index_select(0, rows.roi)
