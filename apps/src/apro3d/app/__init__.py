"""apro3d.app — the APRO3D-Net product: composition, training, evaluation, CLI.

The Python entry point: ``from apro3d.app import Detector``, then ``Detector.from_config(path)`` or
``Detector.from_checkpoint(path)`` and ``.predict(points)``. Names are resolved lazily, so
``import apro3d.app`` imports neither torch nor a model.
"""

from __future__ import annotations

from apro3d.box_ops.lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    "Detector": "detector",
    "FrameDetections": "detector",
    "AppConfig": "experiment",
    "load_config": "experiment",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
