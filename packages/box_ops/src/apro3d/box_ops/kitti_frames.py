"""KITTI camera <-> LiDAR frames for label boxes and points.

Frames:

- **LiDAR** (velodyne): x forward, y left, z up. Boxes ``(N, 7)`` ``[x, y, z, dx, dy, dz, heading]``
  with z at the box centre (the package's layout).
- **rectified camera** (``rect``): x right, y down, z forward, after ``R0_rect``. KITTI label boxes
  are ``(N, 7)`` ``[x, y, z, l, h, w, ry]`` (OpenPCDet's ``boxes3d_kitti_camera`` order, not the
  label file's h, w, l order): ``(x, y, z)`` the centre of the box's *bottom* face, ``l`` its
  length (along the heading), ``h`` height, ``w`` width, ``ry`` the rotation about the camera's
  y axis (0 = facing camera +x).

Conversion (OpenPCDet's ``boxes3d_kitti_camera_to_lidar`` and inverse): the bottom centre goes
through the point transform, then z rises by h/2; ``dx, dy, dz = l, w, h``; ``heading = -ry - π/2``
(not wrapped, so the round trip is exact). Like OpenPCDet, this treats LiDAR z as the camera's
−y when lifting by h/2 and when mapping ry to a heading, ignoring the few-mrad rotation between
the two sensors' axes: box corners move by 1-3 cm against the KITTI devkit's camera-frame corners,
which is what the published per-box point counts were computed with. The point transforms are

    p_rect  = R0_rect @ (Tr_velo_to_cam[:, :3] @ p_lidar + Tr_velo_to_cam[:, 3])
    p_lidar = inverse of the above

A calibration is any mapping or object with ``P2 (3, 4)``, ``R0_rect (3, 3)`` and
``Tr_velo_to_cam (3, 4)`` (keys or attributes; numpy arrays or nested lists). Results keep the
kind, dtype and device of the boxes / points; torch inputs stay differentiable.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ._arrays import check_array, check_boxes, describe, is_torch, namespace

__all__ = [
    "camera_to_lidar",
    "lidar_to_camera",
    "lidar_points_to_rect",
    "rect_points_to_lidar",
    "project_to_image",
]

_SHAPES = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}


def _matrix(calib: Any, key: str) -> np.ndarray:
    if isinstance(calib, dict) or hasattr(calib, "keys") and hasattr(calib, "__getitem__"):
        if key not in calib:
            raise ValueError(f"calib: expected a mapping with key {key!r}, got keys {sorted(calib.keys())}")
        value = calib[key]
    elif hasattr(calib, key):
        value = getattr(calib, key)
    else:
        raise ValueError(f"calib: expected a mapping or object with {key!r} "
                         f"(P2, R0_rect, Tr_velo_to_cam), got {type(calib).__name__}")
    if is_torch(value):
        value = value.detach().cpu().numpy()
    m = np.asarray(value, dtype=np.float64)
    if m.shape != _SHAPES[key]:
        raise ValueError(f"calib.{key}: expected shape {_SHAPES[key]}, got {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError(f"calib.{key}: expected finite values, got NaN or inf")
    return m


def _lidar_to_rect_affine(calib: Any) -> tuple[np.ndarray, np.ndarray]:
    """(3, 3) rotation-ish matrix A and (3,) offset t with p_rect = A @ p_lidar + t (float64)."""
    r0 = _matrix(calib, "R0_rect")
    tr = _matrix(calib, "Tr_velo_to_cam")
    return r0 @ tr[:, :3], r0 @ tr[:, 3]


def _as(m: np.ndarray, ref: Any) -> Any:
    if is_torch(ref):
        import torch

        return torch.as_tensor(m, dtype=ref.dtype, device=ref.device)
    return m.astype(ref.dtype)


def _affine(points: Any, a: np.ndarray, t: np.ndarray) -> Any:
    """points (N, 3) -> points @ a.T + t, computed in the points' dtype."""
    return points @ _as(a.T, points) + _as(t, points)


