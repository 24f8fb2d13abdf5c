"""KITTI label and result files: parsing into column arrays, and formatting lines for writing.

A KITTI label line has 15 whitespace-separated fields, a result (detection) line a 16th, the score::

    type truncated occluded alpha  left top right bottom  h w l  x y z  rotation_y  [score]

All geometry is in the rectified camera-2 frame (x right, y down, z forward; ``location`` is the
centre of the box's *bottom* face; ``dimensions`` are written height, width, length). The devkit
writes label files with two decimals (``%.2f``) and the occlusion level as an integer.

The parsed form is :class:`KittiLabels`, one numpy array per field, so a frame's objects can be
filtered by a boolean mask in one step (``labels[labels.type == "Car"]``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from itertools import chain
from os import PathLike
from pathlib import Path

import numpy as np

__all__ = [
    "KittiLabels",
    "parse_label_line",
    "parse_label_lines",
    "read_label_file",
    "read_result_file",
    "format_label_line",
    "format_label_lines",
    "LABEL_FIELDS",
    "RESULT_FIELDS",
]

LABEL_FIELDS = 15
RESULT_FIELDS = 16


@dataclass(frozen=True)
class KittiLabels:
    """The objects of one KITTI label or result file, as column arrays of length ``n``.

    type:       (n,) str (``<U`` dtype), e.g. ``"Car"``, ``"DontCare"``
    truncated:  (n,) float64, 0 (fully inside the image) … 1 (leaving it); -1 for DontCare
    occluded:   (n,) int64, 0 visible, 1 partly, 2 largely occluded, 3 unknown; -1 for DontCare
    alpha:      (n,) float64, observation angle in [-pi, pi]; -10 for DontCare
    bbox:       (n, 4) float64, 2D box in image pixels ``left, top, right, bottom``
    dimensions: (n, 3) float64, ``h, w, l`` in metres, in the file's order
    location:   (n, 3) float64, bottom-face centre ``x, y, z`` in the rectified camera frame
    rotation_y: (n,) float64, yaw around the camera y axis in [-pi, pi]
    score:      (n,) float64 detection confidence; NaN on lines that have no score (ground truth)
    """

    type: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    dimensions: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.type)
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, np.ndarray) or value.shape[:1] != (n,):
                raise ValueError(f"KittiLabels.{f.name}: expected an array with first dimension {n}, "
                                 f"got {getattr(value, 'shape', type(value).__name__)}")
        for name, width in (("bbox", 4), ("dimensions", 3), ("location", 3)):
            if getattr(self, name).shape != (n, width):
                raise ValueError(f"KittiLabels.{name}: expected shape ({n}, {width}), "
                                 f"got {getattr(self, name).shape}")

    def __len__(self) -> int:
        return len(self.type)

    def __getitem__(self, index) -> KittiLabels:
        """Select objects by a boolean mask, an index array or a slice (always a ``KittiLabels``)."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return KittiLabels(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @property
    def has_score(self) -> np.ndarray:
        """(n,) bool: which objects came from a 16-field (result) line."""
        return ~np.isnan(self.score)

    @classmethod
    def empty(cls) -> KittiLabels:
        return cls(
            type=np.zeros(0, dtype="<U1"),
            truncated=np.zeros(0),
            occluded=np.zeros(0, dtype=np.int64),
            alpha=np.zeros(0),
            bbox=np.zeros((0, 4)),
            dimensions=np.zeros((0, 3)),
            location=np.zeros((0, 3)),
            rotation_y=np.zeros(0),
            score=np.zeros(0),
        )

    @classmethod
    def concatenate(cls, parts: Sequence[KittiLabels]) -> KittiLabels:
        if not parts:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                      for f in fields(cls)})


def _where(source: str | PathLike | None, line_no: int | None) -> str:
    src = "<string>" if source is None else str(source)
    return f"{src}, line {line_no}" if line_no is not None else src


