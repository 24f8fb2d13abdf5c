"""PointNet++ building blocks (torch modules), shared by the PointNet++ backbone
(``apro3d.voxel_backbones.pointnet2_msg``) and PointRCNN's refinement head
(``apro3d.roi_refiners.pointrcnn_head``); they live here because both packages may import
``box_ops`` and neither may import the other.

- ``SharedMLP``: 1x1 ``Conv2d`` (+ ``BatchNorm2d``) + ReLU per layer, indexed as OpenPCDet's
  ``nn.Sequential`` (``0``, ``1``, ``2``, ...), so its state-dict keys carry over;
- ``SetAbstraction``: one PointNet++ set-abstraction level — FPS centres, one ball-query group per
  radius (multi-scale grouping), shared MLP, max over the group — or, with ``npoint=None``, a
  single group of all points (OpenPCDet's ``GroupAll``, absolute xyz);
- ``FeaturePropagation``: inverse-distance interpolation from the 3 nearest coarser points, the
  skip features concatenated, a shared MLP.

The point operators are ``point_ops`` (numba kernels on CPU and CUDA). Importing this module needs
torch; ``import apro3d.box_ops`` does not import it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["SharedMLP", "SetAbstraction", "FeaturePropagation"]


class SharedMLP(nn.Sequential):
    """``(B, channels[0], S, K) -> (B, channels[-1], S, K)``.

    ``norm=True``: per layer ``Conv2d`` without bias, ``BatchNorm2d``, ReLU (indices 0, 1, 2, ...);
    ``norm=False``: ``Conv2d`` with bias and ReLU (indices 0, 1, ...).
    """

    def __init__(self, channels: Sequence[int], norm: bool = True) -> None:
        if len(channels) < 2 or min(channels) < 1:
            raise ValueError(f"channels: expected at least 2 positive widths, got {tuple(channels)}")
        layers: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:], strict=True):
            if norm:
                layers += [nn.Conv2d(c_in, c_out, kernel_size=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU()]
            else:
                layers += [nn.Conv2d(c_in, c_out, kernel_size=1), nn.ReLU()]
        super().__init__(*layers)

    def forward(self, x: Tensor) -> Tensor:
        """The layers as matrix products over channel-last rows: every 1x1 convolution is a
        ``linear`` of the (B*S*K, C) matrix, every BatchNorm2d runs on it viewed (B*S*K, C, 1, 1)
        (the same statistics: one value per sample and channel). Same function, parameters and state
        as the ``nn.Sequential`` of convolutions; on CPU the (C, S, K) layout made each convolution
        and BatchNorm walk memory column-wise (measured ~1.3-1.5x slower a level, forward and
        backward, on PointRCNN's SA shapes on one thread). Returns a (B, C', S, K) view of the
        channel-last result."""
        b, c, s, k = x.shape
        h = x.permute(0, 2, 3, 1).reshape(b * s * k, c)
        for layer in self:
            if isinstance(layer, nn.Conv2d):
                h = nn.functional.linear(h, layer.weight.flatten(1), layer.bias)
            elif isinstance(layer, nn.BatchNorm2d):
                h = layer(h.view(h.shape[0], h.shape[1], 1, 1)).view(h.shape)
            else:
                h = layer(h)
        return h.view(b, s, k, -1).permute(0, 3, 1, 2)


class SetAbstraction(nn.Module):
    """``(xyz (B, N, 3), features (B, C, N) | None) -> (new_xyz (B, S, 3) | None, (B, C', S))``.

    ``npoint`` centres by farthest point sampling; for each scale ``s``, the first ``nsamples[s]``
    points within ``radii[s]`` of a centre (relative xyz first when ``use_xyz``) through
    ``SharedMLP([in + 3, *mlps[s]])`` and a max over the group; the scales are concatenated
    (C' = sum of their last widths). ``npoint=None`` (no radii, no nsamples, one MLP): all N points
    form one group with their absolute xyz, S = 1 and ``new_xyz`` is None.
    """

    def __init__(self, npoint: int | None, radii: Sequence[float], nsamples: Sequence[int],
                 mlps: Sequence[Sequence[int]], in_channels: int, use_xyz: bool = True) -> None:
        super().__init__()
        self.npoint = None if npoint is None else int(npoint)
        self.radii = tuple(float(r) for r in radii)
        self.nsamples = tuple(int(s) for s in nsamples)
        self.use_xyz = use_xyz
        if self.npoint is None and (self.radii or self.nsamples or len(mlps) != 1):
            raise ValueError(f"npoint: None groups all points: expected no radii, no nsamples and one MLP, got "
                             f"{self.radii}, {self.nsamples}, {len(mlps)} MLPs")
        if self.npoint is not None and not (len(self.radii) == len(self.nsamples) == len(mlps) >= 1):
            raise ValueError(f"radii, nsamples, mlps: expected as many of each (>= 1), got {len(self.radii)}, "
                             f"{len(self.nsamples)}, {len(mlps)}")
        c_in = in_channels + (3 if use_xyz else 0)
        if c_in < 1:
            raise ValueError("in_channels: 0 input features need use_xyz=True")
        self.mlps = nn.ModuleList(SharedMLP([c_in, *m]) for m in mlps)
        self.out_channels = sum(m[-1] for m in mlps)

    def _group_all(self, xyz: Tensor, features: Tensor | None) -> tuple[None, Tensor]:
        grouped = [xyz.transpose(1, 2).unsqueeze(2)] if self.use_xyz else []
        if features is not None:
            grouped.append(features.unsqueeze(2))
        return None, self.mlps[0](torch.cat(grouped, dim=1)).max(dim=3).values

    def forward(self, xyz: Tensor, features: Tensor | None) -> tuple[Tensor | None, Tensor]:
        if self.npoint is None:
            return self._group_all(xyz, features)
        from .point_ops import ball_query, farthest_point_sample, group_points

        n = xyz.shape[1]
        if n < self.npoint:
            raise ValueError(f"xyz: expected at least npoint={self.npoint} points per frame, got {n}")
        centre_idx = farthest_point_sample(xyz.detach(), self.npoint)  # (B, S)
        new_xyz = torch.gather(xyz, 1, centre_idx.unsqueeze(-1).expand(-1, -1, 3))
        xyz_t = xyz.transpose(1, 2).contiguous()
        if features is not None:
            features = features.contiguous()
        outs = []
        for radius, nsample, mlp in zip(self.radii, self.nsamples, self.mlps, strict=True):
            idx, _ = ball_query(xyz.detach(), new_xyz.detach(), radius, nsample)  # centres are inputs: count >= 1
            grouped = [group_points(xyz_t, idx) - new_xyz.transpose(1, 2).unsqueeze(-1)] if self.use_xyz else []
            if features is not None:
                grouped.append(group_points(features, idx))
            outs.append(mlp(torch.cat(grouped, dim=1)).max(dim=3).values)  # (B, C', S)
        return new_xyz, outs[0] if len(outs) == 1 else torch.cat(outs, dim=1)


class FeaturePropagation(nn.Module):
    """``(unknown (B, n, 3), known (B, m, 3), unknown_feats (B, C1, n) | None, known_feats (B, C2, m))
    -> (B, channels[-1], n)``: inverse-distance weights of the 3 nearest known points (1 / (d + 1e-8),
    normalised), interpolated features concatenated before the skip features, then the shared MLP."""

    def __init__(self, channels: Sequence[int]) -> None:
        super().__init__()
        self.mlp = SharedMLP(channels)

    def forward(self, unknown: Tensor, known: Tensor, unknown_feats: Tensor | None, known_feats: Tensor) -> Tensor:
        from .point_ops import three_interpolate, three_nn

        dist, idx = three_nn(unknown.detach(), known.detach())
        recip = 1.0 / (dist + 1e-8)
        weight = recip / recip.sum(dim=2, keepdim=True)
        x = three_interpolate(known_feats, idx, weight)
        if unknown_feats is not None:
            x = torch.cat([x, unknown_feats], dim=1)
        return self.mlp(x.unsqueeze(-1)).squeeze(-1)
