"""KITTI 3D object detection: reader, result writer and the official metric.

Names are resolved lazily so that importing the package stays cheap.
"""

from __future__ import annotations

from apro3d.box_ops.lazy import lazy_exports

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

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
