"""The official KITTI 3D object detection metric, on the CPU.

This reproduces the evaluation that SECOND, OpenPCDet and mmdetection3d ship as
``kitti_object_eval_python`` (itself a port of the C++ devkit's ``evaluate_object``): average
precision of the ``bbox`` (2D image box), ``bev`` (bird's-eye view), ``3d`` and ``aos`` (average
orientation similarity) metrics, at 11 and at 40 recall positions, for the easy / moderate / hard
difficulty levels. The procedure, and every rule in it that decides the numbers:

* **Difficulty.** A ground-truth (GT) object takes part at a level unless its occlusion or
  truncation is above that level's limit (0/1/2 and 0.15/0.30/0.50) or its 2D box height is at
  most the minimum (40/25/25 px). A detection whose 2D box is strictly lower than the minimum is
  *ignored* (neither true nor false positive), **whatever its class**. Heights are float64.
* **Neighbour classes.** Van GT is ignored for Car and Person_sitting GT for Pedestrian: a
  detection matched to it counts as nothing. Any other class (Truck for Car, ...) is simply not
  there, so a Car detection on a Truck is a false positive. Class names compare case-insensitively.
* **Matching** is greedy, GT by GT in file order, with overlap strictly greater than the class's
  minimum (Car 0.7, Pedestrian 0.5, Cyclist 0.5; the "loose" set relaxes ``bev`` and ``3d`` to
  0.5 / 0.25 / 0.25).
* **Score thresholds.** A first pass matches each GT to the highest-scoring overlapping
  detection; the scores of the true positives, sorted, are thinned to at most 41 thresholds, one
  per recall step of 1/40 *of the valid GT count*. The second pass, at each threshold, matches each
  GT to the unassigned detection with the largest overlap (a non-ignored detection is preferred to
  an ignored one) and counts TP / FP / FN. The i-th precision value is the one at the i-th
  threshold, so a set with few GT objects has few thresholds: 10 perfectly detected GT give
  precision 1 at positions 0…9 and 0 beyond, i.e. 9/40 = 22.5 AP at R40 and 3/11 = 27.27 at R11.
* **AP.** Precision is made monotone from the right; R11 averages positions 0, 4, …, 40 (/11),
  R40 positions 1…40 (/40). AOS replaces each TP by ``(1 + cos(Δalpha)) / 2``.
* **DontCare** regions: for the 2D metric only, an unmatched detection whose box lies more than
  the minimum overlap inside a DontCare box (intersection over the *detection's* area) is not a FP.
* AOS is reported only when detections carry an orientation: like the reference, if the first
  detection of the first frame that has any has ``alpha == -10``, the ``aos`` values are ``None``.

Overlaps are exact in float64: rotated rectangles in the camera's ground plane (x, z) for ``bev``;
that area times the vertical overlap for ``3d`` (boxes' ``location`` is the bottom centre, camera y
points down). The reference computes the rotated overlap in float32 on a GPU; the C++ devkit in
double precision. Results agree unless an overlap lies within ~1e-6 of a threshold.

Frames without GT, without detections, or without either are legal anywhere in the list.

Kernels are numba ``njit(parallel=True, cache=True)``, compiled (or loaded from the cache) on first
use: the overlaps in parallel over frames, then every precision curve in parallel over curves.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from os import PathLike
from pathlib import Path

import numpy as np

from .labels import KittiLabels, read_label_file, read_result_file

__all__ = [
    "evaluate",
    "evaluate_labels",
    "read_frame_ids",
    "KITTI_CLASSES",
    "MIN_OVERLAPS",
    "DIFFICULTIES",
    "METRICS",
]

#: Classes the official evaluation knows, in its order.
KITTI_CLASSES = ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck")
DIFFICULTIES = ("easy", "moderate", "hard")
METRICS = ("bbox", "bev", "3d", "aos")

#: Minimum overlaps ``{set: {class: (bbox, bev, 3d)}}``; "strict" is the official one quoted in
#: papers, "loose" the relaxed set that OpenPCDet prints second.
MIN_OVERLAPS = {
    "strict": {"Car": (0.7, 0.7, 0.7), "Pedestrian": (0.5, 0.5, 0.5), "Cyclist": (0.5, 0.5, 0.5),
               "Van": (0.7, 0.7, 0.7), "Person_sitting": (0.5, 0.5, 0.5), "Truck": (0.7, 0.7, 0.7)},
    "loose": {"Car": (0.7, 0.5, 0.5), "Pedestrian": (0.5, 0.25, 0.25), "Cyclist": (0.5, 0.25, 0.25),
              "Van": (0.7, 0.5, 0.5), "Person_sitting": (0.5, 0.25, 0.25), "Truck": (0.5, 0.5, 0.5)},
}

_MIN_HEIGHT = (40.0, 25.0, 25.0)
_MAX_OCCLUSION = (0, 1, 2)
_MAX_TRUNCATION = (0.15, 0.3, 0.5)
#: Neighbour class whose GT is ignored (not missed, not matched) for a class.
_NEIGHBOUR = {"car": "van", "pedestrian": "person_sitting"}
_N_SAMPLE_PTS = 41

_BBOX, _BEV, _3D = 0, 1, 2


# ----------------------------------------------------------------------------------------------
# kernels (numba is imported, and the kernels compiled or loaded from cache, on first use)

_KERNELS = None


def _kernels():
    global _KERNELS
    if _KERNELS is None:
        from . import _metric_kernels

        _KERNELS = _metric_kernels
    return _KERNELS


# ----------------------------------------------------------------------------------------------
# data preparation


class _Flat:
    """All frames' objects concatenated, with ``off[f]:off[f + 1]`` the rows of frame ``f``."""

    def __init__(self, frames: Sequence[KittiLabels]):
        self.off = np.zeros(len(frames) + 1, dtype=np.int64)
        self.off[1:] = np.cumsum([len(f) for f in frames])
        cat = KittiLabels.concatenate(list(frames))
        # lower-case through the few distinct names rather than every object
        uniq, inverse = np.unique(cat.type.astype(str), return_inverse=True)
        self.names = np.char.lower(uniq)[inverse.reshape(-1)] if len(cat) else np.zeros(0, dtype="<U1")
        self.exact_names = cat.type
        self.labels = cat
        self.height = cat.bbox[:, 3] - cat.bbox[:, 1]  # float64
        # camera box as the overlap kernels take it: x, y, z, l, h, w, ry
        d = cat.dimensions
        self.box = np.ascontiguousarray(
            np.concatenate([cat.location, d[:, 2:3], d[:, 0:1], d[:, 1:2], cat.rotation_y[:, None]],
                           axis=1), dtype=np.float64)


