"""The nuScenes detection metric (mAP, TP errors, NDS) of the official devkit's ``detection_cvpr_2019``.

Same algorithm, step for step, as ``nuscenes.eval.detection`` (``loaders.filter_eval_boxes``,
``algo.accumulate`` / ``calc_ap`` / ``calc_tp``, ``data_classes.DetectionMetrics``), vectorised:

- Boxes farther from the ego vehicle (xy distance of the centre) than the class range are dropped,
  then GT boxes with ``num_pts == 0``, then bicycles and motorcycles (GT and predictions) whose
  centre lies inside a bicycle rack of the same sample.
- Per class, predictions of all samples are sorted by score, highest first; equal scores keep the
  devkit's order, ``sorted((score, index))[::-1]``: the later box in submission order (sample order,
  then list order) goes first. Each one takes the nearest free GT of its sample (the first on equal
  distances) when the xy centre distance is strictly below the threshold (0.5, 1, 2, 4 m).
- Precision/recall resampled on 101 recall points with ``np.interp``; AP is the mean of
  ``max(precision - 0.1, 0) / 0.9`` above recall 0.1; TP errors (ATE, ASE, AOE — π-periodic for
  barriers —, AVE, AAE) at 2 m are cumulative means interpolated on the confidence curve, averaged
  from recall 0.1 to the highest recall reached (1.0 when below). Cones have no AOE/AVE/AAE and
  barriers no AVE/AAE (NaN, skipped in the class mean). NDS = (5 mAP + Σ (1 − min(1, error))) / 10.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._geometry import quaternion_to_matrix, quaternion_yaw
from .constants import ATTRIBUTE_NAMES, DETECTION_NAMES

__all__ = ["CVPR_2019", "TP_METRICS", "DetectionConfig", "evaluate", "evaluate_split", "load_json_boxes"]

TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
_NELEM = 101


@dataclass(frozen=True)
class DetectionConfig:
    """The devkit's ``DetectionConfig`` (centre distance is the only matching function it defines)."""

    class_range: Mapping[str, float]
    dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: int = 5

    def __post_init__(self) -> None:
        unknown = set(self.class_range) - set(DETECTION_NAMES)
        if unknown or not self.class_range:
            raise ValueError(f"class_range: expected ranges for classes among {list(DETECTION_NAMES)}, "
                             f"got {dict(self.class_range)}")
        if self.dist_th_tp not in self.dist_ths:
            raise ValueError(f"dist_th_tp: expected one of dist_ths {self.dist_ths}, got {self.dist_th_tp}")
        if not 0 <= self.min_precision < 1 or not 0 <= self.min_recall <= 1:
            raise ValueError(f"min_precision/min_recall: expected 0 <= p < 1 and 0 <= r <= 1, "
                             f"got {self.min_precision}, {self.min_recall}")

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.class_range)

    def serialize(self) -> dict:
        return {"class_range": dict(self.class_range), "dist_fcn": "center_distance",
                "dist_ths": list(self.dist_ths), "dist_th_tp": self.dist_th_tp,
                "min_recall": self.min_recall, "min_precision": self.min_precision,
                "max_boxes_per_sample": self.max_boxes_per_sample, "mean_ap_weight": self.mean_ap_weight}


#: ``configs/detection_cvpr_2019.json`` of the devkit (the leaderboard's configuration).
CVPR_2019 = DetectionConfig(class_range={
    "car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50,
    "pedestrian": 40, "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30,
})

_NAME_INDEX = {name: i for i, name in enumerate(DETECTION_NAMES)}
_ATTR_INDEX = {"": -1} | {name: i for i, name in enumerate(ATTRIBUTE_NAMES)}


# ---------------------------------------------------------------------------------------------- boxes
@dataclass
class _Boxes:
    """All boxes of one side (GT or predictions) as flat arrays, in submission order."""

    sample: np.ndarray       # (n,) int64 sample id (GT order of the tokens)
    translation: np.ndarray  # (n, 3) float64
    size: np.ndarray         # (n, 3) float64 (w, l, h)
    yaw: np.ndarray          # (n,) float64, the devkit's quaternion_yaw
    velocity: np.ndarray     # (n, 2) float64, NaN allowed
    name: np.ndarray         # (n,) int64 index into DETECTION_NAMES
    score: np.ndarray        # (n,) float64
    attr: np.ndarray         # (n,) int64 index into ATTRIBUTE_NAMES, -1 for ''
    num_pts: np.ndarray      # (n,) int64, -1 when not given
    ego_translation: np.ndarray | None = field(default=None)  # (n, 3) when every box gave one

    def select(self, keep: np.ndarray) -> _Boxes:
        return _Boxes(*(None if v is None else v[keep] for v in (
            self.sample, self.translation, self.size, self.yaw, self.velocity, self.name, self.score,
            self.attr, self.num_pts, self.ego_translation)))


