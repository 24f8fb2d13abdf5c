"""SECOND's 2D BEV backbone (OpenPCDet's ``BaseBEVBackbone``): strided conv blocks, upsampled and concatenated."""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import torch
from torch import Tensor, nn

from ._sparse_blocks import BN_EPS, BN_MOMENTUM

__all__ = ["BEVBackboneConfig", "BaseBEVBackbone"]


@dataclass(frozen=True)
class BEVBackboneConfig:
    """Per level ``i``: ``layer_nums[i]`` extra 3x3 convs after a 3x3 conv of stride ``layer_strides[i]``
    with ``num_filters[i]`` channels, then a transposed conv of stride ``upsample_strides[i]`` to
    ``num_upsample_filters[i]`` channels. The levels' outputs are concatenated, so every level must
    end at the same resolution: ``upsample_strides[i]`` / (product of ``layer_strides[:i + 1]``) is
    one ratio for all levels, the ``output_scale`` of the map (OpenPCDet's SECOND: strides (1, 2),
    upsampling (1, 2), scale 1; its PointPillars: (2, 2, 2) and (1, 2, 4), scale 1/2)."""

    layer_nums: tuple[int, ...] = (5, 5)
    layer_strides: tuple[int, ...] = (1, 2)
    num_filters: tuple[int, ...] = (128, 256)
    upsample_strides: tuple[int, ...] = (1, 2)
    num_upsample_filters: tuple[int, ...] = (256, 256)

    def __post_init__(self) -> None:
        n = len(self.layer_nums)
        for name in ("layer_strides", "num_filters", "upsample_strides", "num_upsample_filters"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name}: expected {n} entries like layer_nums, got {getattr(self, name)!r}")
        for name in ("layer_strides", "num_filters", "upsample_strides", "num_upsample_filters"):
            if not all(isinstance(x, int) and x >= 1 for x in getattr(self, name)):
                raise ValueError(f"{name}: expected positive ints, got {getattr(self, name)!r}")
        if not all(isinstance(x, int) and x >= 0 for x in self.layer_nums):
            raise ValueError(f"layer_nums: expected non-negative ints, got {self.layer_nums!r}")
        scales = [Fraction(u, s) for s, u in zip(self.cumulative_strides, self.upsample_strides, strict=True)]
        if len(set(scales)) != 1:
            raise ValueError(f"upsample_strides: every level must end at one resolution (upsample stride / "
                             f"cumulative layer stride the same), got cumulative strides "
                             f"{self.cumulative_strides} and upsample strides {self.upsample_strides}")

    @property
    def cumulative_strides(self) -> tuple[int, ...]:
        """The stride of each level's blocks relative to the input map."""
        out, total = [], 1
        for s in self.layer_strides:
            total *= s
            out.append(total)
        return tuple(out)

    @property
    def output_scale(self) -> Fraction:
        """Output map size / input map size (1: the input resolution; 2: twice as fine)."""
        return Fraction(self.upsample_strides[0], self.cumulative_strides[0])


def _bn2d(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=BN_EPS, momentum=BN_MOMENTUM)


class BaseBEVBackbone(nn.Module):
    """``(B, C_in, H, W)`` -> ``(B, sum(num_upsample_filters), H * s, W * s)``, ``s`` the config's
    ``output_scale``."""

    def __init__(self, input_channels: int, config: BEVBackboneConfig) -> None:
        super().__init__()
        self.config = config
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        c_in = input_channels
        for n, stride, f, up, up_f in zip(config.layer_nums, config.layer_strides, config.num_filters,
                                          config.upsample_strides, config.num_upsample_filters, strict=True):
            layers: list[nn.Module] = [nn.ZeroPad2d(1), nn.Conv2d(c_in, f, 3, stride=stride, padding=0, bias=False),
                                       _bn2d(f), nn.ReLU()]
            for _ in range(n):
                layers += [nn.Conv2d(f, f, 3, padding=1, bias=False), _bn2d(f), nn.ReLU()]
            self.blocks.append(nn.Sequential(*layers))
            self.deblocks.append(nn.Sequential(nn.ConvTranspose2d(f, up_f, up, stride=up, bias=False),
                                               _bn2d(up_f), nn.ReLU()))
            c_in = f
        self.input_channels = input_channels
        self.output_channels = sum(config.num_upsample_filters)

    def forward(self, bev: Tensor) -> Tensor:
        if bev.ndim != 4 or bev.shape[1] != self.input_channels:
            raise ValueError(f"bev: expected shape (B, {self.input_channels}, H, W), got {tuple(bev.shape)}")
        stride = self.config.cumulative_strides[-1]
        if bev.shape[2] % stride or bev.shape[3] % stride:
            raise ValueError(f"bev: expected H and W divisible by {stride}, got {tuple(bev.shape[2:])}")
        ups = []
        x = bev
        for block, deblock in zip(self.blocks, self.deblocks, strict=True):
            x = block(x)
            ups.append(deblock(x))
        return torch.cat(ups, dim=1)
