"""Per-class anchor boxes on the BEV feature map (OpenPCDet's ``AnchorGenerator`` layout)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["AnchorClassConfig", "AnchorGenerator"]


@dataclass(frozen=True)
class AnchorClassConfig:
    """Anchors and matching thresholds of one class.

    ``sizes``: ``(dx, dy, dz)`` triples in metres; ``rotations``: headings in radians;
    ``bottom_height``: z of the anchors' bottom face (the box centre is ``bottom + dz / 2``);
    an anchor is positive for a ground-truth box of this class at BEV IoU >= ``matched_threshold``
    and negative below ``unmatched_threshold`` (in between: ignored).
    """

    name: str
    sizes: tuple[tuple[float, float, float], ...]
    rotations: tuple[float, ...] = (0.0, math.pi / 2)
    bottom_height: float = 0.0
    matched_threshold: float = 0.6
    unmatched_threshold: float = 0.45

    def __post_init__(self) -> None:
        if not self.sizes or not all(len(s) == 3 and all(float(v) > 0 for v in s) for s in self.sizes):
            raise ValueError(f"anchor class {self.name!r} sizes: expected one or more positive (dx, dy, dz) "
                             f"triples, got {self.sizes!r}")
        if not self.rotations:
            raise ValueError(f"anchor class {self.name!r} rotations: expected at least one angle, got ()")
        if not (0.0 <= self.unmatched_threshold <= self.matched_threshold <= 1.0):
            raise ValueError(f"anchor class {self.name!r}: expected 0 <= unmatched_threshold <= "
                             f"matched_threshold <= 1, got {self.unmatched_threshold} / {self.matched_threshold}")

    @property
    def anchors_per_location(self) -> int:
        return len(self.sizes) * len(self.rotations)


class AnchorGenerator:
    """Anchors ``(H, W, A, 7)`` for a BEV map of ``H x W`` cells over ``point_cloud_range``.

    Centres span the range corner to corner: ``x_i = x_min + i * (x_max - x_min) / (W - 1)``
    (OpenPCDet's ``align_center: False``, which its checkpoints were trained with). Per location the
    ``A`` anchors are ordered class by class, then size, then rotation: the order of the head's
    output channels.
    """

    def __init__(self, point_cloud_range, classes: tuple[AnchorClassConfig, ...]) -> None:
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range)
        self.classes = tuple(classes)

    @property
    def anchors_per_location(self) -> int:
        return sum(c.anchors_per_location for c in self.classes)

    def class_of_anchor(self, device=None) -> Tensor:
        """(A,) int64: the 0-based class of each anchor slot at a location."""
        ids = [torch.full((c.anchors_per_location,), i, dtype=torch.int64) for i, c in enumerate(self.classes)]
        return torch.cat(ids).to(device)

    def generate(self, height: int, width: int, device=None, dtype=torch.float32) -> Tensor:
        if height < 2 or width < 2:
            raise ValueError(f"feature map: expected at least 2 x 2 cells, got {height} x {width}")
        r = self.point_cloud_range
        xs = r[0] + torch.arange(width, dtype=torch.float64) * ((r[3] - r[0]) / (width - 1))
        ys = r[1] + torch.arange(height, dtype=torch.float64) * ((r[4] - r[1]) / (height - 1))
        per_class = []
        for c in self.classes:
            sizes = torch.tensor(c.sizes, dtype=torch.float64)  # (S, 3)
            rots = torch.tensor(c.rotations, dtype=torch.float64)  # (R,)
            s, n_rot = sizes.shape[0], rots.shape[0]
            a = torch.zeros(height, width, s, n_rot, 7, dtype=torch.float64)
            a[..., 0] = xs.view(1, width, 1, 1)
            a[..., 1] = ys.view(height, 1, 1, 1)
            a[..., 3:6] = sizes.view(1, 1, s, 1, 3)
            a[..., 2] = c.bottom_height + a[..., 5] / 2
            a[..., 6] = rots.view(1, 1, 1, n_rot)
            per_class.append(a.reshape(height, width, s * n_rot, 7))
        return torch.cat(per_class, dim=2).to(device=device, dtype=dtype)
