"""The synthetic LiDAR world: seeded street scenes, a ray-cast spinning LiDAR, KITTI-format output.

Reusable pieces, each usable alone:

* :func:`sample_scene` (``scene``): a :class:`Scene` description (objects, boxes, ground plane);
  ``Scene.meshes()`` gives trimesh meshes, ``Scene.triangles()`` the ray caster's input.
* :func:`scan` / :func:`cast_rays` (``lidar``): a :class:`LidarConfig` sweep from any sensor pose.
* :func:`label_objects` (``labelling``): KITTI labels seen through a synthetic camera.
* :func:`generate_frame` / :func:`generate_dataset` (``dataset``): the KITTI writer; the CLI is
  ``python -m apro3d.datasets3d.synthetic --out DIR --frames N --seed S [--split-val K]``.

Names are resolved lazily so that importing the package stays cheap (no trimesh, no numba).
"""

from __future__ import annotations

from apro3d.box_ops.lazy import lazy_exports

_EXPORTS = {
    "SceneConfig": "scene",
    "SceneObject": "scene",
    "Scene": "scene",
    "sample_scene": "scene",
    "build_mesh": "meshes",
    "LidarConfig": "lidar",
    "TriangleScene": "lidar",
    "RayCastResult": "lidar",
    "cast_rays": "lidar",
    "scan": "lidar",
    "label_objects": "labelling",
    "synthetic_calibration": "labelling",
    "SyntheticFrame": "dataset",
    "generate_frame": "dataset",
    "render_scene": "dataset",
    "generate_dataset": "dataset",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
