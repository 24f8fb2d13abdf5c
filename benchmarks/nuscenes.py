"""nuScenes benchmarks: frames/s read with 10 sweeps, and the detection metric on a val-sized input.

    python benchmarks/nuscenes.py [--samples 6019] [--gt 40] [--pred 200] [--frames 8]

1. Reading: a synthetic nuScenes-layout dataset (``nuscenes.synthetic``, HDL-32E-like LIDAR_TOP at
   0.33°, key frames every 10 scans as in nuScenes) is generated in a temporary folder, then every
   key frame is read with ``sweeps=10`` (tables loaded once; timing excludes generation).
2. Metric: ``evaluate`` on ``--samples`` samples with ``--gt`` GT and ``--pred`` predictions each
   (the val split has 6019 samples), random boxes of the 10 classes; the time includes turning the
   submission dicts into arrays. Target: under 30 s on 2 cores.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time

import numpy as np


def bench_reading(frames: int) -> dict:
    from apro3d.datasets3d.nuscenes import NuScenesDataset
    from apro3d.datasets3d.nuscenes.synthetic import generate_nuscenes
    from apro3d.datasets3d.synthetic.lidar import LidarConfig

    with tempfile.TemporaryDirectory() as tmp:
        scenes = 2
        generate_nuscenes(tmp, scenes=scenes, keyframes=max(2, math.ceil(frames / scenes)), sweeps_between=9,
                          seed=0, lidar_config=LidarConfig.hdl32e(min_range=2.5))
        rows = []
        for split in ("mini_train", "mini_val"):
            ds = NuScenesDataset(tmp, "v1.0-mini", split, sweeps=10)
            ds[0]  # warm the table indices and the page cache
            start = time.perf_counter()
            points = [ds[i].points.shape[0] for i in range(len(ds))]
            rows.append((len(ds), time.perf_counter() - start, np.mean(points)))
    n = sum(r[0] for r in rows)
    secs = sum(r[1] for r in rows)
    return {"frames": n, "seconds": secs, "fps": n / secs, "points": float(np.mean([r[2] for r in rows]))}


def _boxes(rng, n, names, ego, scored):
    from apro3d.datasets3d.nuscenes.constants import ATTRIBUTE_NAMES

    xy = ego[:2] + rng.uniform(-55, 55, size=(n, 2))
    z = rng.uniform(-1, 2, n)
    size = rng.uniform(0.4, 5.0, size=(n, 3))
    yaw = rng.uniform(-np.pi, np.pi, n)
    vel = rng.normal(0, 2, size=(n, 2))
    cls = rng.integers(0, len(names), n)
    attr = rng.integers(0, len(ATTRIBUTE_NAMES), n)
    score = 0.7 * rng.random(n)
    out = []
    for i in range(n):
        b = {"translation": [float(xy[i, 0]), float(xy[i, 1]), float(z[i])], "size": size[i].tolist(),
             "rotation": [math.cos(yaw[i] / 2), 0.0, 0.0, math.sin(yaw[i] / 2)], "velocity": vel[i].tolist(),
             "detection_name": names[cls[i]], "attribute_name": ATTRIBUTE_NAMES[attr[i]]}
        if scored:
            b["detection_score"] = float(score[i])
        else:
            b["num_pts"] = int(rng.integers(0, 50))
        out.append(b)
    return out


def bench_metric(samples: int, n_gt: int, n_pred: int) -> dict:
    from apro3d.datasets3d.nuscenes import DETECTION_NAMES, evaluate

    rng = np.random.default_rng(0)
    gt, pred, ego = {}, {}, {}
    for s in range(samples):
        token = f"{s:032x}"
        e = np.array([rng.uniform(0, 2000), rng.uniform(0, 2000), 0.0])
        ego[token] = e.tolist()
        g = _boxes(rng, n_gt, DETECTION_NAMES, e, scored=False)
        p = _boxes(rng, n_pred - n_gt // 2, DETECTION_NAMES, e, scored=True)
        for b in g[: n_gt // 2]:   # half the GT is found, with small errors
            p.append(dict(b, translation=[b["translation"][0] + rng.normal(0, 0.5), b["translation"][1]
                                          + rng.normal(0, 0.5), b["translation"][2]],
                          detection_score=float(0.4 + 0.6 * rng.random())))
        gt[token], pred[token] = g, p
    first = list(gt)[:5]
    evaluate({t: gt[t] for t in first}, {t: pred[t] for t in first}, ego_positions=ego)  # compile
    start = time.perf_counter()
    metrics = evaluate(gt, {"meta": {}, "results": pred}, ego_positions=ego)
    return {"seconds": time.perf_counter() - start, "mAP": metrics["mean_ap"], "NDS": metrics["nd_score"],
            "boxes": samples * (n_gt + n_pred)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=6019)
    parser.add_argument("--gt", type=int, default=40)
    parser.add_argument("--pred", type=int, default=200)
    parser.add_argument("--frames", type=int, default=8)
    args = parser.parse_args()
    read = bench_reading(args.frames)
    metric = bench_metric(args.samples, args.gt, args.pred)
    print("| benchmark | input | time | rate |")
    print("|---|---|---|---|")
    print(f"| read, sweeps=10 | {read['frames']} synthetic key frames, {read['points']:.0f} points each "
          f"| {read['seconds']:.2f} s | {read['fps']:.1f} frames/s |")
    print(f"| metric (evaluate) | {args.samples} samples x ({args.gt} GT + {args.pred} pred) "
          f"| {metric['seconds']:.1f} s | {metric['boxes'] / metric['seconds'] / 1e3:.0f} k boxes/s "
          f"(mAP {metric['mAP']:.3f}, NDS {metric['NDS']:.3f}) |")


if __name__ == "__main__":
    main()
