"""Detections in the key frame's LiDAR frame → the nuScenes submission JSON (global frame)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .._io import write_text_atomic
from ._geometry import quaternion_multiply, yaw_to_quaternion
from .constants import DETECTION_NAMES

__all__ = ["default_attribute", "detections_to_global", "write_submission"]

_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_CYCLES = ("bicycle", "motorcycle")
#: Attribute of a class when its speed says nothing more (the usual mmdetection3d/OpenPCDet defaults).
_STATIC_ATTRIBUTE = {
    "car": "vehicle.parked", "truck": "vehicle.parked", "trailer": "vehicle.parked",
    "construction_vehicle": "vehicle.parked", "bus": "vehicle.moving", "pedestrian": "pedestrian.moving",
    "motorcycle": "cycle.without_rider", "bicycle": "cycle.without_rider",
    "barrier": "", "traffic_cone": "",
}
#: Speed (m/s) above which an object counts as moving.
MOVING_SPEED = 0.2


def default_attribute(name: str, speed: float) -> str:
    """The usual attribute of a detection without an attribute head, from its class and speed (m/s).

    Moving (> 0.2 m/s): vehicles ``vehicle.moving``, bicycles/motorcycles ``cycle.with_rider``;
    standing: pedestrians ``pedestrian.standing``, buses ``vehicle.stopped``; otherwise the class
    default (vehicles parked, cycles without rider, pedestrians moving, none for cones and barriers).
    """
    if name not in _STATIC_ATTRIBUTE:
        raise ValueError(f"name: expected one of {list(DETECTION_NAMES)}, got {name!r}")
    if speed > MOVING_SPEED:
        if name in _VEHICLES:
            return "vehicle.moving"
        if name in _CYCLES:
            return "cycle.with_rider"
    else:
        if name == "pedestrian":
            return "pedestrian.standing"
        if name == "bus":
            return "vehicle.stopped"
    return _STATIC_ATTRIBUTE[name]


def detections_to_global(sample_token: str, boxes: np.ndarray, scores: np.ndarray, names: Sequence[str],
                         lidar_to_ego: np.ndarray, ego_to_global: np.ndarray,
                         attributes: Sequence[str] | None = None) -> list[dict]:
    """Submission boxes of one sample.

    boxes:  (n, 7) or (n, 9) LiDAR-frame boxes ``[x, y, z, dx, dy, dz, heading(, vx, vy)]``, z at the
            centre; without velocity columns the velocity is written as 0.
    scores: (n,) finite; names: (n,) detection class names.
    lidar_to_ego, ego_to_global: the key frame's 4x4 transforms (``Frame.meta``).
    attributes: (n,) attribute names, or None for :func:`default_attribute`.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    scores = np.asarray(scores, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] not in (7, 9):
        raise ValueError(f"boxes: expected an (n, 7) or (n, 9) array, got shape {boxes.shape}")
    n = boxes.shape[0]
    if scores.shape != (n,) or not np.isfinite(scores).all():
        raise ValueError(f"scores: expected ({n},) finite values, got shape {scores.shape}")
    if len(names) != n or any(name not in _STATIC_ATTRIBUTE for name in names):
        raise ValueError(f"names: expected {n} names among {list(DETECTION_NAMES)}, got {list(names)[:5]}...")
    if not np.isfinite(boxes).all() or not (boxes[:, 3:6] > 0).all():
        raise ValueError("boxes: expected finite values and positive sizes (dx, dy, dz)")
    if attributes is not None and len(attributes) != n:
        raise ValueError(f"attributes: expected {n} names, got {len(attributes)}")
    for key, m in (("lidar_to_ego", lidar_to_ego), ("ego_to_global", ego_to_global)):
        if np.shape(m) != (4, 4):
            raise ValueError(f"{key}: expected a 4x4 transform, got shape {np.shape(m)}")
    to_global = np.asarray(ego_to_global, dtype=np.float64) @ np.asarray(lidar_to_ego, dtype=np.float64)
    rot = to_global[:3, :3]
    centres = boxes[:, :3] @ rot.T + to_global[:3, 3]
    frame_q = _matrix_to_quaternion(rot)
    rotations = quaternion_multiply(frame_q[None, :], yaw_to_quaternion(boxes[:, 6]))
    velocity = np.zeros((n, 3))
    if boxes.shape[1] == 9:
        velocity[:, :2] = boxes[:, 7:9]
    speed = np.linalg.norm(velocity[:, :2], axis=1)
    velocity = velocity @ rot.T
    out = []
    for i in range(n):
        attr = attributes[i] if attributes is not None else default_attribute(names[i], float(speed[i]))
        out.append({
            "sample_token": sample_token,
            "translation": centres[i].tolist(),
            "size": [float(boxes[i, 4]), float(boxes[i, 3]), float(boxes[i, 5])],
            "rotation": rotations[i].tolist(),
            "velocity": velocity[i, :2].tolist(),
            "detection_name": str(names[i]),
            "detection_score": float(scores[i]),
            "attribute_name": attr,
        })
    return out


def write_submission(path: str | Path, results: Mapping[str, Sequence[dict]], meta: Mapping | None = None,
                     max_boxes_per_sample: int = 500) -> None:
    """Write ``{"meta", "results"}`` whole (temporary file + rename). ``meta`` defaults to LiDAR only."""
    for token, boxes in results.items():
        if len(boxes) > max_boxes_per_sample:
            raise ValueError(f"results: sample {token!r} has {len(boxes)} boxes; the benchmark allows at "
                             f"most {max_boxes_per_sample} (keep the highest-scoring ones)")
    meta = dict(meta) if meta is not None else {"use_camera": False, "use_lidar": True, "use_radar": False,
                                                "use_map": False, "use_external": False}
    write_text_atomic(Path(path), json.dumps({"meta": meta, "results": results}))


def _matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """A proper rotation matrix → unit quaternion [w, x, y, z] (Shepperd's method, w >= 0)."""
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q
