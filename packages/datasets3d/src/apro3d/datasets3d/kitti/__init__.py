"""KITTI 3D object detection: reader, result writer and the official metric.

Names are resolved lazily so that importing the package stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "KittiDataset": "dataset",
    "Calibration": "calibration",
    "CalibrationError": "calibration",
    "kitti_difficulty": "dataset",
    "read_velodyne": "dataset",
    "evaluate": "metric",
    "evaluate_labels": "metric",
    "write_results": "writer",
    "KittiLabels": "labels",
    "read_label_file": "labels",
    "read_result_file": "labels",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
