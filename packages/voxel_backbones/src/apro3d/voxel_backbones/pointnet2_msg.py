"""PointNet++ with multi-scale grouping (OpenPCDet's ``PointNet2MSG``), the backbone of PointRCNN.

Four set-abstraction (SA) levels each pick ``npoints[k]`` centres by farthest point sampling, group
the neighbours of every centre within each of its radii (ball query, ``nsamples[k][s]`` points),
run a shared MLP (1x1 Conv2d + BatchNorm + ReLU) on ``[relative xyz, features]`` and max-pool over
the neighbours; the scales' outputs are concatenated. Four feature-propagation (FP) levels then
carry the features back to every input point by inverse-distance interpolation from the three
nearest points of the coarser level, concatenated with the finer level's own features (the skip),
through another shared MLP. The output has ``fp_mlps[0][-1]`` (128) channels per input point.

The SA and FP levels are the shared modules of ``apro3d.box_ops.pointnet`` (PointRCNN's refinement
head builds on them too); their point operators (FPS, ball query, grouping, three-NN,
interpolation) are ``apro3d.box_ops.point_ops`` (numba kernels on CPU and CUDA). Submodule names and layer indices are
OpenPCDet's (``SA_modules.{k}.mlps.{s}.{i}``, ``FP_modules.{k}.mlp.{i}``), so its state-dict keys and
shapes load unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from apro3d.box_ops.pointnet import FeaturePropagation, SetAbstraction, SharedMLP

__all__ = ["PointNet2MSGConfig", "PointNet2MSG", "SetAbstractionMSG", "FeaturePropagation", "shared_mlp"]


@dataclass(frozen=True)
class PointNet2MSGConfig:
    """Defaults: OpenPCDet ``pointrcnn.yaml`` BACKBONE_3D (3,007,632 parameters with 1 extra point
    feature)."""

    npoints: tuple[int, ...] = (4096, 1024, 256, 64)
    radii: tuple[tuple[float, ...], ...] = ((0.1, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0))
    nsamples: tuple[tuple[int, ...], ...] = ((16, 32), (16, 32), (16, 32), (16, 32))
    mlps: tuple[tuple[tuple[int, ...], ...], ...] = (
        ((16, 16, 32), (32, 32, 64)),
        ((64, 64, 128), (64, 96, 128)),
        ((128, 196, 256), (128, 196, 256)),
        ((256, 256, 512), (256, 384, 512)),
    )
    fp_mlps: tuple[tuple[int, ...], ...] = ((128, 128), (256, 256), (512, 512), (512, 512))
    #: concatenate the neighbours' relative xyz to their features before each SA MLP (as the original)
    use_xyz: bool = True

    def __post_init__(self) -> None:
        n = len(self.npoints)
        if n < 1:
            raise ValueError("npoints: expected at least one SA level, got none")
        for name in ("radii", "nsamples", "mlps", "fp_mlps"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name}: expected {n} entries like npoints, got {len(getattr(self, name))}")
        if any(not isinstance(p, int) or p < 1 for p in self.npoints):
            raise ValueError(f"npoints: expected positive ints, got {self.npoints}")
        if any(a < b for a, b in zip(self.npoints, self.npoints[1:], strict=False)):
            raise ValueError(f"npoints: expected a non-increasing sequence, got {self.npoints}")
        if self.npoints[-1] < 3:
            raise ValueError(f"npoints: the coarsest level needs >= 3 points for three-NN "
                             f"interpolation, got {self.npoints[-1]}")
        for k in range(n):
            r, s, m = self.radii[k], self.nsamples[k], self.mlps[k]
            if not (len(r) == len(s) == len(m) >= 1):
                raise ValueError(f"level {k}: expected as many radii, nsamples and mlps (>= 1), got "
                                 f"{len(r)}, {len(s)}, {len(m)}")
            if any(v <= 0 for v in r) or any(not isinstance(v, int) or v < 1 for v in s):
                raise ValueError(f"level {k}: expected positive radii and nsamples, got {r}, {s}")
            if any(len(x) < 1 or min(x) < 1 for x in m):
                raise ValueError(f"mlps[{k}]: expected non-empty lists of positive widths, got {m}")
        if any(len(x) < 1 or min(x) < 1 for x in self.fp_mlps):
            raise ValueError(f"fp_mlps: expected non-empty lists of positive widths, got {self.fp_mlps}")

    def sa_out_channels(self, k: int) -> int:
        return sum(m[-1] for m in self.mlps[k])

    @property
    def out_channels(self) -> int:
        return self.fp_mlps[0][-1]


#: the shared PointNet++ modules (``apro3d.box_ops.pointnet``), by the names this module always had
shared_mlp = SharedMLP
SetAbstractionMSG = SetAbstraction


class PointNet2MSG(nn.Module):
    """``forward(xyz (B, N, 3), features (B, C, N) | None) -> (B, out_channels, N)`` per-point features.

    ``in_channels`` is the number of point features besides x, y, z (1 for KITTI's intensity).
    ``levels(xyz, features)`` returns every level's xyz and features (for inspection and timing).
    """

    def __init__(self, in_channels: int, config: PointNet2MSGConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or PointNet2MSGConfig()
        if not isinstance(in_channels, int) or in_channels < 0:
            raise ValueError(f"in_channels: expected an int >= 0, got {in_channels!r}")
        self.in_channels = in_channels
        self.SA_modules = nn.ModuleList()
        skip = [in_channels]
        c = in_channels
        for k in range(len(cfg.npoints)):
            sa = SetAbstractionMSG(cfg.npoints[k], cfg.radii[k], cfg.nsamples[k], cfg.mlps[k], c, cfg.use_xyz)
            self.SA_modules.append(sa)
            c = sa.out_channels
            skip.append(c)
        self.FP_modules = nn.ModuleList()
        n = len(cfg.fp_mlps)
        for k in range(n):
            coarse = cfg.fp_mlps[k + 1][-1] if k + 1 < n else skip[-1]
            self.FP_modules.append(FeaturePropagation([coarse + skip[k], *cfg.fp_mlps[k]]))
        self.out_channels = cfg.out_channels

    def levels(self, xyz: Tensor, features: Tensor | None) -> tuple[list[Tensor], list[Tensor | None]]:
        if xyz.ndim != 3 or xyz.shape[2] != 3 or not xyz.is_floating_point():
            raise ValueError(f"xyz: expected a float (B, N, 3) tensor, got shape {tuple(xyz.shape)} {xyz.dtype}")
        c = 0 if features is None else features.shape[1]
        if c != self.in_channels or (features is not None and features.shape[2] != xyz.shape[1]):
            got = None if features is None else tuple(features.shape)
            raise ValueError(f"features: expected (B, {self.in_channels}, {xyz.shape[1]}) "
                             f"{'or None ' if self.in_channels == 0 else ''}got {got}")
        l_xyz: list[Tensor] = [xyz]
        l_feat: list[Tensor | None] = [features]
        for sa in self.SA_modules:
            nx, nf = sa(l_xyz[-1], l_feat[-1])
            l_xyz.append(nx)
            l_feat.append(nf)
        for i in range(len(self.FP_modules) - 1, -1, -1):
            l_feat[i] = self.FP_modules[i](l_xyz[i], l_xyz[i + 1], l_feat[i], l_feat[i + 1])
        return l_xyz, l_feat

    def forward(self, xyz: Tensor, features: Tensor | None) -> Tensor:
        return self.levels(xyz, features)[1][0]
