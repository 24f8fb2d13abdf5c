"""Ground truth for the detection metric straight from the tables, as the devkit's ``load_gt`` builds it."""

from __future__ import annotations

from collections.abc import Sequence

from .constants import BIKE_RACK_CATEGORY, CATEGORY_TO_DETECTION_NAME
from .tables import NuScenesTables, TableError

__all__ = ["ground_truth_from_tables"]


def ground_truth_from_tables(tables: NuScenesTables, sample_tokens: Sequence[str]) -> dict:
    """GT boxes (global frame, submission layout), ego positions and bike racks of ``sample_tokens``.

    Returns ``{"results": {token: [box, ...]}, "ego_positions": {token: [x, y, z]},
    "bike_racks": {token: [{"translation", "size", "rotation"}, ...]}}`` — the layout the metric and
    the CLI read. Boxes keep the table order; each has ``translation``, ``size`` (w, l, h), ``rotation``
    (w, x, y, z), ``velocity`` (global vx, vy; NaN where the devkit has none), ``detection_name``,
    ``attribute_name`` ('' when the annotation has none), ``num_pts`` (LiDAR + radar points) and
    ``ego_translation`` (box centre minus the LIDAR_TOP key frame's ego position).
    """
    results: dict[str, list[dict]] = {}
    ego_positions: dict[str, list[float]] = {}
    bike_racks: dict[str, list[dict]] = {}
    for token in sample_tokens:
        sd = tables.lidar_keyframe(token)
        ego = tables.follow("sample_data", sd, "ego_pose_token", "ego_pose")
        ego_t = tables.vector("ego_pose", ego, "translation", 3)
        boxes, racks = [], []
        for ann in tables.sample_annotations(token):
            category = tables.category_name(ann)
            translation = tables.vector("sample_annotation", ann, "translation", 3)
            size = tables.vector("sample_annotation", ann, "size", 3)
            rotation = tables.rotation("sample_annotation", ann)
            if category == BIKE_RACK_CATEGORY:
                racks.append({"translation": translation.tolist(), "size": size.tolist(),
                              "rotation": rotation.tolist()})
            name = CATEGORY_TO_DETECTION_NAME.get(category)
            if name is None:
                continue
            attributes = tables.attribute_names(ann)
            if len(attributes) > 1:
                raise TableError(f"nuScenes table 'sample_annotation' token {ann['token']!r}: field "
                                 f"'attribute_tokens': expected at most one attribute for evaluation, "
                                 f"got {attributes}")
            num_pts = (tables.integer("sample_annotation", ann, "num_lidar_pts")
                       + tables.integer("sample_annotation", ann, "num_radar_pts"))
            boxes.append({
                "sample_token": token,
                "translation": translation.tolist(),
                "size": size.tolist(),
                "rotation": rotation.tolist(),
                "velocity": tables.box_velocity(ann)[:2].tolist(),
                "detection_name": name,
                "detection_score": -1.0,
                "attribute_name": attributes[0] if attributes else "",
                "num_pts": num_pts,
                "ego_translation": (translation - ego_t).tolist(),
            })
        results[token] = boxes
        ego_positions[token] = ego_t.tolist()
        bike_racks[token] = racks
    return {"results": results, "ego_positions": ego_positions, "bike_racks": bike_racks}