def _ignore_flags(gt: _Flat, dt: _Flat, cls: str, difficulty: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Per-object flags for one class and level: 0 counts, 1 ignored, -1 not part of the class."""
    name = cls.lower()
    same = gt.names == name
    neighbour = gt.names == _NEIGHBOUR[name] if name in _NEIGHBOUR else np.zeros_like(same)
    lab = gt.labels
    hard = ((lab.occluded > _MAX_OCCLUSION[difficulty]) | (lab.truncated > _MAX_TRUNCATION[difficulty])
            | (gt.height <= _MIN_HEIGHT[difficulty]))
    ign_gt = np.full(len(same), -1, dtype=np.int8)
    ign_gt[neighbour | (same & hard)] = 1
    ign_gt[same & ~hard] = 0
    ign_dt = np.where(np.abs(dt.height) < _MIN_HEIGHT[difficulty], 1,
                      np.where(dt.names == name, 0, -1)).astype(np.int8)
    return ign_gt, ign_dt, int((same & ~hard).sum())


def _compact(flags: np.ndarray, off: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame-local indices of the rows with ``flags != -1``, in order, and their per-frame offsets."""
    keep = np.nonzero(flags != -1)[0]
    frame = np.searchsorted(off, keep, side="right") - 1
    local = keep - off[frame]
    counts = np.bincount(frame, minlength=len(off) - 1)
    k_off = np.zeros(len(off), dtype=np.int64)
    k_off[1:] = np.cumsum(counts)
    return local.astype(np.int64), k_off


def _average_precision(prec: np.ndarray) -> tuple[float, float]:
    """R11 and R40 AP in percent from the 41 interpolated precision values (sequential sums)."""
    s11 = 0.0
    for i in range(0, _N_SAMPLE_PTS, 4):
        s11 = s11 + prec[i]
    s40 = 0.0
    for i in range(1, _N_SAMPLE_PTS):
        s40 = s40 + prec[i]
    return float(s11 / 11 * 100), float(s40 / 40 * 100)


# ----------------------------------------------------------------------------------------------
# evaluation


def evaluate_labels(
    gt_frames: Sequence[KittiLabels],
    dt_frames: Sequence[KittiLabels],
    classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
    *,
    loose: bool = False,
) -> dict:
    """The official KITTI metric on labels already in memory (see :func:`evaluate`).

    gt_frames: one :class:`KittiLabels` per frame, ground truth (DontCare included).
    dt_frames: one per frame, same order, detections (scores required).
    """
    gt_frames, dt_frames = list(gt_frames), list(dt_frames)
    if len(gt_frames) != len(dt_frames):
        raise ValueError(f"dt_frames: expected one entry per GT frame ({len(gt_frames)}), "
                         f"got {len(dt_frames)}")
    if not gt_frames:
        raise ValueError("gt_frames: expected at least one frame, got none")
    classes = _check_classes(classes)
    for f, d in enumerate(dt_frames):
        if not isinstance(d, KittiLabels):
            raise ValueError(f"dt_frames[{f}]: expected KittiLabels, got {type(d).__name__}")
        if len(d) and np.isnan(d.score).any():
            raise ValueError(f"dt_frames[{f}]: expected a score for every detection, got NaN")
    for f, g in enumerate(gt_frames):
        if not isinstance(g, KittiLabels):
            raise ValueError(f"gt_frames[{f}]: expected KittiLabels, got {type(g).__name__}")

    k = _kernels()
    gt, dt = _Flat(gt_frames), _Flat(dt_frames)
    _check_values(gt, "gt_frames", gt.exact_names != "DontCare")
    _check_values(dt, "dt_frames", np.ones(len(dt.names), dtype=bool))
    n_gt = np.diff(gt.off)
    n_dt = np.diff(dt.off)
    blk = np.zeros(len(gt_frames) + 1, dtype=np.int64)
    blk[1:] = np.cumsum(n_gt * n_dt)
    overlaps = np.zeros((3, blk[-1]))  # rows: bbox, bev, 3d
    k.frame_overlaps(gt.labels.bbox, gt.box, gt.off, dt.labels.bbox, dt.box, dt.off, blk,
                     overlaps[_BBOX], overlaps[_BEV], overlaps[_3D])

    dontcare = gt.exact_names == "DontCare"
    dc_boxes = np.ascontiguousarray(gt.labels.bbox[dontcare])
    dc_frame = np.searchsorted(gt.off, np.nonzero(dontcare)[0], side="right") - 1
    dc_off = np.zeros(len(gt_frames) + 1, dtype=np.int64)
    dc_off[1:] = np.cumsum(np.bincount(dc_frame, minlength=len(gt_frames)))

    compute_aos = False
    for d in dt_frames:
        if len(d):
            compute_aos = bool(d.alpha[0] != -10)
            break

    scores = np.ascontiguousarray(dt.labels.score)
    sets = ("strict", "loose") if loose else ("strict",)

    # (class, level) pairs: ignore flags and the compacted frame-local indices of what takes part
    pairs = [(cls, level) for cls in classes for level in range(len(DIFFICULTIES))]
    n_frames = len(gt_frames)
    ign_gt = np.empty((len(pairs), len(gt.names)), dtype=np.int8)
    ign_dt = np.empty((len(pairs), len(dt.names)), dtype=np.int8)
    num_valid = np.empty(len(pairs), dtype=np.int64)
    gi_off = np.empty((len(pairs), n_frames + 1), dtype=np.int64)
    di_off = np.empty((len(pairs), n_frames + 1), dtype=np.int64)
    gi_parts, di_parts = [], []
    for p, (cls, level) in enumerate(pairs):
        ign_gt[p], ign_dt[p], num_valid[p] = _ignore_flags(gt, dt, cls, level)
        gi, gi_off[p] = _compact(ign_gt[p], gt.off)
        di, di_off[p] = _compact(ign_dt[p], dt.off)
        gi_parts.append(gi)
        di_parts.append(di)
    gi_base = np.concatenate([[0], np.cumsum([len(x) for x in gi_parts])]).astype(np.int64)
    di_base = np.concatenate([[0], np.cumsum([len(x) for x in di_parts])]).astype(np.int64)

    # curves: a pair, a metric and a minimum overlap (the loose set shares most of the strict one's)
    curves: dict[tuple, int] = {}
    for p, (cls, _) in enumerate(pairs):
        for s in sets:
            for metric in (_BBOX, _BEV, _3D):
                curves.setdefault((p, metric, MIN_OVERLAPS[s][cls][metric]), len(curves))
    keys = list(curves)
    stats = np.zeros((len(keys), _N_SAMPLE_PTS, 4))
    n_thresholds = np.zeros(len(keys), dtype=np.int64)
    k.all_curves(
        overlaps, blk, gt.off, dt.off,
        np.concatenate(gi_parts).astype(np.int64), gi_off, np.concatenate(di_parts).astype(np.int64), di_off,
        gi_base, di_base, ign_gt, ign_dt, num_valid, scores, gt.labels.alpha, dt.labels.alpha,
        dt.labels.bbox, dc_boxes, dc_off,
        np.array([key[0] for key in keys], dtype=np.int64), np.array([key[1] for key in keys], dtype=np.int64),
        np.array([key[2] for key in keys], dtype=np.float64),
        np.array([key[1] == _BBOX and compute_aos for key in keys], dtype=np.bool_),
        _N_SAMPLE_PTS, stats, n_thresholds)
    if (n_thresholds > _N_SAMPLE_PTS).any():  # cannot happen (see thresholds_from_scores)
        raise AssertionError(f"{n_thresholds.max()} score thresholds, expected at most {_N_SAMPLE_PTS}")

    results = {s: {c: {m: {"R11": {}, "R40": {}} for m in METRICS} for c in classes} for s in sets}
    for p, (cls, level) in enumerate(pairs):
        level_name = DIFFICULTIES[level]
        for s in sets:
            for metric in (_BBOX, _BEV, _3D):
                c = curves[(p, metric, MIN_OVERLAPS[s][cls][metric])]
                with_aos = metric == _BBOX and compute_aos
                ap, aos = _curve_ap(stats[c, :n_thresholds[c]], with_aos)
                name = ("bbox", "bev", "3d")[metric]
                results[s][cls][name]["R11"][level_name] = ap[0]
                results[s][cls][name]["R40"][level_name] = ap[1]
                if metric == _BBOX:
                    results[s][cls]["aos"]["R11"][level_name] = aos[0]
                    results[s][cls]["aos"]["R40"][level_name] = aos[1]
    out = results["strict"]
    if loose:
        for cls in classes:
            out[cls]["loose"] = results["loose"][cls]
    return out


def _check_values(flat: _Flat, name: str, sized: np.ndarray) -> None:
    """Finite geometry everywhere, non-negative sizes where the object is not DontCare (whose
    label has -1 sizes by convention): the overlaps are meaningless otherwise."""
    lab = flat.labels
    for field, values in (("bbox", lab.bbox), ("location", lab.location), ("dimensions", lab.dimensions),
                          ("rotation_y", lab.rotation_y[:, None])):
        bad = ~np.isfinite(values).all(axis=1)
        if field == "dimensions":
            bad |= sized & (values < 0).any(axis=1)
        if bad.any():
            row = int(np.nonzero(bad)[0][0])
            f = int(np.searchsorted(flat.off, row, side="right") - 1)
            what = "finite values" + (" and sizes >= 0" if field == "dimensions" else "")
            raise ValueError(f"{name}[{f}].{field}: expected {what}, got {values[row].tolist()} "
                             f"for object {row - int(flat.off[f])} ({lab.type[row]})")


def _curve_ap(pr: np.ndarray, with_aos: bool) -> tuple[tuple, tuple]:
    """AP (R11, R40) and AOS from the summed ``tp, fp, fn, similarity`` at each threshold."""
    n_t = len(pr)
    prec = np.zeros(_N_SAMPLE_PTS)
    orient = np.zeros(_N_SAMPLE_PTS)
    denom = pr[:, 0] + pr[:, 1]
    # tp + fp == 0 at a threshold (every detection above it landed on ignored objects) makes
    # the reference divide 0 by 0; precision 0 is the value that keeps the curve a number.
    safe = np.where(denom > 0, denom, 1.0)
    prec[:n_t] = np.where(denom > 0, pr[:, 0] / safe, 0.0)
    orient[:n_t] = np.where(denom > 0, pr[:, 3] / safe, 0.0)
    for i in range(n_t):
        prec[i] = prec[i:n_t].max()
        orient[i] = orient[i:n_t].max()
    ap = _average_precision(prec)
    aos = _average_precision(orient) if with_aos else (None, None)
    return ap, aos


def _check_classes(classes) -> tuple[str, ...]:
    if isinstance(classes, str):
        classes = (classes,)
    classes = tuple(classes)
    if not classes:
        raise ValueError("classes: expected at least one class name, got none")
    for c in classes:
        if c not in KITTI_CLASSES:
            raise ValueError(f"classes: expected names from {KITTI_CLASSES}, got {c!r}")
    if len(set(classes)) != len(classes):
        raise ValueError(f"classes: expected distinct names, got {classes}")
    return classes


def read_frame_ids(path: str | PathLike) -> list[str]:
    """Frame ids from an ImageSets-style file (one id a line, blank lines skipped)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"frame id file not found: {path}")
    ids = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    for i, fid in enumerate(ids, start=1):
        if any(c.isspace() for c in fid) or "/" in fid:
            raise ValueError(f"{path}, line {i}: expected one frame id, got {fid!r}")
    return ids


def _normalise_ids(frame_ids: Iterable[str | int]) -> list[str]:
    out = []
    for fid in frame_ids:
        if isinstance(fid, (int, np.integer)) and not isinstance(fid, bool):
            if fid < 0:
                raise ValueError(f"frame_ids: expected non-negative integers or id strings, got {fid}")
            out.append(f"{int(fid):06d}")
        elif isinstance(fid, str) and fid and not any(c.isspace() for c in fid):
            out.append(fid)
        else:
            raise ValueError(f"frame_ids: expected id strings like '000008' or integers, got {fid!r}")
    return out


def evaluate(
    gt_label_dir: str | PathLike,
    result_dir: str | PathLike,
    frame_ids: Iterable[str | int] | str | PathLike | None = None,
    classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
    *,
    loose: bool = False,
) -> dict:
    """Evaluate KITTI result files against label files with the official KITTI metric.

    gt_label_dir: folder of ground-truth ``<id>.txt`` label files (15 fields a line).
    result_dir:   folder of ``<id>.txt`` result files (16 fields a line, the last the score); a
                  missing or empty file is a frame without detections.
    frame_ids:    ids to evaluate (strings such as ``"000008"``, integers, or the path of an
                  ImageSets file); ``None`` means every label file in ``gt_label_dir``. Every id must
                  have a label file.
    classes:      class names among :data:`KITTI_CLASSES`.
    loose:        also compute the loose overlap set (bev/3d at 0.5 for Car, 0.25 for
                  Pedestrian/Cyclist); it is returned under each class's ``"loose"`` key with the
                  same structure.

    Returns ``{class: {"bbox" | "bev" | "3d" | "aos": {"R11" | "R40": {"easy", "moderate",
    "hard"}}}}``, AP in percent (floats; ``aos`` values are ``None`` when the detections carry no
    orientation, i.e. ``alpha == -10``), at the strict (official) overlaps of :data:`MIN_OVERLAPS`.
    """
    gt_label_dir, result_dir = Path(gt_label_dir), Path(result_dir)
    if not gt_label_dir.is_dir():
        raise ValueError(f"gt_label_dir: expected a folder of KITTI label files, got {gt_label_dir}")
    if not result_dir.is_dir():
        raise ValueError(f"result_dir: expected a folder of KITTI result files, got {result_dir}")
    if frame_ids is None:
        ids = sorted(p.stem for p in gt_label_dir.glob("*.txt"))
        if not ids:
            raise ValueError(f"gt_label_dir: expected label files <id>.txt in {gt_label_dir}, found none")
    elif isinstance(frame_ids, (str, PathLike)):
        if not Path(frame_ids).is_file():
            raise ValueError(f"frame_ids: expected ids or the path of an ImageSets file, got "
                             f"{str(frame_ids)!r}, which is no file (one id goes in a list)")
        ids = read_frame_ids(frame_ids)
    else:
        ids = _normalise_ids(frame_ids)
    if not ids:
        raise ValueError("frame_ids: expected at least one frame id, got none")
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise ValueError(f"frame_ids: expected distinct ids, got {dup!r} twice")
    missing = [i for i in ids if not (gt_label_dir / f"{i}.txt").is_file()]
    if missing:
        raise ValueError(f"frame_ids: {len(missing)} id(s) have no label file in {gt_label_dir}, "
                         f"e.g. {missing[0]!r}")
    gt = [read_label_file(gt_label_dir / f"{i}.txt") for i in ids]
    dt = [read_result_file(result_dir / f"{i}.txt") for i in ids]
    return evaluate_labels(gt, dt, classes, loose=loose)