def _is_number_type(t: type) -> bool:
    """A JSON number (or a numpy one, from the Python API); never a bool or a string."""
    return issubclass(t, (int, float, np.integer, np.floating)) and not issubclass(t, (bool, np.bool_))


def _is_count_type(t: type) -> bool:
    return issubclass(t, (int, np.integer)) and not issubclass(t, (bool, np.bool_))


def _bad(what: str, token: str, i: int, key: str, expected: str, got: Any) -> ValueError:
    shown = repr(got)
    if len(shown) > 80:
        shown = shown[:77] + "..."
    return ValueError(f"{what}: sample {token!r} box #{i}: field {key!r}: expected {expected}, got {shown}")


def _check_box(what: str, token: str, i: int, box: Any, is_gt: bool) -> None:
    """Slow, precise validation of one box; called to explain a failure of the fast path."""
    if not isinstance(box, Mapping):
        raise ValueError(f"{what}: sample {token!r} box #{i}: expected an object, got {type(box).__name__}")

    def numbers(key: str, n: int, finite: bool = True, positive: bool = False) -> None:
        v = box.get(key, "missing")
        ok = isinstance(v, (list, tuple)) and len(v) == n and all(_is_number_type(type(x)) for x in v)
        if ok and finite:
            ok = all(math.isfinite(x) for x in v)
        if ok and positive:
            ok = all(x > 0 for x in v)
        if not ok:
            kind = "positive " if positive else ("finite " if finite else "")
            raise _bad(what, token, i, key, f"a list of {n} {kind}numbers", v)

    numbers("translation", 3)
    numbers("size", 3, positive=True)
    numbers("rotation", 4)
    if not any(box["rotation"]):
        raise _bad(what, token, i, "rotation", "a non-zero quaternion [w, x, y, z]", box["rotation"])
    numbers("velocity", 2, finite=False)
    name = box.get("detection_name")
    if not isinstance(name, str) or name not in _NAME_INDEX:
        raise _bad(what, token, i, "detection_name", f"one of {list(DETECTION_NAMES)}", name)
    attr = box.get("attribute_name", "missing")
    if not isinstance(attr, str) or attr not in _ATTR_INDEX:
        raise _bad(what, token, i, "attribute_name", f"'' or one of {list(ATTRIBUTE_NAMES)}",
                   box.get("attribute_name", "missing"))
    score = box.get("detection_score", -1.0 if is_gt else "missing")
    if not _is_number_type(type(score)) or not math.isfinite(score):
        raise _bad(what, token, i, "detection_score", "a finite number", score)
    if "num_pts" in box and not _is_count_type(type(box["num_pts"])):
        raise _bad(what, token, i, "num_pts", "an integer", box["num_pts"])
    if "ego_translation" in box:
        numbers("ego_translation", 3)