def lidar_points_to_rect(points: Any, calib: Any) -> Any:
    """LiDAR points (N, 3+) -> rectified camera (N, 3) (columns after the third are dropped)."""
    check_array(points, "points", (None, ">=3"))
    a, t = _lidar_to_rect_affine(calib)
    return _affine(points[:, 0:3], a, t)


def rect_points_to_lidar(points: Any, calib: Any) -> Any:
    """Rectified camera points (N, 3+) -> LiDAR (N, 3) (columns after the third are dropped)."""
    check_array(points, "points", (None, ">=3"))
    a, t = _lidar_to_rect_affine(calib)
    inv = np.linalg.inv(a)
    return _affine(points[:, 0:3], inv, -inv @ t)


def camera_to_lidar(boxes_cam: Any, calib: Any) -> Any:
    """KITTI camera boxes (N, 7) [x, y, z, l, h, w, ry] -> LiDAR boxes (N, 7)."""
    check_array(boxes_cam, "boxes_cam", (None, 7))
    _check_sizes(boxes_cam, "boxes_cam", "l, h, w")
    xp = namespace(boxes_cam)
    xyz = rect_points_to_lidar(boxes_cam[:, 0:3], calib)
    l, h, w, ry = (boxes_cam[:, i:i + 1] for i in (3, 4, 5, 6))
    centre = xp.concatenate([xyz[:, 0:2], xyz[:, 2:3] + h / 2], axis=-1)
    return xp.concatenate([centre, l, w, h, -ry - math.pi / 2], axis=-1)


def lidar_to_camera(boxes_lidar: Any, calib: Any) -> Any:
    """LiDAR boxes (N, 7) [x, y, z, dx, dy, dz, heading] -> KITTI camera boxes (N, 7)
    [x, y, z, l, h, w, ry] (bottom centre, rectified camera frame)."""
    check_array(boxes_lidar, "boxes_lidar", (None, 7))
    check_boxes(boxes_lidar, "boxes_lidar")
    xp = namespace(boxes_lidar)
    dx, dy, dz, heading = (boxes_lidar[:, i:i + 1] for i in (3, 4, 5, 6))
    bottom = xp.concatenate([boxes_lidar[:, 0:2], boxes_lidar[:, 2:3] - dz / 2], axis=-1)
    xyz = lidar_points_to_rect(bottom, calib)
    return xp.concatenate([xyz, dx, dz, dy, -heading - math.pi / 2], axis=-1)


def _check_sizes(boxes: Any, name: str, what: str) -> None:
    sizes = boxes[:, 3:6]
    if sizes.shape[0] and bool((sizes <= 0).any()):
        bad = np.nonzero((np.asarray(sizes.detach().cpu()) if is_torch(sizes) else sizes) <= 0)[0][0]
        raise ValueError(f"{name}: expected positive sizes {what} (columns 3:6), got row {int(bad)}: "
                         f"{(sizes[bad].tolist())}")


def project_to_image(points_rect: Any, P2: Any, *, return_depth: bool = False) -> Any:
    """Project points in the **rectified camera** frame to image_2 pixel coordinates.

    points_rect: (N, 3+) (convert LiDAR points with ``lidar_points_to_rect`` first); P2: (3, 4).
    Returns uv (N, 2) = (column, row) in pixels; with ``return_depth`` also depth (N,), the
    third homogeneous coordinate (depth in the image_2 camera, which P2's small translation
    shifts from the rectified z by a few mm). Points at depth 0 give inf/NaN pixels, as in
    OpenPCDet: filter by depth > 0 before trusting uv.
    """
    check_array(points_rect, "points_rect", (None, ">=3"))
    if is_torch(P2):
        P2 = P2.detach().cpu().numpy()
    p2 = np.asarray(P2, dtype=np.float64)
    if p2.shape != (3, 4) or not np.isfinite(p2).all():
        raise ValueError(f"P2: expected a finite (3, 4) projection matrix, got {describe(p2)}")
    hom = points_rect[:, 0:3] @ _as(p2[:, :3].T, points_rect) + _as(p2[:, 3], points_rect)  # (N, 3)
    uv = hom[:, 0:2] / hom[:, 2:3]
    if return_depth:
        return uv, hom[:, 2]
    return uv
