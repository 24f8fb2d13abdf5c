"""The ground-truth database: every labelled object's LiDAR points and box, for GT sampling.

Built once from a dataset's raw frames (``read_frame``: full scans, every class but DontCare).
Sampled objects are pasted back where they were recorded (the box and its points unchanged, so no
rounding can move a point across a face); points are stored as read.
Saved as one ``.npz`` (written whole) and loaded without pickles.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apro3d.datasets3d._io import write_bytes_atomic
from apro3d.datasets3d.frame import Frame

__all__ = ["GTDatabase", "build_gt_database"]


@dataclass(frozen=True)
class GTDatabase:
    """K objects.

    names:      (K,) str class names.
    boxes:      (K, 7+) float32 LiDAR boxes in their source frame.
    difficulty: (K,) int8 (-1 where the source has none).
    frame_ids:  (K,) str source frame of each object.
    points:     (P, F) float32 all objects' points, in their source frame's LiDAR coordinates.
    offsets:    (K + 1,) int64: object ``k`` owns ``points[offsets[k]:offsets[k + 1]]``.
    """

    names: np.ndarray
    boxes: np.ndarray
    difficulty: np.ndarray
    frame_ids: np.ndarray
    points: np.ndarray
    offsets: np.ndarray

    def __post_init__(self) -> None:
        k = len(self.names)
        for name in ("boxes", "difficulty", "frame_ids"):
            if len(getattr(self, name)) != k:
                raise ValueError(f"GTDatabase.{name}: expected {k} rows like names, "
                                 f"got {len(getattr(self, name))}")
        if self.offsets.shape != (k + 1,) or self.offsets[0] != 0 or self.offsets[-1] != len(self.points) \
                or np.any(np.diff(self.offsets) < 0):
            raise ValueError(f"GTDatabase.offsets: expected {k + 1} non-decreasing offsets from 0 to "
                             f"{len(self.points)}, got shape {self.offsets.shape}")

    def __len__(self) -> int:
        return len(self.names)

    @property
    def num_points(self) -> np.ndarray:
        """(K,) int64 points of each object."""
        return np.diff(self.offsets)

    def object_points(self, index: int) -> np.ndarray:
        """(n, F) float32 points of object ``index`` (a copy)."""
        return self.points[self.offsets[index]:self.offsets[index + 1]].copy()

    def save(self, path: str | os.PathLike) -> None:
        buf = io.BytesIO()
        np.savez(buf, names=self.names.astype(str), boxes=self.boxes, difficulty=self.difficulty,
                 frame_ids=self.frame_ids.astype(str), points=self.points, offsets=self.offsets)
        write_bytes_atomic(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> GTDatabase:
        try:
            with np.load(Path(path), allow_pickle=False) as z:
                return cls(**{k: z[k] for k in ("names", "boxes", "difficulty", "frame_ids", "points",
                                                  "offsets")})
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a GT database file ({exc})") from exc


def _frames(dataset) -> Iterable[Frame]:
    if hasattr(dataset, "read_frame") and hasattr(dataset, "frame_ids"):
        for frame_id in dataset.frame_ids:
            yield dataset.read_frame(frame_id)
    else:
        for i in range(len(dataset)):
            yield dataset[i]


def build_gt_database(dataset, classes: Sequence[str] | None = None) -> GTDatabase:
    """Collect every object of ``classes`` (default: ``dataset.classes``) with its points.

    dataset: a ``KittiDataset`` (its raw ``read_frame`` frames are used: full scans) or any
    sequence of :class:`Frame`. A point inside two boxes belongs to both objects.
    """
    from apro3d.box_ops import points_in_boxes_mask

    if classes is None:
        classes = getattr(dataset, "classes", None)
        if classes is None:
            raise ValueError("classes: expected the class names to collect (the dataset has no .classes)")
    classes = tuple(classes)
    names, boxes, diffs, fids, pts, counts = [], [], [], [], [], []
    width = None
    for frame in _frames(dataset):
        if not isinstance(frame, Frame):
            raise ValueError(f"dataset: expected frames, got {type(frame).__name__}")
        if width is None:
            width = (frame.points.shape[1], frame.boxes.shape[1])
        elif width != (frame.points.shape[1], frame.boxes.shape[1]):
            raise ValueError(f"dataset: frame {frame.frame_id} has {frame.points.shape[1]} point features "
                             f"and {frame.boxes.shape[1]} box columns, earlier frames {width}")
        keep = np.nonzero(np.isin(frame.names, classes))[0]
        if keep.size == 0:
            continue
        b = frame.boxes[keep]
        mask = np.asarray(points_in_boxes_mask(frame.points, b))
        for j, k in enumerate(keep):
            p = frame.points[mask[:, j]]
            names.append(str(frame.names[k]))
            boxes.append(b[j])
            diffs.append(-1 if frame.difficulty is None else int(frame.difficulty[k]))
            fids.append(frame.frame_id)
            pts.append(p)
            counts.append(len(p))
    n_feat, n_cols = width if width is not None else (4, 7)
    offsets = np.zeros(len(counts) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(counts)
    return GTDatabase(
        names=np.array(names, dtype=str),
        boxes=np.array(boxes, dtype=np.float32).reshape(-1, n_cols),
        difficulty=np.array(diffs, dtype=np.int8),
        frame_ids=np.array(fids, dtype=str),
        points=(np.concatenate(pts) if pts else np.zeros((0, n_feat))).astype(np.float32),
        offsets=offsets,
    )
