"""apro3d.box_ops — exact, fast rotated-box geometry for 3D detection.

Boxes are ``(N, 7)`` ``[x, y, z, dx, dy, dz, heading]`` in the LiDAR frame (x forward, y left,
z up), z at the box centre, heading counter-clockwise from +x. Every function accepts numpy arrays
or torch tensors and returns the same kind on the same device.

Names are resolved lazily so that ``import apro3d.box_ops`` stays cheap (no numba compile, no torch).
"""

from __future__ import annotations

from .lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    # geometry
    "corners": "geometry",
    "bev_corners": "geometry",
    "rotate_points_z": "geometry",
    "points_to_box_frame": "geometry",
    "limit_period": "geometry",
    "enlarge": "geometry",
    # overlap
    "iou_bev": "iou",
    "iou_bev_aligned": "iou",
    "iou_3d": "iou",
    "iou_3d_aligned": "iou",
    "iou_2d": "iou",
    # suppression
    "nms_bev": "nms",
    "multiclass_nms": "nms",
    "PostProcessConfig": "nms",
    "select_detections": "nms",
    # points
    "points_in_boxes": "points",
    "points_in_boxes_mask": "points",
    # point-cloud operators (PointNet++ / PointRCNN)
    "farthest_point_sample": "point_ops",
    "ball_query": "point_ops",
    "group_points": "point_ops",
    "three_nn": "point_ops",
    "three_interpolate": "point_ops",
    # box encodings
    "ResidualCoder": "coders",
    "MAX_LOG_SIZE_RATIO": "coders",
    "PointResidualCoder": "coders",
    "ResidualCoderConfig": "coders",
    "PointResidualCoderConfig": "coders",
    # KITTI camera frames
    "camera_to_lidar": "kitti_frames",
    "lidar_to_camera": "kitti_frames",
    "lidar_points_to_rect": "kitti_frames",
    "rect_points_to_lidar": "kitti_frames",
    "project_to_image": "kitti_frames",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
