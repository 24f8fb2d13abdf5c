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
        """``encoded``: a sparse tensor (``features`` (N, C), ``indices`` (N, 4) ``[b, z, y, x]``,
        ``spatial_shape`` (D, H, W), ``batch_size``) -> (B, C * D, H, W)."""
        d, h, w = (int(s) for s in encoded.spatial_shape)
        feats, idx = encoded.features, encoded.indices.long()
        b, c = int(encoded.batch_size), int(feats.shape[1])
        if c * d != self.num_bev_features:
            raise ValueError(f"encoded: expected C x D = {self.num_bev_features} BEV channels, got C={c}, D={d} "
                             f"(the z extent of the grid must be 40 voxels for an 8x backbone)")
        # scatter into (B, H, W, C, D) so that the flattened channel is c * D + d
        dense = feats.new_zeros(b, h, w, c, d)
        dense[idx[:, 0], idx[:, 2], idx[:, 3], :, idx[:, 1]] = feats
        return dense.reshape(b, h, w, c * d).permute(0, 3, 1, 2).contiguous()
