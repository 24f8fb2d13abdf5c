"""Training-time augmentation: GT database and sampling, global flip / rotation / scaling.

Every augmentation is a callable ``(frame, rng) -> frame``; chain them with :class:`Compose` and
hand the result to ``TorchFrameDataset(..., augmentation=...)``. Names resolve lazily.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "GTDatabase": "gt_database",
    "build_gt_database": "gt_database",
    "GTSampler": "gt_sampling",
    "RandomFlipX": "transforms",
    "RandomRotation": "transforms",
    "RandomScaling": "transforms",
    "Compose": "transforms",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
