"""Reading one LiDAR scan from a raw ``.bin`` file, with the plausibility checks that tell a scan of
the expected layout from bytes of another one.

A raw scan file carries no header: 4-column float32 KITTI points, 5-column float32 nuScenes
``.pcd.bin`` points, a float64 dump or a 3-column file all read "successfully" as float32 rows of any
width that divides the size, and give garbage detections. So the reader checks what a wrong layout
breaks: the size is a whole number of records, every value is finite, the intensity column lies in
its format's range (KITTI reflectance in [0, 1], nuScenes intensity in [0, 255]), the nuScenes ring
index is a whole number, and a minimum share of the points falls inside the model's point-cloud range.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["PointFormat", "POINT_FORMATS", "PointFileError", "read_point_file", "MIN_FRACTION_IN_RANGE"]

#: below this share of points inside the point-cloud range a file is refused as not a scan of this
#: layout (a KITTI scan has about 40 % of its points in the usual [0, 70.4] x [-40, 40] x [-3, 1] m)
MIN_FRACTION_IN_RANGE = 0.05


class PointFileError(ValueError):
    """A points file that is not a scan of the expected layout; says what was expected and what came."""


@dataclass(frozen=True)
class PointFormat:
    name: str
    columns: tuple[str, ...]
    intensity_range: tuple[float, float]

    @property
    def record_bytes(self) -> int:
        return 4 * len(self.columns)

    def describe(self) -> str:
        return (f"{self.name} points: float32 {', '.join(self.columns)} ({self.record_bytes} bytes per point, "
                f"intensity in [{self.intensity_range[0]:g}, {self.intensity_range[1]:g}])")


POINT_FORMATS: dict[str, PointFormat] = {
    "kitti": PointFormat("kitti", ("x", "y", "z", "intensity"), (0.0, 1.0)),
    "nuscenes": PointFormat("nuscenes", ("x", "y", "z", "intensity", "ring"), (0.0, 255.0)),
}


def read_point_file(path: str | os.PathLike, point_format: str, num_features: int,
                    point_cloud_range: Sequence[float] | None = None,
                    min_fraction_in_range: float = MIN_FRACTION_IN_RANGE) -> np.ndarray:
    """A scan as the model's input ``(N, num_features)`` float32, or ``PointFileError``.

    kitti (4 columns) feeds a 4-feature model as is; nuscenes (5 columns) feeds a 5-feature model as
    x, y, z, intensity and a time lag of 0 (a single key-frame scan, as the nuScenes dataset builds it),
    the ring index being only checked.
    """
    if point_format not in POINT_FORMATS:
        raise PointFileError(f"--point-format: expected one of {sorted(POINT_FORMATS)}, got {point_format!r}")
    fmt = POINT_FORMATS[point_format]
    path = Path(path)
    if not path.is_file():
        raise PointFileError(f"points file not found: {path}")
    model_features = {"kitti": 4, "nuscenes": 5}[fmt.name]
    if num_features != model_features:
        raise PointFileError(f"{path}: --point-format {fmt.name} gives {model_features} features per point, "
                             f"but the model takes {num_features}; choose the format of its training data")
    size = path.stat().st_size
    if size == 0 or size % fmt.record_bytes:
        raise PointFileError(f"{path}: expected {fmt.describe()}, got {size} bytes "
                             f"({'empty' if size == 0 else f'not a multiple of {fmt.record_bytes}'})")
    raw = np.fromfile(path, dtype="<f4").reshape(-1, len(fmt.columns))
    finite = np.isfinite(raw).all(axis=1)
    if not finite.all():
        raise PointFileError(f"{path}: expected {fmt.describe()}, got {int((~finite).sum())} of {len(raw)} "
                             "points with NaN or inf values (float64 data, or another layout?)")
    lo, hi = fmt.intensity_range
    intensity = raw[:, 3]
    if intensity.min() < lo or intensity.max() > hi:
        raise PointFileError(f"{path}: expected {fmt.describe()}, got intensity values in "
                             f"[{intensity.min():.4g}, {intensity.max():.4g}] (another layout or column count?)")
    if fmt.name == "nuscenes":
        ring = raw[:, 4]
        if (ring < 0).any() or (ring != np.round(ring)).any():
            raise PointFileError(f"{path}: expected {fmt.describe()}, got a ring column that is not made of "
                                 "whole numbers >= 0 (another layout or column count?)")
    if point_cloud_range is not None:
        pcr = np.asarray(point_cloud_range, dtype=np.float64)
        inside = np.all((raw[:, :3] >= pcr[:3]) & (raw[:, :3] < pcr[3:]), axis=1).mean()
        if inside < min_fraction_in_range:
            raise PointFileError(f"{path}: expected {fmt.describe()} of a scan in the model's point-cloud range "
                                 f"{pcr.tolist()}, got {100 * inside:.1f} % of the points inside it (at least "
                                 f"{100 * min_fraction_in_range:g} % expected: another layout or frame?)")
    if fmt.name == "nuscenes":
        out = raw.copy()
        out[:, 4] = 0.0  # time lag of the key-frame scan itself
        return out
    return raw
