import json
import os
import sys
import tempfile

import numpy as np

OUT = os.environ.get("PARITY_DIR", os.path.join(tempfile.gettempdir(), "nuscenes_parity"))
os.makedirs(OUT, exist_ok=True)
seed = int(sys.argv[1])
g = np.random.default_rng(seed)
CLASSES = [
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
]
ATTR = {
    "car": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "truck": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "construction_vehicle": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "bus": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "trailer": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "barrier": [""],
    "motorcycle": ["cycle.with_rider", "cycle.without_rider"],
    "bicycle": ["cycle.with_rider", "cycle.without_rider"],
    "pedestrian": ["pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"],
    "traffic_cone": [""],
}


def box(token, c, xy, yaw, size, vel, ego, score=None, npts=None, attr=None):
    d = {
        "sample_token": token,
        "translation": [float(xy[0]), float(xy[1]), float(g.normal(1, 0.5))],
        "size": [float(s) for s in size],
        "rotation": [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))],
        "velocity": [float(v) for v in vel],
        "detection_name": c,
        "attribute_name": attr if attr is not None else str(g.choice(ATTR[c])),
        "ego_translation": [float(e) for e in ego],
    }
    if score is not None:
        d["detection_score"] = float(score)
    if npts is not None:
        d["num_pts"] = int(npts)
    return d


gt, pred = {}, {}
for s in range(int(sys.argv[2])):
    tok = f"sample{s:04d}"
    ego = g.uniform(-500, 500, 2)
    gts, prs = [], []
    for _k in range(int(g.integers(0, 25))):
        c = str(g.choice(CLASSES))
        xy = ego + g.uniform(-60, 60, 2)
        yaw = g.uniform(-np.pi, np.pi)
        size = g.uniform(0.4, 6, 3)
        vel = g.normal(0, 3, 2)
        if g.random() < 0.05:
            vel = [float("nan"), float("nan")]
        npts = 0 if g.random() < 0.1 else int(g.integers(1, 300))
        ego_t = list(xy - ego) + [0.0]
        gts.append(box(tok, c, xy, yaw, size, vel, ego_t, npts=npts))
        if g.random() < 0.8:
            c2 = c if g.random() < 0.9 else str(g.choice(CLASSES))
            xy2 = xy + g.normal(0, 0.8, 2)
            score = round(float(g.random()), 2)  # rounding -> ties
            prs.append(
                box(
                    tok,
                    c2,
                    xy2,
                    yaw + g.normal(0, 0.3),
                    size * g.uniform(0.8, 1.2, 3),
                    np.nan_to_num(np.asarray(vel, float)) + g.normal(0, 1, 2),
                    list(xy2 - ego) + [0.0],
                    score=score,
                )
            )
    for _k in range(int(g.integers(0, 15))):
        c = str(g.choice(CLASSES))
        xy = ego + g.uniform(-60, 60, 2)
        prs.append(
            box(
                tok,
                c,
                xy,
                g.uniform(-np.pi, np.pi),
                g.uniform(0.4, 6, 3),
                g.normal(0, 3, 2),
                list(xy - ego) + [0.0],
                score=round(float(g.random()), 2),
            )
        )
    gt[tok] = gts
    pred[tok] = prs
json.dump(gt, open(f"{OUT}/gt{seed}.json", "w"))
json.dump({"meta": {"use_lidar": True}, "results": pred}, open(f"{OUT}/pred{seed}.json", "w"))
