"""Training-time augmentation: GT database and sampling, global flip / rotation / scaling,
the point shuffle before voxelisation.

Every augmentation is a callable ``(frame, rng) -> frame``; chain them with :class:`Compose` and
hand the result to ``TorchFrameDataset(..., augmentation=...)``. Names resolve lazily.
"""

from __future__ import annotations

from apro3d.box_ops.lazy import lazy_exports

_EXPORTS = {
    "GTDatabase": "gt_database",
    "build_gt_database": "gt_database",
    "GTSampler": "gt_sampling",
    "RandomFlipX": "transforms",
    "RandomRotation": "transforms",
    "RandomScaling": "transforms",
    "ShufflePoints": "transforms",
    "Compose": "transforms",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
