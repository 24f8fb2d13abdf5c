"""KITTI calibration files: parsing, writing and the point transforms between LiDAR, camera and image.

A KITTI ``calib/XXXXXX.txt`` holds seven lines ``KEY: v1 v2 ...``: the 3x4 projection matrices
``P0``..``P3`` (rectified camera 0 coordinates → pixels of camera i), the 3x3 rectifying rotation
``R0_rect`` and the 3x4 rigid transforms ``Tr_velo_to_cam`` (LiDAR → camera 0, unrectified) and
``Tr_imu_to_velo``. Frames used here:

* LiDAR: x forward, y left, z up (the ``velodyne/*.bin`` points).
* rect: rectified camera-0 coordinates, x right, y down, z forward (KITTI label locations).
* image: pixel coordinates ``(u, v)`` of camera 2 through ``P2``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apro3d.datasets3d._io import write_text_atomic

__all__ = ["Calibration", "CalibrationError"]

_SHAPES = {
    "P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4),
    "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4),
}
# Accepted spellings in the wild (the raw-data devkit and some tools write these).
_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}
_REQUIRED = ("P2", "R0_rect", "Tr_velo_to_cam")


class CalibrationError(ValueError):
    """A calibration file that cannot be read; the message names the file and line."""


def _homogeneous(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def _affine(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(N, 3) float64 ``points[:, :3] @ m[:, :3].T + m[:, 3]`` for a (3, 4) matrix, by columns.

    (N, 3) @ (3, 3) goes through BLAS, whose threads make it tens of times slower than these
    three fused multiply-adds on a busy machine.
    """
    x, y, z = (points[:, i].astype(np.float64) for i in range(3))
    out = np.empty((points.shape[0], 3))
    for r in range(3):
        out[:, r] = x * m[r, 0] + y * m[r, 1] + z * m[r, 2] + m[r, 3]
    return out


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3 or not np.issubdtype(points.dtype, np.floating):
        raise ValueError(f"{name}: expected a float (N, >=3) array, got {points.dtype} {points.shape}")
    return points


