"""Detections in the LiDAR frame → KITTI result files (what the benchmark server and
:func:`apro3d.datasets3d.kitti.evaluate` read).

Per detection, the result line holds the camera-frame box (via ``apro3d.box_ops.lidar_to_camera``:
bottom centre, ``h w l``, ``rotation_y``), the observation angle ``alpha = rotation_y -
atan2(x, z)`` (both wrapped to [-pi, pi)), the 2D box spanned by the projected corners in image 2
and the score; truncation and occlusion are unknown for a detection and written as -1, as
OpenPCDet does.

The 2D box: the box's 8 corners in the rectified camera frame (KITTI's own corner construction,
rotation about camera y), cut at the plane z = 0.1 m in front of the camera where a box reaches
behind it (the KITTI devkit does not draw corners closer than that), projected with ``P2``, and
the extremes clipped to the image ``[0, width - 1] x [0, height - 1]`` (OpenPCDet's clipping). A
box that is wholly behind the camera or outside the image gets a zero-height 2D box on the image
border: the metric then ignores it (its height is below every minimum), as it ignores any
detection too small to judge.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from apro3d.datasets3d._io import write_text_atomic

from .labels import format_label_line

__all__ = ["write_results", "result_lines", "camera_boxes_to_image_boxes"]

_NEAR = 0.1  # metres: corners closer to the camera plane than this are cut away before projecting
# the 12 edges of a box between corners numbered (x sign, y level, z sign) as below
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])


def _to_numpy(x: Any, name: str) -> np.ndarray:
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch tensor, on any device
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")
    return x


def _matrix(calib: Any, key: str, shape: tuple[int, int]) -> np.ndarray:
    if hasattr(calib, "keys") and hasattr(calib, "__getitem__"):
        value = calib[key] if key in calib else None
    else:
        value = getattr(calib, key, None)
    if value is None:
        raise ValueError(f"calib: expected {key} (a KITTI Calibration or a mapping with P2, R0_rect, "
                         f"Tr_velo_to_cam), got {type(calib).__name__}")
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    m = np.asarray(value, dtype=np.float64)
    if m.shape != shape or not np.isfinite(m).all():
        raise ValueError(f"calib.{key}: expected a finite {shape} matrix, got shape {m.shape}")
    return m


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _camera_corners(boxes_cam: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners of camera boxes [x, y, z, l, h, w, ry]: x = ±l/2, y in {0, -h} (bottom,
    top; camera y points down), z = ±w/2, rotated about y by ry, then moved to the bottom centre."""
    x, y, z, l, h, w, ry = (boxes_cam[:, i:i + 1] for i in range(7))
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64)
    sz = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64)
    lvl = np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=np.float64)
    u = sx * l / 2
    v = sz * w / 2
    c, s = np.cos(ry), np.sin(ry)
    return np.stack([c * u + s * v + x, -lvl * h + y, -s * u + c * v + z], axis=-1)


def camera_boxes_to_image_boxes(boxes_cam: np.ndarray, P2: np.ndarray,
                                image_shape: tuple[int, int]) -> np.ndarray:
    """2D boxes (N, 4) ``left, top, right, bottom`` in pixels of camera boxes (N, 7) (see module)."""
    boxes_cam = np.asarray(boxes_cam, dtype=np.float64)
    n = boxes_cam.shape[0]
    corners = _camera_corners(boxes_cam)  # (N, 8, 3)
    a = corners[:, _EDGES[:, 0]]
    b = corners[:, _EDGES[:, 1]]  # (N, 12, 3)
    crosses = (a[..., 2] - _NEAR) * (b[..., 2] - _NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, (_NEAR - a[..., 2]) / (b[..., 2] - a[..., 2]), 0.0)
    cut = a + t[..., None] * (b - a)
    pts = np.concatenate([corners, cut], axis=1)  # (N, 20, 3)
    keep = np.concatenate([corners[..., 2] >= _NEAR, crosses], axis=1)
    hom = pts @ P2[:, :3].T + P2[:, 3]
    depth = np.where(keep, hom[..., 2], 1.0)
    uv = hom[..., :2] / depth[..., None]
    big = np.inf
    lo = np.where(keep[..., None], uv, big).min(axis=1)
    hi = np.where(keep[..., None], uv, -big).max(axis=1)
    height, width = image_shape
    out = np.empty((n, 4))
    visible = keep.any(axis=1)
    # nothing in front of the camera: a zero-size box at the image origin
    lo[~visible] = 0.0
    hi[~visible] = 0.0
    out[:, 0] = np.clip(lo[:, 0], 0, width - 1)
    out[:, 1] = np.clip(lo[:, 1], 0, height - 1)
    out[:, 2] = np.clip(hi[:, 0], 0, width - 1)
    out[:, 3] = np.clip(hi[:, 1], 0, height - 1)
    return out


