"""Box residuals in the ROI's canonical frame (the regression targets of the refinement heads).

A ground-truth box is moved into its ROI's canonical frame (centre at the origin, rotated by the
ROI's −heading); its relative heading is flipped by π when it points backwards, into (−π/2, π/2),
since a box and its reverse have the same extent; then it is encoded by ``box_ops.ResidualCoder``
against the anchor ``(0, 0, 0, dx, dy, dz, 0)`` of the ROI's size. Decoding inverts this.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from apro3d.box_ops import ResidualCoder, rotate_points_z

__all__ = ["canonical_boxes", "encode_residuals", "decode_residuals"]

_CODER = ResidualCoder(box_size=7)


def canonical_boxes(gt: Tensor, rois: Tensor) -> Tensor:
    """gt, rois: (N, 7). The gt boxes in their ROI's frame, heading flipped into [−π/2, π/2]."""
    centre = rotate_points_z((gt[:, None, 0:3] - rois[:, None, 0:3]), -rois[:, 6])[:, 0]
    heading = torch.remainder(gt[:, 6] - rois[:, 6], 2 * math.pi)
    backwards = (heading > math.pi / 2) & (heading < 1.5 * math.pi)
    heading = torch.where(backwards, torch.remainder(heading + math.pi, 2 * math.pi), heading)
    heading = torch.where(heading > math.pi, heading - 2 * math.pi, heading)
    heading = heading.clamp(-math.pi / 2, math.pi / 2)
    return torch.cat([centre, gt[:, 3:6], heading[:, None]], dim=1)


def _anchors(rois: Tensor, keep_heading: bool) -> Tensor:
    zeros = torch.zeros_like(rois[..., 0:3])
    heading = rois[..., 6:7] if keep_heading else torch.zeros_like(rois[..., 6:7])
    return torch.cat([zeros, rois[..., 3:6], heading], dim=-1)


def encode_residuals(gt: Tensor, rois: Tensor) -> Tensor:
    """Regression targets (N, 7) of gt boxes (N, 7) against their ROIs (N, 7)."""
    return _CODER.encode(canonical_boxes(gt, rois), _anchors(rois, keep_heading=False))


def decode_residuals(residuals: Tensor, rois: Tensor) -> Tensor:
    """Refined LiDAR boxes (..., 7) from residuals (..., 7) and their ROIs (..., 7).

    Sizes are ``exp(t) * roi size``; heading = ROI heading + residual (no flip back: the target was
    flipped towards the ROI's heading); centre rotated back by the ROI heading and translated.
    """
    shape = residuals.shape
    res = residuals.reshape(-1, 7)
    r = rois[..., :7].reshape(-1, 7)
    if res.shape[0] == 0:
        return residuals.new_zeros(shape)
    local = _CODER.decode(res, _anchors(r, keep_heading=True))
    centre = rotate_points_z(local[:, None, 0:3], r[:, 6])[:, 0] + r[:, 0:3]
    return torch.cat([centre, local[:, 3:7]], dim=1).reshape(shape)