@dataclass(frozen=True)
class Calibration:
    """One KITTI calibration, matrices as float64 numpy arrays.

    P0..P3: (3, 4); R0_rect: (3, 3); Tr_velo_to_cam: (3, 4); Tr_imu_to_velo: (3, 4).
    A file missing P0, P1, P3 or Tr_imu_to_velo gets NaN-filled matrices there (they are not needed
    to read LiDAR labels); P2, R0_rect and Tr_velo_to_cam are required.
    """

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray

    def __post_init__(self) -> None:
        for key, shape in _SHAPES.items():
            value = np.asarray(getattr(self, key), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"Calibration.{key}: expected shape {shape}, got {value.shape}")
            value = value.copy()
            value.setflags(write=False)
            object.__setattr__(self, key, value)

    # ------------------------------------------------------------------ files
    @classmethod
    def from_file(cls, path: str | os.PathLike) -> Calibration:
        """Parse a KITTI calib file; a malformed or incomplete one raises :class:`CalibrationError`."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise CalibrationError(f"{path}: cannot read calibration file: {exc}") from exc
        return cls.from_text(text, source=str(path))

    @classmethod
    def from_text(cls, text: str, source: str = "<calibration>") -> Calibration:
        values: dict[str, np.ndarray] = {}
        for lineno, line in enumerate(text.splitlines(), start=1):
            if not line.strip():
                continue
            key, sep, rest = line.partition(":")
            key = key.strip()
            if not sep:
                raise CalibrationError(f"{source}, line {lineno}: expected 'KEY: numbers', got {line!r}")
            key = _ALIASES.get(key, key)
            if key not in _SHAPES:
                continue  # other keys (e.g. S_02, D_02 of the raw devkit) carry nothing we use
            try:
                numbers = np.array([float(v) for v in rest.split()], dtype=np.float64)
            except ValueError as exc:
                raise CalibrationError(f"{source}, line {lineno}: {key}: non-numeric value ({exc})") from exc
            want = _SHAPES[key]
            if numbers.size != want[0] * want[1]:
                raise CalibrationError(f"{source}, line {lineno}: {key}: expected {want[0] * want[1]} "
                                       f"numbers, got {numbers.size}")
            if key in values:
                raise CalibrationError(f"{source}, line {lineno}: {key} given twice")
            values[key] = numbers.reshape(want)
        missing = [k for k in _REQUIRED if k not in values]
        if missing:
            raise CalibrationError(f"{source}: missing {', '.join(missing)} (file has "
                                   f"{', '.join(values) or 'no calibration keys'})")
        for key, shape in _SHAPES.items():
            values.setdefault(key, np.full(shape, np.nan))
        return cls(**values)

    def to_text(self) -> str:
        """The file text, one ``KEY: numbers`` line per matrix in KITTI's order and number format."""
        lines = []
        for key in _SHAPES:
            m = getattr(self, key)
            lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in m.reshape(-1)))
        return "\n".join(lines) + "\n\n"

    def write(self, path: str | os.PathLike) -> None:
        """Write the calibration file whole (temporary file, then rename)."""
        write_text_atomic(Path(path), self.to_text())

    # -------------------------------------------------------------- transforms
    @property
    def lidar_to_rect_matrix(self) -> np.ndarray:
        """(4, 4) LiDAR → rectified camera-0 coordinates."""
        return _homogeneous(self.R0_rect) @ _homogeneous(self.Tr_velo_to_cam)

    @property
    def rect_to_lidar_matrix(self) -> np.ndarray:
        """(4, 4) rectified camera-0 → LiDAR coordinates (exact inverse of the rigid transforms)."""
        return np.linalg.inv(self.lidar_to_rect_matrix)

    def lidar_to_rect(self, points: np.ndarray) -> np.ndarray:
        """points: (N, >=3) LiDAR xyz (extra columns ignored) → (N, 3) rect, same float dtype."""
        points = _check_points(points, "points")
        return _affine(points, self.lidar_to_rect_matrix[:3]).astype(points.dtype, copy=False)

    def rect_to_lidar(self, points: np.ndarray) -> np.ndarray:
        """points: (N, >=3) rect xyz → (N, 3) LiDAR, same float dtype."""
        points = _check_points(points, "points")
        return _affine(points, self.rect_to_lidar_matrix[:3]).astype(points.dtype, copy=False)

    def rect_to_image(self, points: np.ndarray, camera: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """points: (N, >=3) rect xyz → ((N, 2) pixels (u, v), (N,) depth in camera ``camera``).

        The depth is the third homogeneous coordinate, as the official FOV filter uses it; pixels of
        points with depth <= 0 are meaningless (behind the camera).
        """
        points = _check_points(points, "points")
        h = _affine(points, getattr(self, f"P{camera}"))
        depth = h[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = h[:, :2] / depth[:, None]
        return uv, depth

    def lidar_to_image(self, points: np.ndarray, camera: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """points: (N, >=3) LiDAR xyz → ((N, 2) pixels, (N,) depth); see :meth:`rect_to_image`."""
        points = _check_points(points, "points")
        return self.rect_to_image(_affine(points, self.lidar_to_rect_matrix[:3]), camera)

    def fov_mask(self, points: np.ndarray, image_shape: tuple[int, int], camera: int = 2) -> np.ndarray:
        """(N,) bool: points in front of camera ``camera`` that project into an image of
        ``image_shape = (height, width)`` pixels: ``0 <= u < width``, ``0 <= v < height``, depth > 0.

        This is the rule of the official SECOND/OpenPCDet ``velodyne_reduced`` crop.
        """
        height, width = image_shape
        uv, depth = self.lidar_to_image(points, camera)
        with np.errstate(invalid="ignore"):
            return ((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width)
                    & (uv[:, 1] >= 0) & (uv[:, 1] < height))