def _parse(what: str, mapping: Mapping[str, Sequence[Mapping]], sample_ids: Mapping[str, int],
           is_gt: bool, max_boxes: int) -> _Boxes:
    tokens: list[int] = []
    trans, size, rot, vel, names, scores, attrs, pts, ego = [], [], [], [], [], [], [], [], []
    # JSON types seen in the numeric fields: numpy would quietly turn "0.95" into 0.95 and true into 1.0
    number_types: set[type] = set()
    count_types: set[type] = set()
    all_ego = True
    for token, boxes in mapping.items():
        if not isinstance(boxes, (list, tuple)):
            raise ValueError(f"{what}: sample {token!r}: expected a list of boxes, "
                             f"got {type(boxes).__name__}")
        if len(boxes) > max_boxes:
            raise ValueError(f"{what}: sample {token!r}: {len(boxes)} boxes, but at most {max_boxes} per "
                             "sample are allowed (keep the highest-scoring ones)")
        sid = sample_ids[token]
        try:
            for box in boxes:
                trans.append(box["translation"])
                size.append(box["size"])
                rot.append(box["rotation"])
                vel.append(box["velocity"])
                names.append(_NAME_INDEX[box["detection_name"]])
                attrs.append(_ATTR_INDEX[box["attribute_name"]])
                scores.append(box["detection_score"] if not is_gt else box.get("detection_score", -1.0))
                pts.append(box.get("num_pts", -1))
                number_types.update(map(type, box["translation"]), map(type, box["size"]),
                                    map(type, box["rotation"]), map(type, box["velocity"]))
                number_types.add(type(scores[-1]))
                count_types.add(type(pts[-1]))
                e = box.get("ego_translation")
                if e is None:
                    all_ego = False
                else:
                    number_types.update(map(type, e))
                    ego.append(e)
        except (KeyError, TypeError):
            for i, box in enumerate(boxes):
                _check_box(what, token, i, box, is_gt)
            raise
        tokens.extend([sid] * len(boxes))
    n = len(tokens)
    try:
        if not all(map(_is_number_type, number_types)) or not all(map(_is_count_type, count_types)):
            raise ValueError
        out = _Boxes(
            sample=np.asarray(tokens, dtype=np.int64),
            translation=np.asarray(trans, dtype=np.float64).reshape(n, 3),
            size=np.asarray(size, dtype=np.float64).reshape(n, 3),
            yaw=np.zeros(n),
            velocity=np.asarray(vel, dtype=np.float64).reshape(n, 2),
            name=np.asarray(names, dtype=np.int64),
            score=np.asarray(scores, dtype=np.float64),
            attr=np.asarray(attrs, dtype=np.int64),
            num_pts=np.asarray(pts, dtype=np.int64),
            ego_translation=np.asarray(ego, dtype=np.float64).reshape(n, 3) if all_ego and n else None,
        )
        rotation = np.asarray(rot, dtype=np.float64).reshape(n, 4)
        ok = (np.isfinite(out.translation).all() and (out.size > 0).all() and np.isfinite(out.size).all()
              and np.isfinite(rotation).all() and np.isfinite(out.score).all()
              and (np.abs(rotation).sum(axis=1) > 0).all()
              and (out.ego_translation is None or np.isfinite(out.ego_translation).all()))
        if not ok:
            raise ValueError
    except (ValueError, TypeError):
        for token, boxes in mapping.items():
            for i, box in enumerate(boxes):
                _check_box(what, token, i, box, is_gt)
        raise
    out.yaw = quaternion_yaw(rotation) if n else np.zeros(0)
    return out