def _number(token: str, what: str, source, line_no) -> float:
    try:
        value = float(token)
    except ValueError:
        raise ValueError(f"{_where(source, line_no)}: {what}: expected a number, got {token!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{_where(source, line_no)}: {what}: expected a finite number, got {token!r}")
    return value


_NUMERIC_NAMES = ("truncated", "occluded", "alpha", "bbox left", "bbox top", "bbox right",
                  "bbox bottom", "height", "width", "length", "x", "y", "z", "rotation_y", "score")


def parse_label_line(line: str, *, source: str | PathLike | None = None, line_no: int | None = None,
                     require_score: bool = False) -> tuple:
    """Parse one label (15 fields) or result (16 fields) line.

    Returns ``(type, truncated, occluded, alpha, bbox(4), dims_hwl(3), location(3), rotation_y,
    score)`` as Python values (``score`` NaN when absent). ``source`` and ``line_no`` only name the
    place in error messages. With ``require_score`` a 15-field line is an error.
    """
    tokens = line.split()
    allowed = (RESULT_FIELDS,) if require_score else (LABEL_FIELDS, RESULT_FIELDS)
    if len(tokens) not in allowed:
        want = " or ".join(str(a) for a in allowed)
        raise ValueError(f"{_where(source, line_no)}: expected {want} fields "
                         f"(type truncated occluded alpha bbox(4) h w l x y z rotation_y"
                         f"{' score' if require_score else ' [score]'}), got {len(tokens)}: {line.strip()!r}")
    # a 15-field line has no score: zip stops at the last token
    values = [_number(tok, name, source, line_no)
              for tok, name in zip(tokens[1:], _NUMERIC_NAMES, strict=False)]
    occluded = values[1]
    if occluded != int(occluded):
        raise ValueError(f"{_where(source, line_no)}: occluded: expected an integer, got {tokens[2]!r}")
    score = values[14] if len(values) == 15 else math.nan
    return (tokens[0], values[0], int(occluded), values[2], values[3:7], values[7:10], values[10:13],
            values[13], score)


def parse_label_lines(lines: Sequence[str], *, source: str | PathLike | None = None,
                      require_score: bool = False) -> KittiLabels:
    """Parse the lines of one file (blank lines are skipped; line numbers count from 1)."""
    fast = _parse_uniform(lines, require_score)
    if fast is not None:
        return fast
    # Slow path: line by line, so that the first bad line is named in the error.
    rows = []
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        rows.append(parse_label_line(line, source=source, line_no=i, require_score=require_score))
    if not rows:
        return KittiLabels.empty()
    types, trunc, occ, alpha, bbox, dims, loc, ry, score = zip(*rows, strict=True)
    return KittiLabels(
        type=np.array(types, dtype=str),
        truncated=np.array(trunc, dtype=np.float64),
        occluded=np.array(occ, dtype=np.int64),
        alpha=np.array(alpha, dtype=np.float64),
        bbox=np.array(bbox, dtype=np.float64).reshape(-1, 4),
        dimensions=np.array(dims, dtype=np.float64).reshape(-1, 3),
        location=np.array(loc, dtype=np.float64).reshape(-1, 3),
        rotation_y=np.array(ry, dtype=np.float64),
        score=np.array(score, dtype=np.float64),
    )


