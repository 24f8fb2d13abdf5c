"""nuScenes: table reader, multi-sweep frames, CBGS, the official detection metric and the submission writer.

The official devkit pins numpy < 2, so this package reads the JSON tables and computes the
``detection_cvpr_2019`` metric itself (equal to the devkit; see ``metric``). Names are resolved
lazily so that importing the package stays cheap (no numba compile, no table load).
"""

from __future__ import annotations

from apro3d.box_ops.lazy import lazy_exports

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

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
