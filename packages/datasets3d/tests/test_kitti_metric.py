"""The official KITTI metric: hand-computed cases, every ignore rule, and a slow pure-Python oracle.

The oracle below is written from the rules of the official evaluation (see the module docstring of
``apro3d.datasets3d.kitti.metric``) with plain loops and shapely polygons, independently of the
numba kernels; the random scenes are built so that every rule fires (neighbour classes, DontCare,
heights at the limits, wrong-class detections, misses and false positives).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from apro3d.datasets3d.kitti.labels import KittiLabels, format_label_lines
from apro3d.datasets3d.kitti.metric import MIN_OVERLAPS, evaluate, evaluate_labels, read_frame_ids

LEVELS = ("easy", "moderate", "hard")
CLS3 = ("Car", "Pedestrian", "Cyclist")
SIZE = {"Car": (1.5, 1.6, 3.9), "Van": (2.2, 1.9, 5.0), "Truck": (3.0, 2.5, 10.0),
        "Pedestrian": (1.75, 0.6, 0.8), "Person_sitting": (1.2, 0.6, 0.8), "Cyclist": (1.7, 0.6, 1.8),
        "Misc": (1.5, 1.5, 1.5), "DontCare": (-1.0, -1.0, -1.0)}


# ------------------------------------------------------------------------------------------------
# building labels by hand


def obj(name, slot, score=None, *, height=50.0, top=150.0, occ=0, trunc=0.0, alpha=0.3, ry=0.0,
        dx=0.0, dz=0.0, bbox=None):
    """An object in 'slot' k: camera position x = 6k, z = 20 (2D box 80 px apart), so objects in
    different slots never overlap in 2D, BEV or 3D."""
    h, w, l = SIZE[name]
    box2d = bbox if bbox is not None else [80.0 * slot, top, 80.0 * slot + 60.0, top + height]
    return dict(type=name, truncated=trunc, occluded=occ, alpha=alpha, bbox=box2d, dimensions=[h, w, l],
                location=[6.0 * slot + dx, 1.6, 20.0 + dz], rotation_y=ry,
                score=math.nan if score is None else score)


def labels(objs) -> KittiLabels:
    if not objs:
        return KittiLabels.empty()
    cols = {k: [o[k] for o in objs] for k in objs[0]}
    return KittiLabels(
        type=np.array(cols["type"], dtype=str), truncated=np.array(cols["truncated"], float),
        occluded=np.array(cols["occluded"], np.int64), alpha=np.array(cols["alpha"], float),
        bbox=np.array(cols["bbox"], float).reshape(-1, 4),
        dimensions=np.array(cols["dimensions"], float).reshape(-1, 3),
        location=np.array(cols["location"], float).reshape(-1, 3),
        rotation_y=np.array(cols["rotation_y"], float), score=np.array(cols["score"], float))


def perfect(n, name="Car", frames=3, score0=0.5):
    """n GT objects of one class spread over frames, and a perfect detection of each with
    distinct scores."""
    gts, dts = [[] for _ in range(frames)], [[] for _ in range(frames)]
    for k in range(n):
        f, slot = k % frames, k // frames
        gts[f].append(obj(name, slot))
        dts[f].append(obj(name, slot, score=score0 + k * 1e-3))
    return gts, dts


def run(gts, dts, classes=CLS3, **kw):
    return evaluate_labels([labels(g) for g in gts], [labels(d) for d in dts], classes, **kw)


# ------------------------------------------------------------------------------------------------
# the oracle


def _ground_polygon(loc, dims, ry):
    h, w, l = dims
    # KITTI devkit corners: rotation about camera y, x' = cos*x + sin*z, z' = -sin*x + cos*z
    c, s = math.cos(ry), math.sin(ry)
    pts = []
    for u, v in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2)):
        pts.append((c * u + s * v + loc[0], -s * u + c * v + loc[2]))
    return Polygon(pts)


def oracle_overlaps(dt: KittiLabels, gt: KittiLabels):
    nd, ng = len(dt), len(gt)
    o2, ob, o3 = np.zeros((nd, ng)), np.zeros((nd, ng)), np.zeros((nd, ng))
    for j in range(nd):
        for i in range(ng):
            a, b = dt.bbox[j], gt.bbox[i]
            iw = min(a[2], b[2]) - max(a[0], b[0])
            ih = min(a[3], b[3]) - max(a[1], b[1])
            if iw > 0 and ih > 0:
                o2[j, i] = iw * ih / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - iw * ih)
            pa = _ground_polygon(dt.location[j], np.abs(dt.dimensions[j]), dt.rotation_y[j])
            pb = _ground_polygon(gt.location[i], np.abs(gt.dimensions[i]), gt.rotation_y[i])
            inter = pa.intersection(pb).area
            if inter <= 0:
                continue
            ob[j, i] = inter / (pa.area + pb.area - inter)
            ya, ha = dt.location[j][1], abs(dt.dimensions[j][0])
            yb, hb = gt.location[i][1], abs(gt.dimensions[i][0])
            dy = min(ya, yb) - max(ya - ha, yb - hb)
            if dy > 0:
                va, vb = pa.area * ha, pb.area * hb
                o3[j, i] = inter * dy / (va + vb - inter * dy)
    return o2, ob, o3


def oracle_flags(gt, dt, cls, level):
    min_h, max_occ, max_trunc = (40, 25, 25)[level], (0, 1, 2)[level], (0.15, 0.3, 0.5)[level]
    neighbour = {"car": "van", "pedestrian": "person_sitting"}.get(cls.lower())
    fg, n_valid = [], 0
    for i in range(len(gt)):
        name = str(gt.type[i]).lower()
        h = float(gt.bbox[i][3]) - float(gt.bbox[i][1])
        hard = gt.occluded[i] > max_occ or gt.truncated[i] > max_trunc or h <= min_h
        if name == cls.lower():
            fg.append(1 if hard else 0)
            n_valid += not hard
        elif name == neighbour:
            fg.append(1)
        else:
            fg.append(-1)
    fd = []
    for j in range(len(dt)):
        if abs(dt.bbox[j][3] - dt.bbox[j][1]) < min_h:
            fd.append(1)
        else:
            fd.append(0 if str(dt.type[j]).lower() == cls.lower() else -1)
    dc = [gt.bbox[i] for i in range(len(gt)) if gt.type[i] == "DontCare"]
    return fg, fd, dc, n_valid


def oracle_match(ov, fg, fd, scores, min_ov, thresh, second):
    """One frame at one threshold. First pass (second=False): highest score wins; second pass:
    largest overlap among counted detections, an ignored one only if nothing else."""
    assigned = [False] * len(fd)
    tp, fn, tps = 0, 0, []
    pairs = []
    for i, g in enumerate(fg):
        if g == -1:
            continue
        cands = [j for j in range(len(fd)) if fd[j] != -1 and not assigned[j]
                 and (not second or scores[j] >= thresh) and ov[j, i] > min_ov]
        if not cands:
            fn += g == 0
            continue
        if not second:
            best = max(cands, key=lambda j: (scores[j], -j))
        else:
            counted = [j for j in cands if fd[j] == 0]
            best = max(counted, key=lambda j: (ov[j, i], -j)) if counted else cands[0]
        assigned[best] = True
        if g == 1 or fd[best] == 1:
            continue
        tp += 1
        tps.append(scores[best])
        pairs.append((i, best))
    return assigned, tp, fn, tps, pairs


def in_dontcare(a, dontcare_boxes, min_ov):
    for b in dontcare_boxes:
        iw = min(a[2], b[2]) - max(a[0], b[0])
        ih = min(a[3], b[3]) - max(a[1], b[1])
        if iw > 0 and ih > 0 and iw * ih / ((a[2] - a[0]) * (a[3] - a[1])) > min_ov:
            return True
    return False


def oracle_thresholds(scores, n_gt):
    scores = sorted(scores, reverse=True)
    out, recall = [], 0.0
    for i, s in enumerate(scores):
        last = i == len(scores) - 1
        left = (i + 1) / n_gt
        right = left if last else (i + 2) / n_gt
        if not last and (right - recall) < (recall - left):
            continue
        out.append(s)
        recall += 1 / 40.0
    return out


def oracle_evaluate(gts, dts, classes=CLS3, loose=False):
    ovs = [oracle_overlaps(d, g) for g, d in zip(gts, dts, strict=True)]
    first = next((d for d in dts if len(d)), None)
    with_aos = first is not None and first.alpha[0] != -10
    out = {}
    for s in (("strict", "loose") if loose else ("strict",)):
        res = {}
        for cls in classes:
            res[cls] = {m: {"R11": {}, "R40": {}} for m in ("bbox", "bev", "3d", "aos")}
            for level in range(3):
                per_frame = [oracle_flags(g, d, cls, level) for g, d in zip(gts, dts, strict=True)]
                n_valid = sum(p[3] for p in per_frame)
                for m, mname in enumerate(("bbox", "bev", "3d")):
                    min_ov = MIN_OVERLAPS[s][cls][m]
                    scores = []
                    for f, (fg, fd, _, _) in enumerate(per_frame):
                        scores += oracle_match(ovs[f][m], fg, fd, dts[f].score, min_ov, 0.0, False)[3]
                    th = oracle_thresholds(scores, n_valid) if n_valid else []
                    prec, orient = [0.0] * 41, [0.0] * 41
                    for t, thr in enumerate(th):
                        tp = fp = 0
                        sim = 0.0
                        for f, (fg, fd, dc, _) in enumerate(per_frame):
                            sc = dts[f].score
                            assigned, ftp, _, _, pairs = oracle_match(ovs[f][m], fg, fd, sc, min_ov, thr,
                                                                      True)
                            free = [j for j in range(len(fd))
                                    if not assigned[j] and fd[j] == 0 and sc[j] >= thr]
                            if m == 0:
                                free = [j for j in free if not in_dontcare(dts[f].bbox[j], dc, min_ov)]
                            tp += ftp
                            fp += len(free)
                            sim += sum((1 + math.cos(gts[f].alpha[i] - dts[f].alpha[j])) / 2
                                       for i, j in pairs)
                        prec[t] = tp / (tp + fp) if tp + fp else 0.0
                        orient[t] = sim / (tp + fp) if tp + fp else 0.0
                    for t in range(len(th)):
                        prec[t] = max(prec[t:len(th)])
                        orient[t] = max(orient[t:len(th)])
                    for name, curve in ((mname, prec), ("aos", orient)):
                        if name == "aos" and m != 0:
                            continue
                        r11 = sum(curve[0:41:4]) / 11 * 100
                        r40 = sum(curve[1:41]) / 40 * 100
                        if name == "aos" and not with_aos:
                            r11 = r40 = None
                        res[cls][name]["R11"][LEVELS[level]] = r11
                        res[cls][name]["R40"][LEVELS[level]] = r40
        out[s] = res
    result = out["strict"]
    if loose:
        for cls in classes:
            result[cls]["loose"] = out["loose"][cls]
    return result


def assert_same(ours, want, tol=1e-6, path=""):
    if isinstance(want, dict):
        assert set(ours) == set(want), path
        for k in want:
            assert_same(ours[k], want[k], tol, f"{path}/{k}")
    elif want is None:
        assert ours is None, path
    else:
        assert ours == pytest.approx(want, abs=tol), path


# ------------------------------------------------------------------------------------------------
# random scenes where every rule fires


NAMES = ["Car", "Car", "Car", "Pedestrian", "Pedestrian", "Cyclist", "Van", "Truck", "Person_sitting",
         "DontCare", "Misc"]


def random_scene(rng, n_gt, n_dt):
    names = rng.choice(NAMES, n_gt) if n_gt else np.zeros(0, str)
    gt = []
    for k in range(n_gt):
        left, top = rng.uniform(0, 1000), rng.uniform(100, 200)
        height = rng.choice([20, 24.99, 25, 25.01, 30, 39.99, 40, 40.01, 60, 100])
        dc = names[k] == "DontCare"
        gt.append(dict(
            type=str(names[k]), truncated=-1.0 if dc else float(rng.choice([0, 0.15, 0.2, 0.3, 0.5, 0.7])),
            occluded=-1 if dc else int(rng.integers(0, 4)), alpha=-10.0 if dc else rng.uniform(-3, 3),
            bbox=[left, top, left + rng.uniform(10, 150), top + height],
            dimensions=[rng.uniform(1.4, 1.8), rng.uniform(0.5, 2.0), rng.uniform(0.5, 4.5)],
            location=[rng.uniform(-10, 10), rng.uniform(1.0, 2.0), rng.uniform(5, 25)],
            rotation_y=rng.uniform(-np.pi, np.pi), score=math.nan))
    dt = []
    for _ in range(n_dt):
        if gt and rng.random() < 0.7:  # a noisy copy of a GT object, sometimes of another class
            src = gt[rng.integers(len(gt))]
            q = rng.choice([0.02, 0.05, 0.2])
            name = src["type"] if rng.random() > 0.15 else str(rng.choice(["Car", "Pedestrian", "Van"]))
            name = "Car" if name == "DontCare" else name
            d = dict(src, type=name,
                     bbox=list(np.array(src["bbox"]) + rng.normal(0, 40 * q, 4)),
                     dimensions=list(np.abs(src["dimensions"]) * np.exp(rng.normal(0, q, 3))),
                     location=list(np.array(src["location"]) + rng.normal(0, 2 * q, 3)),
                     rotation_y=src["rotation_y"] + rng.normal(0, q))
        else:
            left, top = rng.uniform(0, 1000), rng.uniform(100, 200)
            d = dict(type=str(rng.choice(["Car", "Pedestrian", "Cyclist"])),
                     bbox=[left, top, left + rng.uniform(10, 150), top + rng.choice([20, 30, 45, 80])],
                     dimensions=[rng.uniform(1.4, 1.8), rng.uniform(0.5, 2.0), rng.uniform(0.5, 4.5)],
                     location=[rng.uniform(-10, 10), rng.uniform(1.0, 2.0), rng.uniform(5, 25)],
                     rotation_y=rng.uniform(-np.pi, np.pi))
        d.update(truncated=-1.0, occluded=-1, alpha=rng.uniform(-3, 3), score=float(rng.random()))
        dt.append(d)
    return labels(gt), labels(dt)


def random_frames(seed, n_frames, empty_every=0):
    rng = np.random.default_rng(seed)
    gts, dts = [], []
    for f in range(n_frames):
        g, d = random_scene(rng, int(rng.integers(0, 10)), int(rng.integers(0, 14)))
        if empty_every and f % empty_every == 0:
            g = KittiLabels.empty()
        if empty_every and f % empty_every == 1:
            d = KittiLabels.empty()
        gts.append(g)
        dts.append(d)
    return gts, dts


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_matches_oracle_on_random_scenes(seed):
    gts, dts = random_frames(seed, 20, empty_every=5 if seed % 2 else 0)
    ours = evaluate_labels(gts, dts, ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck"),
                           loose=True)
    want = oracle_evaluate(gts, dts, ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck"),
                           loose=True)
    assert_same(ours, want)
    # the scenes are not trivial: something is found, and not everything
    vals = [ours[c][m]["R40"][lv] for c in CLS3 for m in ("bbox", "bev", "3d") for lv in LEVELS]
    assert 0 < max(vals) < 100


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_frames=st.integers(1, 6))
def test_matches_oracle_property(seed, n_frames):
    gts, dts = random_frames(seed, n_frames)
    assert_same(evaluate_labels(gts, dts, CLS3), oracle_evaluate(gts, dts, CLS3))


# ------------------------------------------------------------------------------------------------
# hand-computed values


def test_ten_perfect_gt_give_22_5_at_r40():
    # 10 TP scores with 10 valid GT: every score is a threshold (recall steps 0.1 > 1/40), so
    # precision is 1 at positions 0..9 and 0 at 10..40: R40 = 9/40, R11 = 3/11 (positions 0, 4, 8).
    r = run(*perfect(10))
    for m in ("bbox", "bev", "3d", "aos"):
        for lv in LEVELS:
            assert r["Car"][m]["R40"][lv] == pytest.approx(22.5)
            assert r["Car"][m]["R11"][lv] == pytest.approx(300 / 11)
    for c in ("Pedestrian", "Cyclist"):  # no GT of these: 0, not a crash
        assert r[c]["3d"]["R40"]["moderate"] == 0.0


def test_enough_perfect_gt_give_100_and_none_give_0():
    # 45 valid GT per class: the thresholds reach all 41 recall positions
    gts, dts = [], []
    for name in CLS3:
        g, d = perfect(45, name, frames=5, score0=0.1 + 0.3 * CLS3.index(name))
        gts += g
        dts += d
    r = run(gts, dts)
    for c in CLS3:
        for m in ("bbox", "bev", "3d", "aos"):
            for rr in ("R11", "R40"):
                for lv in LEVELS:
                    assert r[c][m][rr][lv] == pytest.approx(100.0), (c, m, rr, lv)
    none = run(gts, [[] for _ in gts])
    for c in CLS3:
        for m in ("bbox", "bev", "3d"):
            for rr in ("R11", "R40"):
                assert all(none[c][m][rr][lv] == 0.0 for lv in LEVELS)
        assert all(none[c]["aos"]["R40"][lv] is None for lv in LEVELS)  # nothing to orient


def test_two_tp_one_fp_by_hand():
    # 4 valid GT; detections: TP 0.9, FP 0.85 (nowhere), TP 0.8. Thresholds [0.9, 0.8] (the first
    # TP score, then the last one); precision 1 at 0.9 and 2/3 at 0.8.
    gt = [[obj("Car", k) for k in range(4)]]
    dt = [[obj("Car", 0, 0.9), obj("Car", 9, 0.85), obj("Car", 1, 0.8)]]
    r = run(gt, dt)
    for m in ("bbox", "bev", "3d"):
        assert r["Car"][m]["R40"]["easy"] == pytest.approx((2 / 3) / 40 * 100)
        assert r["Car"][m]["R11"]["easy"] == pytest.approx(100 / 11)
    # aos: the TPs' orientation similarity (1 + cos(dalpha)) / 2 replaces their count
    dt[0][2]["alpha"] = 0.3 + math.pi / 2  # similarity 0.5
    r = run(gt, dt)
    assert r["Car"]["aos"]["R40"]["easy"] == pytest.approx((1.5 / 3) / 40 * 100)
    assert r["Car"]["aos"]["R11"]["easy"] == pytest.approx(100 / 11)


def _ten_cars_plus(extra_gt=(), extra_dt=()):
    gts, dts = perfect(10, frames=2)
    gts[0] += list(extra_gt)
    dts[0] += list(extra_dt)
    return run(gts, dts, classes=("Car", "Pedestrian"))


R40_WITH_ONE_FP = 9 * (10 / 11) / 40 * 100  # one FP above every threshold: precision (k+1)/(k+2)


def test_van_is_ignored_for_car_but_truck_is_not():
    base = _ten_cars_plus()["Car"]["3d"]["R40"]["moderate"]
    assert base == pytest.approx(22.5)
    # a Car detection exactly on the Van (and then the Truck) GT
    on_van = _ten_cars_plus([obj("Van", 20)], [dict(obj("Van", 20, 0.99), type="Car")])
    assert on_van["Car"]["3d"]["R40"]["moderate"] == pytest.approx(22.5)
    on_truck = _ten_cars_plus([obj("Truck", 20)], [dict(obj("Truck", 20, 0.99), type="Car")])
    assert on_truck["Car"]["3d"]["R40"]["moderate"] == pytest.approx(R40_WITH_ONE_FP)
    # a Van GT left undetected is not a miss either: same number of thresholds
    missed_van = _ten_cars_plus([obj("Van", 20)], [])
    assert missed_van["Car"]["3d"]["R40"]["moderate"] == pytest.approx(22.5)


def test_person_sitting_is_ignored_for_pedestrian():
    gts, dts = perfect(10, "Pedestrian", frames=2)
    gts[0].append(obj("Person_sitting", 20))
    dts[0].append(dict(obj("Person_sitting", 20, 0.99), type="Pedestrian"))
    r = run(gts, dts)
    assert r["Pedestrian"]["bev"]["R40"]["hard"] == pytest.approx(22.5)
    gts[0][-1]["type"] = "Cyclist"  # any other class: the detection is a false positive
    r = run(gts, dts)
    assert r["Pedestrian"]["bev"]["R40"]["hard"] == pytest.approx(R40_WITH_ONE_FP)


def test_dontcare_removes_false_positives_for_2d_only():
    dc = dict(obj("DontCare", 20), truncated=-1.0, occluded=-1, alpha=-10.0, bbox=[1590, 140, 1670, 210],
              location=[-1000.0, -1000.0, -1000.0], rotation_y=-10.0)
    fp = obj("Car", 20, 0.99)  # bbox [1600, 150, 1660, 200]: fully inside the DontCare region
    r = _ten_cars_plus([dc], [fp])["Car"]
    assert r["bbox"]["R40"]["moderate"] == pytest.approx(22.5)
    assert r["bev"]["R40"]["moderate"] == pytest.approx(R40_WITH_ONE_FP)
    assert r["3d"]["R40"]["moderate"] == pytest.approx(R40_WITH_ONE_FP)
    # coverage is intersection over the detection's area, strictly above the 2D minimum (0.7)
    fp_half = dict(fp, bbox=[1630, 150, 1690, 200])  # 40 of 60 px inside: 0.667
    assert _ten_cars_plus([dc], [fp_half])["Car"]["bbox"]["R40"]["moderate"] == pytest.approx(R40_WITH_ONE_FP)


def test_detection_height_filter_is_strict_and_per_level():
    fp = obj("Car", 20, 0.99, height=30.0)  # below 40 (easy) but not below 25
    r = _ten_cars_plus([], [fp])["Car"]["3d"]["R40"]
    assert r["easy"] == pytest.approx(22.5)
    assert r["moderate"] == pytest.approx(R40_WITH_ONE_FP) and r["hard"] == pytest.approx(R40_WITH_ONE_FP)
    fp40 = obj("Car", 20, 0.99, height=40.0)  # exactly 40 is not below 40: counted at easy too
    assert _ten_cars_plus([], [fp40])["Car"]["3d"]["R40"]["easy"] == pytest.approx(R40_WITH_ONE_FP)


def test_gt_height_limit_is_inclusive():
    # a Car with a 2D box exactly 40 px high is too small for easy (<= 40) but counts for moderate
    gts, dts = perfect(10, frames=2)
    gts[0].append(obj("Car", 20, height=40.0))
    dts[0].append(obj("Car", 20, 0.99, height=40.0))
    r = run(gts, dts, classes=("Car",))["Car"]["3d"]["R40"]
    assert r["easy"] == pytest.approx(22.5)  # matched to an ignored GT: nothing
    assert r["moderate"] == pytest.approx(25.0)  # 11 perfect GT: 10/40


def test_gt_occlusion_and_truncation_limits():
    for extra, want in ((dict(occ=1), (22.5, 25.0, 25.0)), (dict(occ=2), (22.5, 22.5, 25.0)),
                        (dict(trunc=0.15), (25.0, 25.0, 25.0)), (dict(trunc=0.16), (22.5, 25.0, 25.0)),
                        (dict(trunc=0.31), (22.5, 22.5, 25.0)), (dict(occ=3), (22.5, 22.5, 22.5))):
        gts, dts = perfect(10, frames=2)
        gts[0].append(obj("Car", 20, **extra))
        dts[0].append(obj("Car", 20, 0.99))
        r = run(gts, dts, classes=("Car",))["Car"]["bev"]["R40"]
        assert (r["easy"], r["moderate"], r["hard"]) == pytest.approx(want), extra


def test_small_detection_of_any_class_is_ignored_not_rejected():
    # A Pedestrian detection 20 px high lying on a Car GT is "ignored" for the Car metric (height
    # filter, whatever its class). With the highest score it takes that GT in the first pass, so
    # only 9 TP scores become thresholds: 8/40 = 20.0 for BEV/3D. In 2D it does not overlap enough.
    gts, dts = perfect(10, frames=2)
    dts[0].append(obj("Pedestrian", 0, 0.99, height=20.0, bbox=None))
    dts[0][-1]["dimensions"] = list(SIZE["Car"])
    r = run(gts, dts, classes=("Car",))["Car"]
    for lv in LEVELS:
        assert r["bev"]["R40"][lv] == pytest.approx(20.0)
        assert r["3d"]["R40"][lv] == pytest.approx(20.0)
        assert r["bbox"]["R40"][lv] == pytest.approx(22.5)
    # 30 px high: ignored only at easy (below 40); at moderate/hard it is a Pedestrian, not there
    dts[0][-1]["bbox"] = [0.0, 150.0, 60.0, 180.0]
    r = run(gts, dts, classes=("Car",))["Car"]["3d"]["R40"]
    assert (r["easy"], r["moderate"], r["hard"]) == pytest.approx((20.0, 22.5, 22.5))


def test_overlap_must_exceed_the_threshold():
    # Pedestrian 2D minimum 0.5: IoU exactly 0.5 (20x100 GT, 20x50 detection inside) is not a match
    gts, dts = perfect(10, "Pedestrian", frames=1)
    for o in gts[0]:
        o["bbox"] = [o["bbox"][0], 100.0, o["bbox"][0] + 20.0, 200.0]
    for o in dts[0]:
        o["bbox"] = [o["bbox"][0], 100.0, o["bbox"][0] + 20.0, 150.0]
    r = run(gts, dts)["Pedestrian"]
    assert r["bbox"]["R40"]["moderate"] == 0.0
    assert r["3d"]["R40"]["moderate"] == pytest.approx(22.5)
    for o in dts[0]:
        o["bbox"][3] = 150.5  # IoU 0.505
    assert run(gts, dts)["Pedestrian"]["bbox"]["R40"]["moderate"] == pytest.approx(22.5)


def test_3d_overlap_uses_bottom_centre_and_height():
    # Cars 1.5 m high: a detection shifted 0.3 m in camera y keeps the BEV IoU (1) but its 3D IoU is
    # 1.2 / 1.8 = 0.667 < 0.7; the loose set (0.5) accepts it.
    gts, dts = perfect(10, frames=2)
    for d in dts:
        for o in d:
            o["location"][1] += 0.3
    r = run(gts, dts, classes=("Car",), loose=True)["Car"]
    assert r["bev"]["R40"]["moderate"] == pytest.approx(22.5)
    assert r["3d"]["R40"]["moderate"] == 0.0
    assert r["loose"]["3d"]["R40"]["moderate"] == pytest.approx(22.5)


def test_rotated_overlap_by_hand():
    # A 4 x 4 square rotated by 45 degrees against the same square: intersection is the regular
    # octagon of area 32 (sqrt 2 - 1), IoU = 0.8284 / (2 - 0.8284) = 0.7071 > 0.7 (a match);
    # with 3 x 3 cubes in 3D the heights agree, so 3D IoU equals BEV IoU.
    gts, dts = [[]], [[]]
    for k in range(10):
        g = obj("Car", k)
        g["dimensions"] = [3.0, 4.0, 4.0]
        gts[0].append(g)
        dts[0].append(dict(g, rotation_y=math.pi / 4, score=0.5 + k / 100))
    inter = 32 * (math.sqrt(2) - 1)
    assert inter / (32 - inter) > 0.7
    r = run(gts, dts, classes=("Car",))["Car"]
    assert r["bev"]["R40"]["easy"] == pytest.approx(22.5)
    assert r["3d"]["R40"]["easy"] == pytest.approx(22.5)
    # shifted by 0.3 m along x: IoU 0.691, no match (0.1 m: 0.705, still one)
    for d in dts[0]:
        d["location"] = [d["location"][0] + 0.3, d["location"][1], d["location"][2]]
    r = run(gts, dts, classes=("Car",))["Car"]
    assert r["bev"]["R40"]["easy"] == 0.0


def test_heights_are_float64():
    # bottom - top is 40 exactly in float32 but just above 40 in float64: not too small for easy
    top, bottom = 100.3, 140.3
    assert np.float32(bottom) - np.float32(top) == 40.0 and bottom - top > 40.0
    gts, dts = perfect(10, frames=2)
    gts[0].append(obj("Car", 20, bbox=[1600.0, top, 1660.0, bottom]))
    dts[0].append(obj("Car", 20, 0.99, bbox=[1600.0, top, 1660.0, bottom]))
    r = run(gts, dts, classes=("Car",))["Car"]["bbox"]["R40"]
    assert r["easy"] == pytest.approx(25.0)


def test_invariant_to_detection_and_frame_order():
    gts, dts = random_frames(7, 12)
    ref = evaluate_labels(gts, dts, loose=True)
    rng = np.random.default_rng(3)
    shuffled = [d[rng.permutation(len(d))] for d in dts]
    assert_same(evaluate_labels(gts, shuffled, loose=True), ref, tol=1e-9)
    perm = rng.permutation(len(gts))
    assert_same(evaluate_labels([gts[i] for i in perm], [shuffled[i] for i in perm], loose=True), ref,
                tol=1e-9)


def test_frames_without_gt_or_detections_anywhere():
    gts, dts = perfect(10, frames=2)
    r = run([[]] + gts[:1] + [[]] + gts[1:] + [[]], [[]] + dts[:1] + [[]] + dts[1:] + [[]])
    assert r["Car"]["3d"]["R40"]["easy"] == pytest.approx(22.5)
    # a frame with detections but no GT: they are false positives
    r = run(gts + [[]], dts + [[obj("Car", 0, 0.99)]])
    assert r["Car"]["3d"]["R40"]["easy"] == pytest.approx(R40_WITH_ONE_FP)
    # nothing at all
    r = run([[], []], [[], []])
    assert r["Car"]["3d"]["R40"]["easy"] == 0.0


def test_aos_none_when_detections_have_no_orientation():
    gts, dts = perfect(10, frames=2)
    for d in dts:
        for o in d:
            o["alpha"] = -10.0
    r = run(gts, dts)
    assert r["Car"]["aos"]["R40"]["easy"] is None
    assert r["Car"]["3d"]["R40"]["easy"] == pytest.approx(22.5)


def test_input_errors():
    gts, dts = perfect(3, frames=1)
    g, d = [labels(x) for x in gts], [labels(x) for x in dts]
    with pytest.raises(ValueError, match="classes: expected names from"):
        evaluate_labels(g, d, ("Bus",))
    with pytest.raises(ValueError, match="dt_frames: expected one entry per GT frame"):
        evaluate_labels(g, d + d)
    with pytest.raises(ValueError, match="gt_frames: expected at least one frame"):
        evaluate_labels([], [])
    no_score = [labels(gts[0])]
    with pytest.raises(ValueError, match=r"dt_frames\[0\]: expected a score"):
        evaluate_labels(g, no_score)


# ------------------------------------------------------------------------------------------------
# files


def write_frames(root, gts, dts, ids=None):
    gt_dir, dt_dir = root / "label_2", root / "results"
    gt_dir.mkdir()
    dt_dir.mkdir()
    ids = ids or [f"{i:06d}" for i in range(len(gts))]
    for fid, g, d in zip(ids, gts, dts, strict=True):
        (gt_dir / f"{fid}.txt").write_text("".join(ln + "\n" for ln in format_label_lines(g)))
        if len(d):
            lines = format_label_lines(d, precision=4)
            (dt_dir / f"{fid}.txt").write_text("".join(ln + "\n" for ln in lines))
    return gt_dir, dt_dir, ids


def test_evaluate_files_matches_in_memory(tmp_path):
    gts, dts = random_frames(11, 8, empty_every=3)
    gt_dir, dt_dir, ids = write_frames(tmp_path, gts, dts)
    from apro3d.datasets3d.kitti.labels import read_label_file, read_result_file
    want = evaluate_labels([read_label_file(gt_dir / f"{i}.txt") for i in ids],
                           [read_result_file(dt_dir / f"{i}.txt") for i in ids])
    assert_same(evaluate(gt_dir, dt_dir), want, tol=0)
    # an empty result file is the same as a missing one
    (dt_dir / f"{ids[0]}.txt").write_text("")
    assert_same(evaluate(gt_dir, dt_dir, frame_ids=[int(i) for i in ids]), want, tol=0)
    split = tmp_path / "val.txt"
    split.write_text("\n".join(ids[:4]) + "\n")
    assert read_frame_ids(split) == ids[:4]
    sub = evaluate(gt_dir, dt_dir, frame_ids=split)
    want_sub = evaluate_labels([read_label_file(gt_dir / f"{i}.txt") for i in ids[:4]],
                               [read_result_file(dt_dir / f"{i}.txt") for i in ids[:4]])
    assert_same(sub, want_sub, tol=0)
    json.dumps(sub)  # JSON-shaped


def test_evaluate_real_kitti_labels(kitti_samples):
    # the 19 real label files scored against themselves (DontCare dropped, random scores): every
    # detection is perfect, the oracle agrees, and the numbers are those a small set allows
    from apro3d.datasets3d.kitti.labels import read_label_file
    ids = read_frame_ids(kitti_samples / "ImageSets" / "labelled.txt")
    gts = [read_label_file(kitti_samples / "training" / "label_2" / f"{i}.txt") for i in ids]
    rng = np.random.default_rng(0)
    dts = []
    for g in gts:
        d = g[g.type != "DontCare"]
        dts.append(KittiLabels(**{**d.__dict__, "score": rng.random(len(d))}))
    ours = evaluate_labels(gts, dts, loose=True)
    assert_same(ours, oracle_evaluate(gts, dts, loose=True))
    assert ours["Car"]["3d"]["R40"]["hard"] > 50


def test_evaluate_file_errors(tmp_path):
    gts, dts = perfect(3, frames=2)
    gt_dir, dt_dir, ids = write_frames(tmp_path, [labels(g) for g in gts], [labels(d) for d in dts])
    bad = dt_dir / f"{ids[1]}.txt"
    n = len(bad.read_text().splitlines())
    bad.write_text(bad.read_text() + "Car 0 0 0 1 2 3 4 1 1 1 0 0 0 0\n")  # 15 fields, no score
    with pytest.raises(ValueError, match=rf"{ids[1]}.txt, line {n + 1}: expected 16 fields"):
        evaluate(gt_dir, dt_dir)
    with pytest.raises(ValueError, match="have no label file"):
        evaluate(gt_dir, dt_dir, frame_ids=["000000", "000099"])
    with pytest.raises(ValueError, match="frame_ids: expected distinct ids"):
        evaluate(gt_dir, dt_dir, frame_ids=["000000", "000000"])
    with pytest.raises(ValueError, match="result_dir"):
        evaluate(gt_dir, tmp_path / "nowhere")
    with pytest.raises(ValueError, match="gt_label_dir"):
        evaluate(tmp_path / "nowhere", dt_dir)


# ------------------------------------------------------------------------------------------------
# command line


def test_cli_prints_table_and_writes_json(tmp_path):
    import subprocess
    import sys

    gts, dts = perfect(10, frames=2)
    gt_dir, dt_dir, ids = write_frames(tmp_path, [labels(g) for g in gts], [labels(d) for d in dts])
    (tmp_path / "ids.txt").write_text("\n".join(ids) + "\n")
    out_json = tmp_path / "out" / "kitti.json"
    proc = subprocess.run([sys.executable, "-m", "apro3d.datasets3d.kitti.eval", str(gt_dir), str(dt_dir),
                           "--ids", str(tmp_path / "ids.txt"), "--json", str(out_json)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    # OpenPCDet's layout: per class and overlap set, the R11 block then the R40 block
    i = lines.index("Car AP_R40@0.70, 0.70, 0.70:")
    assert lines[i + 1:i + 5] == ["bbox AP:22.5000, 22.5000, 22.5000", "bev  AP:22.5000, 22.5000, 22.5000",
                                  "3d   AP:22.5000, 22.5000, 22.5000", "aos  AP:22.50, 22.50, 22.50"]
    j = lines.index("Car AP@0.70, 0.70, 0.70:")
    assert lines[j + 3] == "3d   AP:27.2727, 27.2727, 27.2727"
    assert "Car AP_R40@0.70, 0.50, 0.50:" in lines and "Pedestrian AP@0.50, 0.25, 0.25:" in lines
    data = json.loads(out_json.read_text())
    assert_same(data, evaluate(gt_dir, dt_dir, loose=True), tol=0)
    assert data["Car"]["loose"]["3d"]["R40"]["hard"] == pytest.approx(22.5)
    assert not [p for p in out_json.parent.iterdir() if p.name != "kitti.json"]  # no temp file left


def test_cli_reports_errors(tmp_path):
    from apro3d.datasets3d.kitti.eval import main

    assert main([str(tmp_path / "none"), str(tmp_path)]) == 2
    gts, dts = perfect(3, frames=1)
    gt_dir, dt_dir, _ = write_frames(tmp_path, [labels(g) for g in gts], [labels(d) for d in dts])
    assert main([str(gt_dir), str(dt_dir), "--classes", "Car,Bus"]) == 2
    assert main([str(gt_dir), str(dt_dir), "--classes", "Car"]) == 0


def test_bad_geometry_is_named():
    gts, dts = perfect(4, frames=2)
    dts[1][1]["dimensions"] = [1.5, -1.6, 3.9]
    with pytest.raises(ValueError, match=r"dt_frames\[1\]\.dimensions: expected finite values and sizes"):
        run(gts, dts)
    dts[1][1]["dimensions"] = [1.5, 1.6, 3.9]
    gts[0][0]["location"] = [float("nan"), 1.6, 20.0]
    with pytest.raises(ValueError, match=r"gt_frames\[0\]\.location: expected finite values"):
        run(gts, dts)
    # DontCare labels carry -1 sizes by convention: accepted
    gts[0][0] = dict(obj("DontCare", 0), truncated=-1.0, occluded=-1, alpha=-10.0)
    run(gts, dts)


def test_one_id_string_is_not_taken_for_a_file(tmp_path):
    gts, dts = perfect(3, frames=1)
    gt_dir, dt_dir, _ = write_frames(tmp_path, [labels(g) for g in gts], [labels(d) for d in dts])
    with pytest.raises(ValueError, match="one id goes in a list"):
        evaluate(gt_dir, dt_dir, frame_ids="000000")
    assert evaluate(gt_dir, dt_dir, frame_ids=["000000"])["Car"]["3d"]["R40"]["easy"] > 0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_gt=st.integers(0, 6), n_dt=st.integers(0, 6),
       spread=st.sampled_from([0.3, 1.0, 4.0]))
def test_overlap_kernel_matches_shapely(seed, n_gt, n_dt, spread):
    from apro3d.datasets3d.kitti.metric import _Flat, _kernels

    rng = np.random.default_rng(seed)

    def boxes(n):
        out = []
        for _ in range(n):
            x, y = rng.uniform(0, 50, 2)
            out.append(dict(type="Car", truncated=0.0, occluded=0, alpha=0.0,
                            bbox=[x, y, x + rng.uniform(1, 30), y + rng.uniform(1, 30)],
                            dimensions=list(rng.uniform(0.5, 4.0, 3)),
                            location=[rng.normal(0, spread), rng.normal(1.5, 0.5), rng.normal(10, spread)],
                            rotation_y=float(rng.uniform(-4, 4)), score=0.5))
        return labels(out)

    gt, dt = boxes(n_gt), boxes(n_dt)
    g, d = _Flat([gt]), _Flat([dt])
    blk = np.array([0, n_gt * n_dt], dtype=np.int64)
    out = [np.zeros(n_gt * n_dt) for _ in range(3)]
    _kernels().frame_overlaps(g.labels.bbox, g.box, g.off, d.labels.bbox, d.box, d.off, blk, *out)
    for ours, want in zip(out, oracle_overlaps(dt, gt), strict=True):
        np.testing.assert_allclose(ours.reshape(n_dt, n_gt), want, atol=1e-9)


@pytest.mark.parametrize("ry", [0.0, 0.3, math.pi / 2, -math.pi, 2.5])
def test_overlap_kernel_degenerate_cases(ry):
    from apro3d.datasets3d.kitti.metric import _Flat, _kernels

    base = dict(type="Car", truncated=0.0, occluded=0, alpha=0.0, bbox=[0.0, 0.0, 10.0, 10.0],
                dimensions=[1.5, 1.6, 3.9], location=[1.0, 1.6, 10.0], rotation_y=ry, score=0.5)
    c, s = math.cos(ry), math.sin(ry)
    # identical; inside (half length, same centre); touching end to end along the length axis
    variants = [base, dict(base, dimensions=[1.5, 1.6, 1.95]),
                dict(base, location=[1.0 + 3.9 * c, 1.6, 10.0 - 3.9 * s], bbox=[10.0, 0.0, 20.0, 10.0])]
    g, d = _Flat([labels([base])]), _Flat([labels(variants)])
    out = [np.zeros(3) for _ in range(3)]
    _kernels().frame_overlaps(g.labels.bbox, g.box, g.off, d.labels.bbox, d.box, d.off,
                              np.array([0, 3], dtype=np.int64), *out)
    o2, ob, o3 = out
    np.testing.assert_allclose([o2[0], ob[0], o3[0]], 1.0, atol=1e-12)
    np.testing.assert_allclose([ob[1], o3[1]], 0.5, atol=1e-12)
    np.testing.assert_allclose([o2[2], ob[2], o3[2]], 0.0, atol=1e-9)


def test_matches_oracle_with_tied_scores():
    # scores on a 0.1 grid: ties inside frames and across them; the first detection in file order
    # wins a tie, as in the reference
    gts, dts = random_frames(5, 20)
    dts = [KittiLabels(**{**d.__dict__, "score": np.round(d.score, 1)}) for d in dts]
    assert_same(evaluate_labels(gts, dts, loose=True), oracle_evaluate(gts, dts, loose=True))