def _parse_uniform(lines: Sequence[str], require_score: bool) -> KittiLabels | None:
    """Vectorised parse of a well-formed file (every line the same field count, all numbers
    finite, integer occlusion); ``None`` whenever anything is off, so that the caller's line-by-line
    parser finds and names the problem. Evaluating the 3769-frame val split reads 7538 files."""
    rows = [t for t in (ln.split() for ln in lines) if t]
    if not rows:
        return KittiLabels.empty()
    n = len(rows[0])
    if n not in ((RESULT_FIELDS,) if require_score else (LABEL_FIELDS, RESULT_FIELDS)):
        return None
    if any(len(t) != n for t in rows):
        return None
    try:
        nums = np.array(list(map(float, chain.from_iterable(t[1:] for t in rows)))).reshape(len(rows), n - 1)
    except ValueError:
        return None
    if not np.isfinite(nums).all() or (nums[:, 1] != np.floor(nums[:, 1])).any():
        return None
    return KittiLabels(
        type=np.array([t[0] for t in rows], dtype=str),
        truncated=nums[:, 0].copy(),
        occluded=nums[:, 1].astype(np.int64),
        alpha=nums[:, 2].copy(),
        bbox=nums[:, 3:7].copy(),
        dimensions=nums[:, 7:10].copy(),
        location=nums[:, 10:13].copy(),
        rotation_y=nums[:, 13].copy(),
        score=nums[:, 14].copy() if n == RESULT_FIELDS else np.full(len(rows), np.nan),
    )


def read_label_file(path: str | PathLike) -> KittiLabels:
    """Read a ground-truth label file (15 fields a line; 16-field lines are accepted, score kept).

    A missing ground-truth file is an error (``FileNotFoundError``); an empty file has no objects.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI label file not found: {path}")
    return parse_label_lines(path.read_text().splitlines(), source=path)


def read_result_file(path: str | PathLike) -> KittiLabels:
    """Read a detection result file (16 fields a line, the last the score).

    A missing or empty result file means the detector found nothing in that frame.
    """
    path = Path(path)
    if not path.exists():
        return KittiLabels.empty()
    if not path.is_file():
        raise ValueError(f"{path}: expected a KITTI result file, got a directory or special file")
    return parse_label_lines(path.read_text().splitlines(), source=path, require_score=True)


def format_label_line(type_: str, truncated: float, occluded: int, alpha: float, bbox, dimensions,
                      location, rotation_y: float, score: float | None = None, *,
                      precision: int = 2) -> str:
    """One label or result line, as the devkit writes it (no trailing newline).

    Every float field is written with ``precision`` decimals (the devkit's ``%.2f``); ``occluded``
    as an integer; the score, when given, with at least 4 decimals so that close confidences do
    not collapse into ties that would change the ranking the metric sees.
    """
    if not isinstance(type_, str) or not type_ or any(c.isspace() for c in type_):
        raise ValueError(f"type_: expected a non-empty class name without whitespace, got {type_!r}")
    bbox, dimensions, location = (np.asarray(v, dtype=np.float64).reshape(-1)
                                  for v in (bbox, dimensions, location))
    for name, arr, n in (("bbox", bbox, 4), ("dimensions", dimensions, 3), ("location", location, 3)):
        if arr.shape != (n,):
            raise ValueError(f"{name}: expected {n} values, got {arr.shape[0]}")
    nums = [truncated, alpha, *bbox, *dimensions, *location, rotation_y]
    if score is not None:
        nums.append(score)
    if not all(math.isfinite(float(v)) for v in nums):
        raise ValueError(f"expected finite values for object {type_!r}, got {nums}")
    f = f"{{:.{precision}f}}"
    parts = [type_, f.format(float(truncated)), str(int(occluded)), f.format(float(alpha))]
    parts += [f.format(float(v)) for v in (*bbox, *dimensions, *location)]
    parts.append(f.format(float(rotation_y)))
    if score is not None:
        parts.append(f"{{:.{max(precision, 4)}f}}".format(float(score)))
    return " ".join(parts)


def format_label_lines(labels: KittiLabels, *, precision: int = 2) -> list[str]:
    """Lines for every object of ``labels`` (scores written where present)."""
    out = []
    for i in range(len(labels)):
        s = labels.score[i]
        out.append(format_label_line(
            str(labels.type[i]), labels.truncated[i], int(labels.occluded[i]), labels.alpha[i],
            labels.bbox[i], labels.dimensions[i], labels.location[i], labels.rotation_y[i],
            None if np.isnan(s) else float(s), precision=precision))
    return out
