"""Global augmentations of a training frame: flip along x, rotation about z, uniform scaling.

Each transform is ``transform(frame, rng) -> Frame`` and moves points and boxes together, so the
points inside every box before are the points inside it after. Extra box columns ``vx, vy``
(nuScenes velocities) are transformed like the centre. Camera-frame annotations (``alpha``,
``bbox``) and ``meta["dontcare_bbox"]`` no longer describe the moved frame and are dropped.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from apro3d.datasets3d.frame import Frame

__all__ = ["RandomFlipX", "RandomRotation", "RandomScaling", "ShufflePoints", "Compose", "replace_geometry"]

_CAMERA_ANNOTATIONS = ("alpha", "bbox")


def replace_geometry(frame: Frame, points: np.ndarray, boxes: np.ndarray, step: str) -> Frame:
    """A copy of ``frame`` with moved points and boxes, stale camera-frame fields dropped and
    ``step`` appended to ``meta["augmentations"]``."""
    meta = {k: v for k, v in frame.meta.items() if k != "dontcare_bbox"}
    meta["augmentations"] = (*frame.meta.get("augmentations", ()), step)
    annotations = {k: v for k, v in frame.annotations.items() if k not in _CAMERA_ANNOTATIONS}
    return Frame(frame.frame_id, np.ascontiguousarray(points, dtype=np.float32),
                 np.ascontiguousarray(boxes, dtype=np.float32), frame.names, frame.difficulty,
                 frame.calib, frame.image_shape, annotations, meta)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _check_frame(frame: Frame) -> None:
    if not isinstance(frame, Frame):
        raise ValueError(f"frame: expected an apro3d.datasets3d.Frame, got {type(frame).__name__}")


class ShufflePoints:
    """Put the points in a random order (boxes untouched): OpenPCDet's ``shuffle_points``, train only.

    A voxeliser with a voxel cap keeps voxels first come, first served, and GT sampling appends the
    pasted objects' points at the end; without a shuffle, a frame at the cap loses the pasted
    objects' voxels first. After the shuffle every voxel is equally likely to be kept."""

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        _check_frame(frame)
        order = rng.permutation(len(frame.points))
        meta = dict(frame.meta)
        meta["augmentations"] = (*frame.meta.get("augmentations", ()), "shuffle_points")
        return Frame(frame.frame_id, np.ascontiguousarray(frame.points[order]), frame.boxes, frame.names,
                     frame.difficulty, frame.calib, frame.image_shape, frame.annotations, meta)


class RandomFlipX:
    """Mirror the scene in the x–z plane (``y → -y``, ``heading → -heading``) with probability ``p``."""

    def __init__(self, p: float = 0.5) -> None:
        if not 0 <= p <= 1:
            raise ValueError(f"p: expected a probability in [0, 1], got {p}")
        self.p = float(p)

    def apply(self, frame: Frame) -> Frame:
        _check_frame(frame)
        points = frame.points.copy()
        points[:, 1] = -points[:, 1]
        boxes = frame.boxes.copy()
        boxes[:, 1] = -boxes[:, 1]
        boxes[:, 6] = _wrap(-boxes[:, 6].astype(np.float64))
        if boxes.shape[1] >= 9:
            boxes[:, 8] = -boxes[:, 8]
        return replace_geometry(frame, points, boxes, "flip_x")

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        return self.apply(frame) if rng.random() < self.p else frame


class RandomRotation:
    """Rotate the scene about the LiDAR z axis by an angle drawn uniformly from ``limits`` (radians)."""

    def __init__(self, limits: tuple[float, float] = (-np.pi / 4, np.pi / 4)) -> None:
        lo, hi = (float(v) for v in limits)
        if not lo <= hi:
            raise ValueError(f"limits: expected (low, high) with low <= high, got {limits}")
        self.limits = (lo, hi)

    def apply(self, frame: Frame, angle: float) -> Frame:
        _check_frame(frame)
        c, s = np.cos(angle), np.sin(angle)
        rot = np.array([[c, -s], [s, c]])
        points = frame.points.copy()
        points[:, :2] = frame.points[:, :2].astype(np.float64) @ rot.T
        boxes = frame.boxes.copy()
        boxes[:, :2] = frame.boxes[:, :2].astype(np.float64) @ rot.T
        boxes[:, 6] = _wrap(frame.boxes[:, 6].astype(np.float64) + angle)
        if boxes.shape[1] >= 9:
            boxes[:, 7:9] = frame.boxes[:, 7:9].astype(np.float64) @ rot.T
        return replace_geometry(frame, points, boxes, f"rotate_z({angle:.6f})")

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        return self.apply(frame, float(rng.uniform(*self.limits)))


class RandomScaling:
    """Scale the scene about the LiDAR origin by a factor drawn uniformly from ``limits``."""

    def __init__(self, limits: tuple[float, float] = (0.95, 1.05)) -> None:
        lo, hi = (float(v) for v in limits)
        if not 0 < lo <= hi:
            raise ValueError(f"limits: expected (low, high) with 0 < low <= high, got {limits}")
        self.limits = (lo, hi)

    def apply(self, frame: Frame, factor: float) -> Frame:
        _check_frame(frame)
        if not factor > 0:
            raise ValueError(f"factor: expected > 0, got {factor}")
        points = frame.points.copy()
        points[:, :3] = frame.points[:, :3].astype(np.float64) * factor
        boxes = frame.boxes.copy()
        boxes[:, :6] = frame.boxes[:, :6].astype(np.float64) * factor
        if boxes.shape[1] >= 9:
            boxes[:, 7:9] = frame.boxes[:, 7:9].astype(np.float64) * factor
        return replace_geometry(frame, points, boxes, f"scale({factor:.6f})")

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        return self.apply(frame, float(rng.uniform(*self.limits)))


class Compose:
    """Apply augmentations in order, each drawing from the same generator."""

    def __init__(self, transforms: Sequence[Callable[[Frame, np.random.Generator], Frame]]) -> None:
        self.transforms = tuple(transforms)
        for t in self.transforms:
            if not callable(t):
                raise ValueError(f"transforms: expected callables (frame, rng) -> frame, got {t!r}")

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        for t in self.transforms:
            frame = t(frame, rng)
        return frame