def _unwrap(data: Any, what: str) -> tuple[Mapping, Mapping | None, Mapping | None]:
    """(boxes per sample, ego_positions, bike_racks) from a plain mapping or a ``{"results": ...}`` file."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{what}: expected a mapping of sample tokens to box lists, "
                         f"got {type(data).__name__}")
    if isinstance(data.get("results"), Mapping):
        return data["results"], data.get("ego_positions"), data.get("bike_racks")
    return data, None, None


# --------------------------------------------------------------------------------------------- filters
def _ego_distance(boxes: _Boxes, ego_xyz: np.ndarray, has_ego: np.ndarray, what: str,
                  tokens: Sequence[str]) -> np.ndarray:
    """xy distance of each box centre from its sample's ego position (the devkit's ``ego_dist``)."""
    if boxes.sample.size == 0:
        return np.zeros(0)
    known = has_ego[boxes.sample]
    if known.all():
        rel = boxes.translation - ego_xyz[boxes.sample]
    elif boxes.ego_translation is not None:
        rel = np.where(known[:, None], boxes.translation - ego_xyz[boxes.sample], boxes.ego_translation)
    else:
        bad = tokens[int(boxes.sample[np.flatnonzero(~known)[0]])]
        raise ValueError(f"{what}: sample {bad!r}: no ego position to measure the class ranges from; give "
                         "'ego_translation' in its GT boxes, or ego_positions={token: [x, y, z]}")
    return np.sqrt(np.sum(rel[:, :2] ** 2, axis=1))


def _in_bike_rack(boxes: _Boxes, racks: Mapping[int, np.ndarray]) -> np.ndarray:
    """(n,) whether a bicycle/motorcycle centre lies inside (boundary included) a rack of its sample."""
    out = np.zeros(boxes.sample.shape[0], dtype=bool)
    cyc = np.isin(boxes.name, [_NAME_INDEX["bicycle"], _NAME_INDEX["motorcycle"]])
    for idx in np.flatnonzero(cyc):
        corners = racks.get(int(boxes.sample[idx]))
        if corners is None:
            continue
        v = boxes.translation[idx][None, :] - corners[:, 0]           # (K, 3) relative to corner 0
        hit = np.ones(corners.shape[0], dtype=bool)
        for axis in (4, 1, 3):                                         # the devkit's p_x, p_y, p_z
            edge = corners[:, axis] - corners[:, 0]
            proj = np.sum(edge * v, axis=1)
            hit &= (proj >= 0) & (proj <= np.sum(edge * edge, axis=1))
        out[idx] = bool(hit.any())
    return out


def _rack_corners(racks: Sequence[Mapping], where: str) -> np.ndarray:
    """(K, 8, 3) corners of racks given as {translation, size [w, l, h], rotation}, devkit corner order."""
    t = np.asarray([r["translation"] for r in racks], dtype=np.float64).reshape(-1, 3)
    s = np.asarray([r["size"] for r in racks], dtype=np.float64).reshape(-1, 3)
    q = np.asarray([r["rotation"] for r in racks], dtype=np.float64).reshape(-1, 4)
    if not (np.isfinite(t).all() and np.isfinite(s).all() and np.isfinite(q).all()):
        raise ValueError(f"bike_racks[{where!r}]: expected finite translation, size and rotation")
    w, l, h = s[:, 0:1], s[:, 1:2], s[:, 2:3]
    x = l / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1])
    y = w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    z = h / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    local = np.stack([x, y, z], axis=1)                                # (K, 3, 8)
    world = quaternion_to_matrix(q) @ local + t[:, :, None]
    return np.transpose(world, (0, 2, 1))                              # (K, 8, 3)


# ------------------------------------------------------------------------------------------ accumulate
def _cummean(x: np.ndarray) -> np.ndarray:
    if np.isnan(x).all():
        return np.ones(len(x))
    sums = np.nancumsum(x.astype(float))
    counts = np.cumsum(~np.isnan(x))
    return np.divide(sums, counts, out=np.zeros_like(sums), where=counts != 0)


def _no_predictions() -> dict[str, np.ndarray]:
    out = {"precision": np.zeros(_NELEM), "confidence": np.zeros(_NELEM)}
    out.update({m: np.ones(_NELEM) for m in TP_METRICS})
    return out


def _angle_diff(x: np.ndarray, y: np.ndarray, period: float) -> np.ndarray:
    diff = (x - y + period / 2) % period - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def _curves(match: np.ndarray, conf: np.ndarray, npos: int,
            errors: Mapping[str, np.ndarray] | None) -> dict[str, np.ndarray]:
    """The devkit's precision / confidence / TP-error curves from matches in score order."""
    is_tp = match >= 0
    if not is_tp.any():
        return _no_predictions()
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    rec_interp = np.linspace(0, 1, _NELEM)
    out = {"precision": np.interp(rec_interp, rec, prec, right=0),
           "confidence": np.interp(rec_interp, rec, conf, right=0)}
    if errors is not None:
        match_conf = conf[is_tp]
        for key, values in errors.items():
            tmp = _cummean(values)
            out[key] = np.interp(out["confidence"][::-1], match_conf[::-1], tmp[::-1])[::-1]
    return out


def _calc_ap(precision: np.ndarray, min_recall: float, min_precision: float) -> float:
    prec = np.copy(precision)[round(100 * min_recall) + 1:]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def _calc_tp(curves: Mapping[str, np.ndarray], min_recall: float, metric: str) -> float:
    first = round(100 * min_recall) + 1
    nonzero = np.nonzero(curves["confidence"])[0]
    last = nonzero[-1] if len(nonzero) else 0
    if last < first:
        return 1.0
    return float(np.mean(curves[metric][first:last + 1]))


