"""SECOND on the CPU: latency per stage, peak memory and parameter counts. Prints Markdown tables.

Stages (eval mode, no grad, median of --repeats runs after one warm-up): voxelise (PointToVoxel +
MeanVFE), 3D backbone, BEV (HeightCompression + BaseBEVBackbone), head (1x1 convs + box decoding),
NMS (test-time proposals 1024 -> 100 at 0.7, and single-stage post-processing score 0.1 / NMS 0.01).

Inputs: KITTI training frame 000008, the full 360-degree scan (velodyne/, not FOV-cropped) and the
official FOV crop (velodyne_reduced/), with the KITTI preset; a synthetic frame (seed 0, index 1)
with the SYNTHETIC preset. Each (input, threads) setting runs in its own subprocess so that its peak
RSS (resource.getrusage ru_maxrss; tracemalloc does not see torch's allocations) is its own.

    python benchmarks/second.py [--repeats 5] [--data DIR]

``--data`` is the test data folder (default: tests/data of this checkout).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


from _data import DATA  # noqa: E402  (benchmarks/ is on sys.path)
from _data import data_dir as _data_dir  # noqa: E402


def _load_points(name: str, data: Path):
    import numpy as np

    if name.startswith("kitti"):
        sub = "velodyne" if name == "kitti_full" else "velodyne_reduced"
        raw = np.fromfile(data / "kitti_samples" / "training" / sub / "000008.bin", dtype=np.float32).reshape(-1, 4)
    else:
        from apro3d.datasets3d.synthetic import generate_frame

        raw = generate_frame(0, 1).points.astype(np.float32)
    return np.concatenate([np.zeros((raw.shape[0], 1), np.float32), raw], axis=1)


def worker(name: str, threads: int, repeats: int, data: Path) -> dict:
    import torch

    warnings.simplefilter("ignore")
    torch.set_num_threads(threads)
    from apro3d.voxel_backbones.post_processing import DetectionPostProcessor
    from apro3d.voxel_backbones.presets import KITTI, SYNTHETIC
    from apro3d.voxel_backbones.second import SECONDRPN

    cfg = SYNTHETIC if name == "synthetic" else KITTI
    points = torch.from_numpy(_load_points(name, data))
    torch.manual_seed(0)
    rpn = SECONDRPN(cfg).eval()
    post = DetectionPostProcessor(cfg.post_processing)
    times: dict[str, list[float]] = {k: [] for k in ("voxelise", "backbone_3d", "bev", "head", "nms_proposals",
                                                     "nms_detections", "total")}
    info = {}
    with torch.no_grad():
        for run in range(repeats + 1):
            t0 = time.perf_counter()
            v = rpn.voxelizer(points, 1)
            feats = rpn.vfe(v.points, v.num_points)
            t1 = time.perf_counter()
            sparse = rpn.backbone_3d(feats, v.coords, 1)
            t2 = time.perf_counter()
            bev = rpn.backbone_2d(rpn.map_to_bev(sparse.encoded))
            t3 = time.perf_counter()
            preds = rpn.dense_head(bev)
            boxes = rpn.dense_head.decode(preds)
            t4 = time.perf_counter()
            props = rpn.proposal_layer(boxes, preds.cls_logits)
            t5 = time.perf_counter()
            dets = post(boxes, preds.cls_logits)
            t6 = time.perf_counter()
            if run == 0:
                info = {"points": int(points.shape[0]), "voxels": int(v.coords.shape[0]),
                        "proposals": int(props.valid.sum()), "detections": len(dets[0])}
                continue
            for k, a, b in (("voxelise", t0, t1), ("backbone_3d", t1, t2), ("bev", t2, t3), ("head", t3, t4),
                            ("nms_proposals", t4, t5), ("nms_detections", t5, t6), ("total", t0, t6)):
                times[k].append((b - a) * 1000)
    params = {n: sum(p.numel() for p in getattr(rpn, n).parameters()) for n in ("backbone_3d", "backbone_2d",
                                                                             "dense_head")}
    return {"input": name, "threads": threads, **info, "ms": {k: statistics.median(v) for k, v in times.items()},
            "max_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "params": params}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--data", type=_data_dir, default=DATA,
                    help="test data folder (default: tests/data)")
    ap.add_argument("--worker", nargs=2, metavar=("INPUT", "THREADS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker[0], int(args.worker[1]), args.repeats, args.data)))
        return 0
    all_cores = os.cpu_count() or 1
    rows = []
    for name in ("kitti_full", "kitti_fov", "synthetic"):
        for threads in sorted({1, all_cores}):
            out = subprocess.run([sys.executable, __file__, "--worker", name, str(threads), "--repeats",
                                  str(args.repeats), "--data", str(args.data)], capture_output=True, text=True)
            if out.returncode:
                print(out.stderr, file=sys.stderr)
                return out.returncode
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    import torch

    print(f"SECOND, CPU, eval mode, torch {torch.__version__}, median of {args.repeats} runs, {all_cores} cores\n")
    print("| input | threads | points | voxels | voxelise ms | 3D backbone ms | BEV ms | head ms | "
          "NMS proposals ms | NMS detections ms | total ms | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ms = r["ms"]
        print(f"| {r['input']} | {r['threads']} | {r['points']} | {r['voxels']} | {ms['voxelise']:.1f} | "
              f"{ms['backbone_3d']:.1f} | {ms['bev']:.1f} | {ms['head']:.1f} | {ms['nms_proposals']:.1f} | "
              f"{ms['nms_detections']:.1f} | {ms['total']:.1f} | {r['max_rss_mib']:.0f} |")
    print("\n| module | parameters |\n|---|---|")
    for k, v in rows[0]["params"].items():
        print(f"| {k} | {v:,} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