def result_lines(boxes_lidar: Any, scores: Any, names: Sequence[str] | np.ndarray, calib: Any,
                 image_shape: tuple[int, int], *, precision: int = 4) -> list[str]:
    """KITTI result lines (no newline) for one frame's detections; see :func:`write_results`."""
    from apro3d.box_ops import lidar_to_camera

    boxes = _to_numpy(boxes_lidar, "boxes_lidar")
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"boxes_lidar: expected shape (N, 7+), got {boxes.shape}")
    n = boxes.shape[0]
    scores = _to_numpy(scores, "scores")
    if scores.shape != (n,):
        raise ValueError(f"scores: expected shape ({n},) like boxes_lidar, got {scores.shape}")
    if n and not np.isfinite(scores.astype(np.float64)).all():
        raise ValueError("scores: expected finite values, got NaN or inf")
    names = list(names.tolist() if isinstance(names, np.ndarray) else names)
    if len(names) != n:
        raise ValueError(f"names: expected {n} class names like boxes_lidar, got {len(names)}")
    for k, name in enumerate(names):
        if not isinstance(name, str) or not name or any(c.isspace() for c in name):
            raise ValueError(f"names[{k}]: expected a class name without whitespace, got {name!r}")
    if (not isinstance(image_shape, (tuple, list)) or len(image_shape) != 2
            or not all(isinstance(v, (int, np.integer)) and v > 0 for v in image_shape)):
        raise ValueError(f"image_shape: expected (height, width) positive integers, got {image_shape!r}")
    P2 = _matrix(calib, "P2", (3, 4))
    if n == 0:
        return []
    cam = np.asarray(lidar_to_camera(np.ascontiguousarray(boxes[:, :7], dtype=np.float64), calib))
    ry = _wrap(cam[:, 6])
    alpha = _wrap(ry - np.arctan2(cam[:, 0], cam[:, 2]))
    bbox = camera_boxes_to_image_boxes(cam, P2, (int(image_shape[0]), int(image_shape[1])))
    lines = []
    for k in range(n):
        x, y, z, l, h, w = cam[k, :6]
        lines.append(format_label_line(names[k], -1.0, -1, alpha[k], bbox[k], [h, w, l], [x, y, z], ry[k],
                                       float(scores[k]), precision=precision))
    return lines


def write_results(out_dir: str | os.PathLike, frame_id: str | int, boxes_lidar: Any, scores: Any,
                  names: Sequence[str] | np.ndarray, calib: Any, image_shape: tuple[int, int], *,
                  precision: int = 4) -> Path:
    """Write one frame's detections as the KITTI result file ``out_dir/<frame_id>.txt`` (whole:
    temporary file, then rename) and return its path.

    boxes_lidar: (N, 7+) LiDAR boxes ``[x, y, z, dx, dy, dz, heading]`` (numpy or torch; extra
                 columns are ignored); scores: (N,); names: N class names (``"Car"``, ...).
    calib:       a :class:`~apro3d.datasets3d.kitti.Calibration` (or a mapping with ``P2``,
                 ``R0_rect``, ``Tr_velo_to_cam``).
    image_shape: (height, width) of image 2, for clipping the 2D boxes.
    precision:   decimals of the numbers (OpenPCDet writes 4; the devkit's label files have 2).

    ``out_dir`` is created if needed. A frame without detections gets an empty file (which the
    metric reads as "nothing found"); an existing file for the frame is replaced.
    """
    if isinstance(frame_id, (int, np.integer)) and not isinstance(frame_id, bool):
        frame_id = f"{int(frame_id):06d}"
    if not isinstance(frame_id, str) or not frame_id or any(c in frame_id for c in "/\\") \
            or any(c.isspace() for c in frame_id):
        raise ValueError(f"frame_id: expected an id like '000008' (no path separators), got {frame_id!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"out_dir: expected a folder, got the file {out_dir}")
    lines = result_lines(boxes_lidar, scores, names, calib, image_shape, precision=precision)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{frame_id}.txt"
    write_text_atomic(path, "".join(line + "\n" for line in lines))
    return path