# ---------------------------------------------------------------------------------------------- evaluate
def evaluate(gt: Mapping, predictions: Mapping, *, ego_positions: Mapping[str, Sequence[float]] | None = None,
             bike_racks: Mapping[str, Sequence[Mapping]] | None = None,
             config: DetectionConfig = CVPR_2019) -> dict:
    """nuScenes detection metrics of ``predictions`` against ``gt``, as the devkit computes them.

    gt:          {sample_token: [box, ...]} in the submission layout — ``translation`` (global x, y, z),
                 ``size`` [w, l, h], ``rotation`` [w, x, y, z], ``velocity`` [vx, vy] (NaN allowed),
                 ``detection_name``, ``attribute_name`` ('' for none) — plus optional ``num_pts``
                 (LiDAR + radar points; 0 drops the box, absent keeps it) and ``ego_translation``
                 (centre minus ego position). Or ``{"results": ..., "ego_positions": ...,
                 "bike_racks": ...}`` as :func:`ground_truth_from_tables` writes it.
    predictions: the same layout with ``detection_score``; or a full submission ``{"meta", "results"}``.
                 Every GT sample must be present (possibly with no box), and no other; at most
                 ``config.max_boxes_per_sample`` boxes per sample.
    ego_positions: {token: [x, y, z]} global ego position of each sample's LIDAR_TOP key frame, for the
                 class ranges; taken from the GT file, else derived from GT ``ego_translation``.
    bike_racks:  {token: [{translation, size, rotation}, ...]}: global ``static_object.bicycle_rack``
                 boxes; bicycles and motorcycles with their centre inside one are not evaluated.

    Returns the devkit's ``DetectionMetrics.serialize()`` layout: ``label_aps`` {class: {"0.5": ap, ...}},
    ``mean_dist_aps``, ``mean_ap``, ``label_tp_errors``, ``tp_errors``, ``tp_scores``, ``nd_score``,
    ``eval_time`` (s) and ``cfg``; fractions in [0, 1], undefined TP errors NaN.
    """
    start = time.time()
    gt_map, gt_ego, gt_racks = _unwrap(gt, "gt")
    pred_map, _, _ = _unwrap(predictions, "predictions")
    ego_positions = ego_positions if ego_positions is not None else gt_ego
    bike_racks = bike_racks if bike_racks is not None else gt_racks

    tokens = list(gt_map)
    sample_ids = {t: i for i, t in enumerate(tokens)}
    missing = [t for t in tokens if t not in pred_map]
    extra = [t for t in pred_map if t not in sample_ids]
    if missing or extra:
        raise ValueError(f"predictions: expected exactly the {len(tokens)} GT samples; "
                         f"{len(missing)} missing (e.g. {missing[:3]}), "
                         f"{len(extra)} unknown (e.g. {extra[:3]})")
    gtb = _parse("gt", gt_map, sample_ids, True, np.iinfo(np.int64).max)
    pdb = _parse("predictions", pred_map, sample_ids, False, config.max_boxes_per_sample)

    # ego position per sample: explicit, else from the GT boxes' ego_translation.
    ego_xyz = np.zeros((len(tokens), 3))
    has_ego = np.zeros(len(tokens), dtype=bool)
    if gtb.ego_translation is not None and gtb.sample.size:
        ego_xyz[gtb.sample] = gtb.translation - gtb.ego_translation
        has_ego[gtb.sample] = True
    if ego_positions is not None:
        for token, pos in ego_positions.items():
            if token not in sample_ids:
                continue
            pos = np.asarray(pos, dtype=np.float64)
            if pos.shape != (3,) or not np.isfinite(pos).all():
                raise ValueError(f"ego_positions[{token!r}]: expected 3 finite numbers, got {pos.tolist()}")
            ego_xyz[sample_ids[token]] = pos
            has_ego[sample_ids[token]] = True

    racks: dict[int, np.ndarray] = {}
    if bike_racks is not None:
        for token, recs in bike_racks.items():
            if token in sample_ids and len(recs):
                racks[sample_ids[token]] = _rack_corners(recs, token)

    max_dist = np.array([config.class_range.get(n, -np.inf) for n in DETECTION_NAMES])

    def keep(boxes: _Boxes, what: str) -> _Boxes:
        in_range = _ego_distance(boxes, ego_xyz, has_ego, what, tokens) < max_dist[boxes.name]
        return boxes.select(in_range & (boxes.num_pts != 0) & ~_in_bike_rack(boxes, racks))

    gtb = keep(gtb, "gt")
    pdb = keep(pdb, "predictions")

    from ._match import greedy_match, norm2

    label_aps: dict[str, dict[str, float]] = {}
    label_tp_errors: dict[str, dict[str, float]] = {}
    for class_name in config.class_names:
        c = _NAME_INDEX[class_name]
        gsel = np.flatnonzero(gtb.name == c)
        psel = np.flatnonzero(pdb.name == c)
        npos = gsel.size
        g_sample = gtb.sample[gsel]                    # already grouped by sample id, list order inside
        gt_start = np.searchsorted(g_sample, np.arange(len(tokens)), side="left")
        gt_end = np.searchsorted(g_sample, np.arange(len(tokens)), side="right")
        gt_xy = np.ascontiguousarray(gtb.translation[gsel, :2])
        scores = pdb.score[psel]
        # The devkit sorts (score, index) tuples and reverses: ties go to the later box.
        order = np.ascontiguousarray(np.argsort(scores, kind="stable")[::-1])
        pred_xy = np.ascontiguousarray(pdb.translation[psel, :2])
        p_sample = pdb.sample[psel]
        conf = scores[order]
        curves = {}
        for th in config.dist_ths:
            if npos == 0:
                curves[th] = _no_predictions()
                continue
            match = greedy_match(order, p_sample, pred_xy, gt_start, gt_end, gt_xy, float(th))
            errors = None
            if th == config.dist_th_tp:
                tp_rank = match >= 0
                pi = psel[order[tp_rank]]
                gi = gsel[match[tp_rank]]
                period = np.pi if class_name == "barrier" else 2 * np.pi
                gs, ps = gtb.size[gi], pdb.size[pi]
                inter = np.prod(np.minimum(gs, ps), axis=1)
                iou = inter / (np.prod(gs, axis=1) + np.prod(ps, axis=1) - inter)
                g_attr, p_attr = gtb.attr[gi], pdb.attr[pi]
                errors = {
                    "trans_err": norm2(pdb.translation[pi], gtb.translation[gi]),
                    "vel_err": norm2(pdb.velocity[pi], gtb.velocity[gi]),
                    "scale_err": 1 - iou,
                    "orient_err": np.abs(_angle_diff(gtb.yaw[gi], pdb.yaw[pi], period)),
                    "attr_err": np.where(g_attr == -1, np.nan, 1 - (g_attr == p_attr).astype(float)),
                }
            curves[th] = _curves(match, conf, npos, errors)
        label_aps[class_name] = {str(float(th)): _calc_ap(curves[th]["precision"], config.min_recall,
                                                          config.min_precision) for th in config.dist_ths}
        tp_curves = curves[config.dist_th_tp]
        label_tp_errors[class_name] = {}
        for metric in TP_METRICS:
            if (class_name == "traffic_cone" and metric in ("attr_err", "vel_err", "orient_err")) or (
                    class_name == "barrier" and metric in ("attr_err", "vel_err")):
                label_tp_errors[class_name][metric] = float("nan")
            else:
                label_tp_errors[class_name][metric] = _calc_tp(tp_curves, config.min_recall, metric)

    mean_dist_aps = {c: float(np.mean(list(d.values()))) for c, d in label_aps.items()}
    mean_ap = float(np.mean(list(mean_dist_aps.values())))
    tp_errors = {m: float(np.nanmean([label_tp_errors[c][m] for c in config.class_names]))
                 for m in TP_METRICS}
    tp_scores = {m: max(0.0, 1.0 - tp_errors[m]) for m in TP_METRICS}
    nd_score = float(config.mean_ap_weight * mean_ap + np.sum(list(tp_scores.values())))
    nd_score /= float(config.mean_ap_weight + len(tp_scores))
    return {
        "label_aps": label_aps,
        "mean_dist_aps": mean_dist_aps,
        "mean_ap": mean_ap,
        "label_tp_errors": label_tp_errors,
        "tp_errors": tp_errors,
        "tp_scores": tp_scores,
        "nd_score": nd_score,
        "eval_time": time.time() - start,
        "cfg": config.serialize(),
    }


def evaluate_split(root: str | Path, version: str, split: str, predictions: Mapping,
                   config: DetectionConfig = CVPR_2019) -> dict:
    """Evaluate ``predictions`` on an official split straight from a dataset root (GT from the tables)."""
    from .ground_truth import ground_truth_from_tables
    from .splits import SPLIT_VERSIONS, split_scenes
    from .tables import NuScenesTables

    scenes = split_scenes(split)
    if not str(version).endswith(SPLIT_VERSIONS[split].split("-", 1)[1]):
        raise ValueError(f"split: {split!r} belongs to {SPLIT_VERSIONS[split]}, not to version {version!r}")
    tables = NuScenesTables(root, version)
    tokens = tables.samples_in_scenes(scenes)
    if split == "test" and not tables.table("sample_annotation"):
        raise ValueError("split: the test split of this dataset has no annotations to evaluate against")
    return evaluate(ground_truth_from_tables(tables, tokens), predictions, config=config)


def load_json_boxes(path: str | Path) -> Any:
    """Read a GT or prediction JSON file (NaN literals allowed, as the devkit writes them)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path: {path} not found")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"path: {path} is not valid JSON ({e})") from None
