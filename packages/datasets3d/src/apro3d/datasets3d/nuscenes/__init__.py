"""nuScenes: table reader, multi-sweep frames, CBGS, the official detection metric and the submission writer.

The official devkit pins numpy < 2, so this package reads the JSON tables and computes the
``detection_cvpr_2019`` metric itself (equal to the devkit; see ``metric``). Names are resolved
lazily so that importing the package stays cheap (no numba compile, no table load).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "NuScenesTables": "tables",
    "TableError": "tables",
    "NuScenesDataset": "dataset",
    "read_lidar_file": "dataset",
    "class_balanced_indices": "cbgs",
    "evaluate": "metric",
    "evaluate_split": "metric",
    "DetectionConfig": "metric",
    "CVPR_2019": "metric",
    "ground_truth_from_tables": "ground_truth",
    "detections_to_global": "writer",
    "write_submission": "writer",
    "default_attribute": "writer",
    "split_scenes": "splits",
    "CLASS_NAMES": "constants",
    "DETECTION_NAMES": "constants",
    "ATTRIBUTE_NAMES": "constants",
    "CATEGORY_TO_DETECTION_NAME": "constants",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(list(globals()) + __all__)
