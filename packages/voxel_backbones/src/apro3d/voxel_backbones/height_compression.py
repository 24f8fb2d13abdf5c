"""Sparse 3D volume -> dense BEV image by stacking the z slices into channels."""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["HeightCompression"]


class HeightCompression(nn.Module):
    """``(B, C, D, H, W)`` dense volume -> ``(B, C * D, H, W)``; channel index ``c * D + d`` (OpenPCDet's order,
    which the BEV backbone's first conv weights depend on)."""

    def __init__(self, num_bev_features: int) -> None:
        super().__init__()
        self.num_bev_features = num_bev_features

    def forward(self, encoded) -> Tensor:
        dense = encoded.dense()  # (B, C, D, H, W)
        b, c, d, h, w = dense.shape
        if c * d != self.num_bev_features:
            raise ValueError(f"encoded: expected C x D = {self.num_bev_features} BEV channels, got C={c}, D={d} "
                             f"(the z extent of the grid must be 40 voxels for an 8x backbone)")
        return dense.reshape(b, c * d, h, w)
