"""The typed frame every dataset adapter returns.

Dataset-specific coordinate frames (KITTI camera, nuScenes global/ego) are converted at the adapter
boundary: a ``Frame`` is always in the LiDAR frame of its (key) scan, with boxes in the
``box_ops`` layout ``[x, y, z, dx, dy, dz, heading, *extra]``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Frame"]


@dataclass(frozen=True)
class Frame:
    """One LiDAR frame with its labels.

    frame_id:    dataset-unique identifier (KITTI ``"000008"``, nuScenes sample token).
    points:      (N, F) float32; KITTI F = 4 (x, y, z, intensity), nuScenes F = 5 (+ time lag, s).
    boxes:       (M, 7+) float32 LiDAR boxes; nuScenes carries (M, 9) with ``vx, vy``.
    names:       (M,) str class names as written by the dataset (KITTI ``"Car"``, ``"Van"``, ...).
    difficulty:  (M,) int8 KITTI difficulty level (0 easy, 1 moderate, 2 hard, -1 none) or None.
    calib:       the dataset's calibration object, or None.
    image_shape: (height, width) of the reference camera image, or None.
    annotations: further per-box arrays, each with first dimension M (e.g. KITTI ``truncated``,
                 ``occluded``, ``alpha``, ``bbox``; nuScenes ``attributes``, ``num_lidar_pts``).
    meta:        per-frame extras that are not per box (e.g. KITTI ``dontcare_bbox`` (D, 4), nuScenes
                 timestamps and poses).
    """

    frame_id: str
    points: np.ndarray
    boxes: np.ndarray
    names: np.ndarray
    difficulty: np.ndarray | None = None
    calib: Any = None
    image_shape: tuple[int, int] | None = None
    annotations: Mapping[str, np.ndarray] = field(default_factory=dict)
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        p, b = self.points, self.boxes
        if not isinstance(p, np.ndarray) or p.ndim != 2 or p.shape[1] < 3 or p.dtype != np.float32:
            raise ValueError(f"Frame {self.frame_id}: points: expected a float32 (N, >=3) array, "
                             f"got {getattr(p, 'dtype', type(p))} {getattr(p, 'shape', '')}")
        if not isinstance(b, np.ndarray) or b.ndim != 2 or b.shape[1] < 7 or b.dtype != np.float32:
            raise ValueError(f"Frame {self.frame_id}: boxes: expected a float32 (M, >=7) array, "
                             f"got {getattr(b, 'dtype', type(b))} {getattr(b, 'shape', '')}")
        m = b.shape[0]
        if not isinstance(self.names, np.ndarray) or self.names.shape != (m,):
            raise ValueError(f"Frame {self.frame_id}: names: expected an array of shape ({m},), "
                             f"got {getattr(self.names, 'shape', type(self.names))}")
        if self.difficulty is not None and np.shape(self.difficulty) != (m,):
            raise ValueError(f"Frame {self.frame_id}: difficulty: expected shape ({m},), "
                             f"got {np.shape(self.difficulty)}")
        for key, value in self.annotations.items():
            if np.shape(value)[:1] != (m,):
                raise ValueError(f"Frame {self.frame_id}: annotations[{key!r}]: expected first "
                                 f"dimension {m}, got shape {np.shape(value)}")

    @property
    def num_boxes(self) -> int:
        return int(self.boxes.shape[0])

    def select_boxes(self, keep: np.ndarray) -> Frame:
        """A copy keeping the boxes where ``keep`` (bool mask or indices) selects, with their labels."""
        keep = np.asarray(keep)
        return Frame(
            frame_id=self.frame_id,
            points=self.points,
            boxes=self.boxes[keep],
            names=self.names[keep],
            difficulty=None if self.difficulty is None else self.difficulty[keep],
            calib=self.calib,
            image_shape=self.image_shape,
            annotations={k: np.asarray(v)[keep] for k, v in self.annotations.items()},
            meta=self.meta,
        )

    def with_points(self, points: np.ndarray) -> Frame:
        """A copy with other points (e.g. after a field-of-view or range crop)."""
        return Frame(self.frame_id, points, self.boxes, self.names, self.difficulty, self.calib,
                     self.image_shape, self.annotations, self.meta)
