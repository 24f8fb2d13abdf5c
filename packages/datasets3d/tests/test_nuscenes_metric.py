"""The nuScenes detection metric against (a) hand-computed cases derived from the devkit's algorithm,
(b) a slow, literal re-implementation of the devkit (objects, loops, Python sort, np.linalg.norm,
scipy rotations) and (c) invariances."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from apro3d.datasets3d.nuscenes import CVPR_2019, DETECTION_NAMES, evaluate
from apro3d.datasets3d.nuscenes.metric import TP_METRICS

# ------------------------------------------------------------------------------ the slow reference


def _quat_yaw(q):
    w, x, y, z = q
    v = Rotation.from_quat([x, y, z, w]).apply([1.0, 0.0, 0.0])
    return float(np.arctan2(v[1], v[0]))


def _point_in_box(rack, point):
    w, l, h = rack["size"]
    w_, x_, y_, z_ = rack["rotation"]
    r = Rotation.from_quat([x_, y_, z_, w_]).as_matrix()
    local = np.array([l / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1]),
                      w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1]),
                      h / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])])
    corners = r @ local + np.array(rack["translation"])[:, None]
    p1, px, py, pz = corners[:, 0], corners[:, 4], corners[:, 1], corners[:, 3]
    i, j, k = px - p1, py - p1, pz - p1
    v = np.asarray(point) - p1
    return (0 <= i @ v <= i @ i) and (0 <= j @ v <= j @ j) and (0 <= k @ v <= k @ k)


def _center_distance(a, b):
    return np.linalg.norm(np.array(b["translation"][:2]) - np.array(a["translation"][:2]))


def _angle_diff(x, y, period):
    diff = (x - y + period / 2) % period - period / 2
    if diff > np.pi:
        diff = diff - 2 * np.pi
    return diff


def _scale_iou(a, b):
    sa, sb = np.array(a["size"]), np.array(b["size"])
    inter = np.prod(np.minimum(sa, sb))
    return inter / (np.prod(sa) + np.prod(sb) - inter)


def _cummean(x):
    if sum(np.isnan(x)) == len(x):
        return np.ones(len(x))
    s = np.nancumsum(x.astype(float))
    c = np.cumsum(~np.isnan(x))
    return np.divide(s, c, out=np.zeros_like(s), where=c != 0)


def _no_pred():
    d = {"precision": np.zeros(101), "confidence": np.zeros(101)}
    d.update({m: np.ones(101) for m in TP_METRICS})
    return d


def _accumulate(gt, pred, class_name, dist_th):
    all_gt = [b for boxes in gt.values() for b in boxes]
    npos = len([1 for b in all_gt if b["detection_name"] == class_name])
    if npos == 0:
        return _no_pred()
    plist = [b for boxes in pred.values() for b in boxes if b["detection_name"] == class_name]
    confs = [b["detection_score"] for b in plist]
    sortind = [i for (v, i) in sorted((v, i) for (i, v) in enumerate(confs))][::-1]
    tp, fp, conf = [], [], []
    md = {k: [] for k in (*TP_METRICS, "conf")}
    taken = set()
    for ind in sortind:
        p = plist[ind]
        min_dist, match = np.inf, None
        for gi, g in enumerate(gt[p["sample_token"]]):
            if g["detection_name"] == class_name and (p["sample_token"], gi) not in taken:
                d = _center_distance(g, p)
                if d < min_dist:
                    min_dist, match = d, gi
        if min_dist < dist_th:
            taken.add((p["sample_token"], match))
            tp.append(1)
            fp.append(0)
            conf.append(p["detection_score"])
            g = gt[p["sample_token"]][match]
            md["trans_err"].append(_center_distance(g, p))
            md["vel_err"].append(np.linalg.norm(np.array(p["velocity"]) - np.array(g["velocity"])))
            md["scale_err"].append(1 - _scale_iou(g, p))
            period = np.pi if class_name == "barrier" else 2 * np.pi
            yaw_g, yaw_p = _quat_yaw(g["rotation"]), _quat_yaw(p["rotation"])
            md["orient_err"].append(abs(_angle_diff(yaw_g, yaw_p, period)))
            md["attr_err"].append(1 - (np.nan if g["attribute_name"] == ""
                                       else float(g["attribute_name"] == p["attribute_name"])))
            md["conf"].append(p["detection_score"])
        else:
            tp.append(0)
            fp.append(1)
            conf.append(p["detection_score"])
    if len(md["trans_err"]) == 0:
        return _no_pred()
    tp = np.cumsum(tp).astype(float)
    fp = np.cumsum(fp).astype(float)
    conf = np.array(conf)
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    ri = np.linspace(0, 1, 101)
    out = {"precision": np.interp(ri, rec, prec, right=0), "confidence": np.interp(ri, rec, conf, right=0)}
    for k in TP_METRICS:
        tmp = _cummean(np.array(md[k]))
        out[k] = np.interp(out["confidence"][::-1], np.array(md["conf"])[::-1], tmp[::-1])[::-1]
    return out


def reference_evaluate(gt, pred, ego_positions, bike_racks, cfg=CVPR_2019):
    def filt(boxes_by_sample):
        out = {}
        for token, boxes in boxes_by_sample.items():
            ego = np.array(ego_positions[token])
            kept = []
            for b in boxes:
                b = dict(b, sample_token=token)
                rel = np.array(b["translation"]) - ego
                if not np.sqrt(np.sum(rel[:2] ** 2)) < cfg.class_range[b["detection_name"]]:
                    continue
                if b.get("num_pts", -1) == 0:
                    continue
                if b["detection_name"] in ("bicycle", "motorcycle") and any(
                        _point_in_box(r, b["translation"]) for r in bike_racks.get(token, [])):
                    continue
                kept.append(b)
            out[token] = kept
        return out

    gt, pred = filt(gt), filt(pred)
    label_aps, label_tp = {}, {}
    for c in cfg.class_names:
        label_aps[c] = {}
        for th in cfg.dist_ths:
            md = _accumulate(gt, pred, c, th)
            prec = np.copy(md["precision"])[11:] - 0.1
            prec[prec < 0] = 0
            label_aps[c][th] = float(np.mean(prec)) / 0.9
        md = _accumulate(gt, pred, c, 2.0)
        label_tp[c] = {}
        for m in TP_METRICS:
            if (c == "traffic_cone" and m in ("attr_err", "vel_err", "orient_err")) or (
                    c == "barrier" and m in ("attr_err", "vel_err")):
                label_tp[c][m] = np.nan
                continue
            nz = np.nonzero(md["confidence"])[0]
            last = nz[-1] if len(nz) else 0
            label_tp[c][m] = 1.0 if last < 11 else float(np.mean(md[m][11:last + 1]))
    mean_ap = float(np.mean([np.mean(list(d.values())) for d in label_aps.values()]))
    tp_errors = {m: float(np.nanmean([label_tp[c][m] for c in cfg.class_names])) for m in TP_METRICS}
    tp_scores = {m: max(0.0, 1 - e) for m, e in tp_errors.items()}
    nds = (5 * mean_ap + sum(tp_scores.values())) / 10
    return {"label_aps": label_aps, "mean_ap": mean_ap, "label_tp_errors": label_tp, "tp_errors": tp_errors,
            "nd_score": nds}


def assert_same(ours, ref, tol=1e-9):
    for c in CVPR_2019.class_names:
        for th in CVPR_2019.dist_ths:
            assert ours["label_aps"][c][str(th)] == pytest.approx(ref["label_aps"][c][th], abs=tol), (c, th)
        for m in TP_METRICS:
            a, b = ours["label_tp_errors"][c][m], ref["label_tp_errors"][c][m]
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, abs=tol), (c, m, a, b)
    assert ours["mean_ap"] == pytest.approx(ref["mean_ap"], abs=tol)
    assert ours["nd_score"] == pytest.approx(ref["nd_score"], abs=tol)
    for m in TP_METRICS:
        assert ours["tp_errors"][m] == pytest.approx(ref["tp_errors"][m], abs=tol, nan_ok=True)


# ------------------------------------------------------------------------------ helpers for cases


def box(name, x, y, score=None, yaw=0.0, size=(1.0, 2.0, 1.5), vel=(0.0, 0.0), attr=None, z=0.0, **extra):
    if attr is None:
        attr = {"car": "vehicle.parked", "pedestrian": "pedestrian.standing", "bicycle": "cycle.with_rider",
                "motorcycle": "cycle.with_rider", "truck": "vehicle.parked", "bus": "vehicle.moving",
                "trailer": "vehicle.parked", "construction_vehicle": "vehicle.parked"}.get(name, "")
    b = {"translation": [x, y, z], "size": list(size),
         "rotation": [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)],
         "velocity": list(vel), "detection_name": name, "attribute_name": attr}
    if score is not None:
        b["detection_score"] = score
    b.update(extra)
    return b


def ego_at_origin(tokens):
    return {t: [0.0, 0.0, 0.0] for t in tokens}


def ap_of_curve(prec_fn):
    """AP from a precision function of the recall grid index i (0..100), devkit clipping."""
    return sum(max(prec_fn(i) - 0.1, 0.0) for i in range(11, 101)) / 90 / 0.9


# ------------------------------------------------------------------------------ (a) hand-computed


def test_perfect_predictions_give_map_and_nds_one():
    gt = {"s1": [box(n, 3.0 * i, 1.0, yaw=0.3 * i, vel=(1.0, 0.5)) for i, n in enumerate(DETECTION_NAMES)]}
    pred = {"s1": [dict(b, detection_score=0.5) for b in gt["s1"]]}
    m = evaluate(gt, pred, ego_positions=ego_at_origin(gt))
    assert m["mean_ap"] == pytest.approx(1.0, abs=1e-12)
    assert all(v == pytest.approx(0.0, abs=1e-12) for v in m["tp_errors"].values())
    assert m["nd_score"] == pytest.approx(1.0, abs=1e-12)
    assert set(m["label_aps"]["car"]) == {"0.5", "1.0", "2.0", "4.0"}
    assert math.isnan(m["label_tp_errors"]["traffic_cone"]["orient_err"])
    assert math.isnan(m["label_tp_errors"]["barrier"]["vel_err"])
    assert m["label_tp_errors"]["barrier"]["orient_err"] == 0.0


def test_offset_predictions_miss_only_the_tight_threshold():
    gt = {"s1": [box("car", 10.0, 0.0), box("car", 20.0, 5.0)]}
    pred = {"s1": [box("car", 10.7, 0.0, score=0.9), box("car", 20.0, 5.7, score=0.8)]}
    m = evaluate(gt, pred, ego_positions=ego_at_origin(gt))
    assert m["label_aps"]["car"] == pytest.approx({"0.5": 0.0, "1.0": 1.0, "2.0": 1.0, "4.0": 1.0}, abs=1e-12)
    assert m["mean_dist_aps"]["car"] == pytest.approx(0.75, abs=1e-12)
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.7, abs=1e-12)
    # the 9 classes without GT have AP 0 and TP errors 1 (devkit: no_predictions curves)
    assert m["mean_ap"] == pytest.approx(0.075)
    assert m["label_tp_errors"]["bus"]["trans_err"] == 1.0
    assert m["tp_errors"]["trans_err"] == pytest.approx((0.7 + 9 * 1.0) / 10)


def test_false_positive_between_true_positives_hand_computed_ap():
    # 3 GT; predictions by score: TP, FP, TP, TP -> precision 1, 1/2, 2/3, 3/4 at recall 1/3, 1/3, 2/3, 1
    gt = {"s1": [box("car", 0.0, 10.0), box("car", 5.0, 10.0), box("car", 10.0, 10.0)]}
    pred = {"s1": [box("car", 0.0, 10.0, score=0.9), box("car", 30.0, 10.0, score=0.8),
                   box("car", 5.0, 10.0, score=0.7), box("car", 10.0, 10.0, score=0.6)]}
    m = evaluate(gt, pred, ego_positions=ego_at_origin(gt))

    def prec(i):  # np.interp through (1/3, 1/2) [the later of the two points at 1/3], (2/3, 2/3), (1, 3/4)
        r = i / 100
        if r <= 1 / 3:
            return 1.0 if r < 1 / 3 else 0.5
        if r <= 2 / 3:
            return 0.5 + (r - 1 / 3) / (1 / 3) * (2 / 3 - 0.5)
        return 2 / 3 + (r - 2 / 3) / (1 / 3) * (0.75 - 2 / 3)

    assert m["label_aps"]["car"]["2.0"] == pytest.approx(ap_of_curve(prec), abs=1e-12)


def test_equal_scores_later_box_first_within_a_sample():
    # One GT; two predictions with the same score. The devkit visits the later one first: it is exact,
    # so the TP has zero translation error (the other order would give 1.5 m at the 2 m threshold).
    gt = {"s1": [box("car", 10.0, 0.0)]}
    pred = {"s1": [box("car", 11.5, 0.0, score=0.5), box("car", 10.0, 0.0, score=0.5)]}
    m = evaluate(gt, pred, ego_positions=ego_at_origin(gt))
    assert m["label_tp_errors"]["car"]["trans_err"] == 0.0
    swapped = {"s1": pred["s1"][::-1]}
    m2 = evaluate(gt, swapped, ego_positions=ego_at_origin(gt))
    assert m2["label_tp_errors"]["car"]["trans_err"] == pytest.approx(1.5)


def test_equal_scores_across_samples_follow_submission_order():
    # s1 has the only car; s2's car prediction is a false positive with the same score.
    gt = {"s1": [box("car", 10.0, 0.0)], "s2": [box("pedestrian", 5.0, 0.0)]}
    tp, fp = box("car", 10.0, 0.0, score=0.5), box("car", 20.0, 0.0, score=0.5)
    ego = ego_at_origin(gt)
    # order s1, s2: FP (later) first -> prec 0 then 1/2 at recall 0 then 1 -> p(r) = r / 2
    m = evaluate(gt, {"s1": [tp], "s2": [fp]}, ego_positions=ego)
    assert m["label_aps"]["car"]["2.0"] == pytest.approx(ap_of_curve(lambda i: i / 200), abs=1e-12)
    # order s2, s1: TP first -> precision 1 up to recall 1 where the FP gives 1/2
    m = evaluate(gt, {"s2": [fp], "s1": [tp]}, ego_positions=ego)
    assert m["label_aps"]["car"]["2.0"] == pytest.approx(ap_of_curve(lambda i: 1.0 if i < 100 else 0.5),
                                                         abs=1e-12)


def test_threshold_is_strict_and_nearest_free_gt_is_taken():
    gt = {"s1": [box("car", 10.0, 0.0), box("car", 10.0, 3.0)]}
    # exactly 0.5 m away: no match at 0.5 (strict), match at 1.0
    m = evaluate(gt, {"s1": [box("car", 10.5, 0.0, score=0.9)]}, ego_positions=ego_at_origin(gt))
    assert m["label_aps"]["car"]["0.5"] == 0.0
    assert m["label_aps"]["car"]["1.0"] > 0
    # two predictions near the first GT: the second one takes the next free GT (3 m away, < 4 m)
    pred = {"s1": [box("car", 10.0, 0.0, score=0.9), box("car", 10.0, 0.2, score=0.8)]}
    m = evaluate(gt, pred, ego_positions=ego_at_origin(gt))
    assert m["label_aps"]["car"]["4.0"] == pytest.approx(1.0, abs=1e-12)
    assert m["label_aps"]["car"]["2.0"] < 0.99


def test_filters_range_points_and_bike_racks():
    ego = {"s1": [100.0, 200.0, 0.0]}
    rack = {"translation": [110.0, 200.0, 0.5], "size": [2.0, 4.0, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0]}
    gt = {"s1": [
        box("car", 149.0, 200.0),                        # 49 m: in range
        box("pedestrian", 141.0, 200.0),                 # 41 m > 40: dropped
        box("car", 130.0, 200.0, num_pts=0),             # no points: dropped
        box("bicycle", 110.5, 200.2, z=0.5),             # in the rack: dropped
        box("bicycle", 110.5, 200.2, z=3.0),             # above the rack: kept
    ]}
    pred = {"s1": [
        box("car", 149.0, 200.0, score=0.9),
        box("pedestrian", 141.0, 200.0, score=0.9),      # would be a FP: filtered
        box("car", 130.0, 200.0, score=0.9),             # its GT is gone, so a FP
        box("bicycle", 110.6, 200.2, z=0.5, score=0.9),  # in the rack: filtered
        box("bicycle", 110.5, 200.2, z=3.0, score=0.8),
    ]}
    m = evaluate(gt, pred, ego_positions=ego, bike_racks={"s1": [rack]})
    assert m["label_aps"]["pedestrian"]["4.0"] == 0.0
    assert m["label_tp_errors"]["pedestrian"]["trans_err"] == 1.0
    assert m["label_aps"]["bicycle"]["0.5"] == pytest.approx(1.0, abs=1e-12)
    # car: TP (0.9) and FP (0.9, later -> first): p(r) = r / 2 as in the cross-sample tie case
    assert m["label_aps"]["car"]["0.5"] == pytest.approx(ap_of_curve(lambda i: i / 200), abs=1e-12)


def test_velocity_nan_and_empty_attribute_are_skipped_in_tp_errors():
    gt = {"s1": [box("car", 10.0, 0.0, vel=(float("nan"), float("nan")), attr=""),
                 box("car", 20.0, 0.0, vel=(1.0, 0.0), attr="vehicle.moving")]}
    pred = {"s1": [box("car", 10.0, 0.0, score=0.9, vel=(5.0, 5.0)),
                   box("car", 20.0, 0.0, score=0.8, vel=(1.0, 2.0), attr="vehicle.parked")]}
    m = evaluate(gt, pred, ego_positions=ego_at_origin(gt))
    # The devkit's nan-aware cumulative mean gives 0 before the first non-NaN value: errors [nan, 2]
    # become [0, 2] at confidences [0.9, 0.8]; on the recall grid (recall 1/2 then 1) the error is 0
    # up to i = 50 and 4 (r - 1/2) after, so the mean over i = 11..100 is 4 * (1 + ... + 50) / 100 / 90.
    assert m["label_tp_errors"]["car"]["vel_err"] == pytest.approx(51 / 90, abs=1e-12)
    assert m["label_tp_errors"]["car"]["attr_err"] == pytest.approx(25.5 / 90, abs=1e-12)


def test_barrier_orientation_is_pi_periodic():
    gt = {"s1": [box("barrier", 10.0, 0.0, yaw=0.1), box("car", 12.0, 4.0, yaw=0.1)]}
    pred = {"s1": [box("barrier", 10.0, 0.0, yaw=0.1 + np.pi, score=0.9),
                   box("car", 12.0, 4.0, yaw=0.1 + np.pi, score=0.9)]}
    m = evaluate(gt, pred, ego_positions=ego_at_origin(gt))
    assert m["label_tp_errors"]["barrier"]["orient_err"] == pytest.approx(0.0, abs=1e-9)
    assert m["label_tp_errors"]["car"]["orient_err"] == pytest.approx(np.pi, abs=1e-9)


def test_ego_position_from_gt_ego_translation_and_full_submission():
    gt = {"s1": [box("car", 110.0, 0.0, ego_translation=[10.0, 0.0, 0.0], num_pts=3)]}
    sub = {"meta": {"use_lidar": True}, "results": {"s1": [box("car", 110.0, 0.0, score=0.3)]}}
    assert evaluate(gt, sub)["label_aps"]["car"]["0.5"] == pytest.approx(1.0, abs=1e-12)


# ------------------------------------------------------------------------------ input errors


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda b: b.pop("translation"), "field 'translation'"),
    (lambda b: b.update(size=[1.0, 0.0, 1.0]), "field 'size'"),
    (lambda b: b.update(detection_name="van"), "field 'detection_name'"),
    (lambda b: b.update(attribute_name="vehicle.flying"), "field 'attribute_name'"),
    (lambda b: b.update(detection_score=float("nan")), "field 'detection_score'"),
    (lambda b: b.update(rotation=[0, 0, 0, 0]), "field 'rotation'"),
    # JSON types the devkit's result format does not allow; numpy would convert the first four quietly
    (lambda b: b.update(detection_score="0.95"), "field 'detection_score': expected a finite number, got '0.95'"),
    (lambda b: b.update(detection_score=True), "field 'detection_score': expected a finite number, got True"),
    (lambda b: b.update(translation=[10.0, "0", 0.0]), "field 'translation': expected a list of 3 finite numbers"),
    (lambda b: b.update(size=[1.0, True, 1.5]), "field 'size'"),
    (lambda b: b.update(num_pts="12"), "field 'num_pts': expected an integer"),
    # unhashable names: a TypeError traceback before
    (lambda b: b.update(detection_name=["car"]), r"field 'detection_name': expected one of \['car'"),
    (lambda b: b.update(attribute_name={"a": 1}), "field 'attribute_name'"),
    (lambda b: b.update(detection_name=True), "field 'detection_name'"),
])
def test_bad_prediction_boxes_are_named(mutate, message):
    gt = {"s1": [box("car", 10.0, 0.0)]}
    bad = box("car", 10.0, 0.0, score=0.5)
    mutate(bad)
    with pytest.raises(ValueError, match=f"predictions: sample 's1' box #1: {message}"):
        evaluate(gt, {"s1": [box("car", 1.0, 0.0, score=0.1), bad]}, ego_positions=ego_at_origin(gt))


def test_sample_sets_box_limit_and_ego_position_are_checked():
    gt = {"s1": [box("car", 10.0, 0.0)], "s2": []}
    ego = ego_at_origin(gt)
    with pytest.raises(ValueError, match="1 missing"):
        evaluate(gt, {"s1": []}, ego_positions=ego)
    with pytest.raises(ValueError, match="1 unknown"):
        evaluate(gt, {"s1": [], "s2": [], "s3": []}, ego_positions=ego)
    with pytest.raises(ValueError, match="at most 500"):
        evaluate(gt, {"s1": [box("car", 1.0, 0.0, score=0.1)] * 501, "s2": []}, ego_positions=ego)
    with pytest.raises(ValueError, match="sample 's1': no ego position"):
        evaluate(gt, {"s1": [], "s2": []})


# ------------------------------------------------------------------------------ (b) reference

_CLASSES = ["car", "pedestrian", "bicycle", "barrier", "traffic_cone", "truck"]


@st.composite
def scenes(draw):
    n_samples = draw(st.integers(1, 3))
    gt, pred, ego, racks = {}, {}, {}, {}
    coord = st.integers(-24, 24).map(lambda v: v * 0.25)   # coarse grid: many distance ties
    for s in range(n_samples):
        token = f"tok{s}"
        ego[token] = [draw(st.integers(-3, 3)) * 10.0, draw(st.integers(-3, 3)) * 10.0, 0.0]

        def one(is_gt, token=token):
            name = draw(st.sampled_from(_CLASSES))
            far = draw(st.sampled_from([0.0, 0.0, 0.0, 35.0]))      # sometimes beyond a class range
            b = box(name, ego[token][0] + draw(coord) + far, ego[token][1] + draw(coord),
                    yaw=draw(st.sampled_from([0.0, 0.5, -2.0, 3.1])),
                    size=(draw(st.sampled_from([0.5, 1.0, 2.0])), draw(st.sampled_from([1.0, 4.0])), 1.5),
                    vel=(draw(st.sampled_from([0.0, 1.0, float("nan")] if is_gt else [0.0, 2.0])), 0.5),
                    attr=draw(st.sampled_from(["", "vehicle.moving", "cycle.with_rider",
                                               "pedestrian.moving"])),
                    z=draw(st.sampled_from([0.0, 0.5])))
            if is_gt:
                pts = draw(st.sampled_from([None, None, 0, 4]))
                if pts is not None:
                    b["num_pts"] = pts
            else:
                b["detection_score"] = draw(st.sampled_from([0.2, 0.5, 0.5, 0.9, 0.31]))
            return b

        gt[token] = [one(True) for _ in range(draw(st.integers(0, 5)))]
        pred[token] = [one(False) for _ in range(draw(st.integers(0, 7)))]
        if draw(st.booleans()):
            racks[token] = [{"translation": [ego[token][0] + draw(coord), ego[token][1] + draw(coord), 0.2],
                             "size": [2.0, 3.0, 1.0], "rotation": [math.cos(0.2), 0.0, 0.0, math.sin(0.2)]}]
    return gt, pred, ego, racks


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_equals_slow_devkit_reference(case):
    gt, pred, ego, racks = case
    ours = evaluate(gt, pred, ego_positions=ego, bike_racks=racks)
    assert_same(ours, reference_evaluate(gt, pred, ego, racks))


# ------------------------------------------------------------------------------ (c) invariances


def _random_case(seed, n_samples=20):
    rng = np.random.default_rng(seed)
    gt, pred, ego = {}, {}, {}
    for s in range(n_samples):
        t = f"t{s:03d}"
        ego[t] = [float(v) for v in rng.uniform(-500, 500, 2)] + [0.0]
        gt[t], pred[t] = [], []
        for _ in range(rng.integers(0, 8)):
            name = str(rng.choice(DETECTION_NAMES))
            x, y = ego[t][0] + rng.uniform(-30, 30), ego[t][1] + rng.uniform(-30, 30)
            yaw, v = rng.uniform(-np.pi, np.pi), rng.normal(size=2)
            g = box(name, x, y, yaw=yaw, vel=tuple(v), size=tuple(rng.uniform(0.5, 4, 3)))
            gt[t].append(g)
            if rng.random() < 0.8:
                pred[t].append(box(name, x + rng.normal(0, 0.8), y + rng.normal(0, 0.8),
                                   yaw=yaw + rng.normal(0, 0.3),
                                   vel=tuple(v + rng.normal(0, 0.5, 2)), score=float(rng.random()),
                                   size=tuple(np.array(g["size"]) * rng.uniform(0.8, 1.2, 3))))
        for _ in range(rng.integers(0, 4)):
            pred[t].append(box(str(rng.choice(DETECTION_NAMES)), ego[t][0] + rng.uniform(-30, 30),
                               ego[t][1] + rng.uniform(-30, 30), score=float(rng.random())))
    return gt, pred, ego


def _rigid(boxes_by_sample, angle, shift):
    c, s = math.cos(angle), math.sin(angle)
    out = {}
    for t, boxes in boxes_by_sample.items():
        out[t] = []
        for b in boxes:
            x, y, z = b["translation"]
            vx, vy = b["velocity"]
            w, qx, qy, qz = b["rotation"]
            rot = [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]
            q = [rot[0] * w - rot[3] * qz, rot[0] * qx - rot[3] * qy,
                 rot[0] * qy + rot[3] * qx, rot[0] * qz + rot[3] * w]
            out[t].append(dict(b, translation=[c * x - s * y + shift[0], s * x + c * y + shift[1], z],
                               velocity=[c * vx - s * vy, s * vx + c * vy], rotation=q))
    return out


def test_invariant_to_a_rigid_motion_of_the_world():
    gt, pred, ego = _random_case(0)
    base = evaluate(gt, pred, ego_positions=ego)
    angle, shift = 0.7, (1234.5, -987.25)
    ego_b = {t: [math.cos(angle) * x - math.sin(angle) * y + shift[0],
                 math.sin(angle) * x + math.cos(angle) * y + shift[1], 0.0] for t, (x, y, _) in ego.items()}
    moved = evaluate(_rigid(gt, angle, shift), _rigid(pred, angle, shift), ego_positions=ego_b)
    for key in ("mean_ap", "nd_score"):
        assert moved[key] == pytest.approx(base[key], abs=1e-6)
    for m in TP_METRICS:
        assert moved["tp_errors"][m] == pytest.approx(base["tp_errors"][m], abs=1e-6)
    assert 0.2 < base["mean_ap"] < 0.95


def test_invariant_to_sample_and_box_order_without_ties():
    gt, pred, ego = _random_case(1)
    base = evaluate(gt, pred, ego_positions=ego)
    rev_pred = {t: pred[t][::-1] for t in reversed(list(pred))}
    rev_gt = {t: gt[t][::-1] for t in reversed(list(gt))}
    other = evaluate(rev_gt, rev_pred, ego_positions=ego)
    assert other["label_aps"] == base["label_aps"]
    assert other["nd_score"] == pytest.approx(base["nd_score"], abs=1e-12)


def test_random_case_equals_reference():
    gt, pred, ego = _random_case(2, n_samples=30)
    assert_same(evaluate(gt, pred, ego_positions=ego), reference_evaluate(gt, pred, ego, {}))


# ------------------------------------------------------------------------------ CLI


def test_cli_writes_devkit_layout(tmp_path):
    gt, pred, ego = _random_case(3, n_samples=5)
    gt_file, pred_file, out = tmp_path / "gt.json", tmp_path / "pred.json", tmp_path / "m.json"
    gt_file.write_text(json.dumps({"results": gt, "ego_positions": ego}))
    pred_file.write_text(json.dumps({"meta": {}, "results": pred}))
    r = subprocess.run([sys.executable, "-m", "apro3d.datasets3d.nuscenes.eval", str(gt_file), str(pred_file),
                        "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "NDS:" in r.stdout
    written = json.loads(out.read_text())
    expected = evaluate({"results": gt, "ego_positions": ego}, pred)
    assert set(written) == {"label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors",
                            "tp_scores", "nd_score", "eval_time", "cfg"}
    assert written["nd_score"] == pytest.approx(expected["nd_score"])
    assert written["label_aps"]["car"].keys() == {"0.5", "1.0", "2.0", "4.0"}
    bad = subprocess.run([sys.executable, "-m", "apro3d.datasets3d.nuscenes.eval", str(gt_file), str(out)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "error:" in bad.stderr
