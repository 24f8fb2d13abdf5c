"""Part-A² on the CPU: latency per stage, and RoI-aware pooling alone for 100 and 128 ROIs. Prints Markdown tables.

Stages (eval mode, no grad, randomly initialised weights, median of --repeats runs after one warm-up):
voxelise (PointToVoxel + MeanVFE), U-Net (encoder + decoder), BEV (HeightCompression + BaseBEVBackbone),
anchor head (1x1 convs + decoding), point head, proposals (test-mode NMS 1024 -> 100 at 0.7), RoI-aware
pooling (assignment + max + avg), head (sparse convs + FC), post-processing (score 0.1, NMS 0.1). The ROIs of
the last three stages are fixed beforehand: the first 100 proposals of a training-mode forward (batch-statistics
BatchNorm, NMS 9000 -> 512), since with random weights and initial running statistics the test-mode top 100
can all lie outside the KITTI FOV crop, leaving the head nothing to convolve. With random weights the score
threshold keeps an arbitrary number of boxes; the stage is timed all the same.

Inputs: KITTI training frame 000008, official FOV crop (velodyne_reduced/), with the PartA2.yaml preset
(``PARTA2_KITTI``, head ``PartA2FCHeadConfig()``: 12^3 grid); a synthetic frame (seed 0, index 1) with
``PARTA2_SYNTHETIC`` and the same head. RoI-aware pooling alone: the KITTI frame's ``up_x1`` points
(16 ch) max-pooled and its ``point_parts`` (4 ch) avg-pooled into 12^3 grids for the first 100 and 128 of
the RPN's training-mode proposals (the head's ROI counts at test and training time).

    python benchmarks/parta2.py [--repeats 5] [--threads N] [--data DIR]

``--data`` is the test data folder (default: tests/data of this checkout).
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


from _data import DATA  # noqa: E402  (benchmarks/ is on sys.path)
from _data import data_dir as _data_dir  # noqa: E402


def _load_points(name: str, data: Path):
    import numpy as np

    if name == "kitti_fov":
        raw = np.fromfile(data / "kitti_samples" / "training" / "velodyne_reduced" / "000008.bin",
                          dtype=np.float32).reshape(-1, 4)
    else:
        from apro3d.datasets3d.synthetic import generate_frame

        raw = generate_frame(0, 1).points.astype(np.float32)
    return np.concatenate([np.zeros((raw.shape[0], 1), np.float32), raw], axis=1)


def _median(xs):
    return 1e3 * statistics.median(xs)


def stage_times(name: str, repeats: int, data: Path) -> tuple[dict[str, float], dict]:
    import torch

    from apro3d.roi_refiners.parta2_head import PartA2FCHead
    from apro3d.roi_refiners.postprocess import PostProcessConfig, select_detections
    from apro3d.voxel_backbones.parta2 import PARTA2_KITTI, PARTA2_SYNTHETIC, PartA2RPN

    cfg = PARTA2_KITTI if name == "kitti_fov" else PARTA2_SYNTHETIC
    points = torch.from_numpy(_load_points(name, data))
    lo, hi = torch.tensor(cfg.point_cloud_range[:3]), torch.tensor(cfg.point_cloud_range[3:])
    points = points[((points[:, 1:4] >= lo) & (points[:, 1:4] < hi)).all(1)]
    torch.manual_seed(0)
    rpn = PartA2RPN(cfg).train()
    with torch.no_grad():  # the ROIs (see the module docstring)
        first = rpn(points, 1).proposals
    fixed_rois = first.boxes[0][first.valid[0]][:100].contiguous()
    fixed_labels = first.labels[0][first.valid[0]][:100]
    rpn.eval()
    head = PartA2FCHead().eval()
    stages = ("voxelise", "unet", "bev", "anchor_head", "point_head", "proposals", "roiaware_pool", "head",
              "post_processing", "total")
    times: dict[str, list[float]] = {k: [] for k in stages}
    info = {}
    with torch.no_grad():
        for run in range(repeats + 1):
            t = [time.perf_counter()]
            v = rpn.voxelizer(points, 1)
            feats = rpn.vfe(v.points, v.num_points)
            t.append(time.perf_counter())
            sparse = rpn.backbone_3d(feats, v.coords, 1)
            t.append(time.perf_counter())
            bev = rpn.backbone_2d(rpn.map_to_bev(sparse.encoded))
            t.append(time.perf_counter())
            preds = rpn.dense_head(bev)
            boxes = rpn.dense_head.decode(preds)
            t.append(time.perf_counter())
            pts = rpn._to_points(sparse.decoder["up_x1"], 1)
            cls, part = rpn.point_head(pts)
            t.append(time.perf_counter())
            rpn.proposal_layer(boxes, preds.cls_logits)
            t.append(time.perf_counter())
            maps = {"up_x1": pts, "point_parts": type(pts)(pts.xyz, torch.cat([torch.sigmoid(part),
                                                                              torch.sigmoid(cls)[:, None]], 1),
                                                          pts.batch_index, 1)}
            rois = fixed_rois
            frame = torch.zeros(rois.shape[0], dtype=torch.int64)
            pooled_rpn, pooled_part, count = head.pool(maps["up_x1"], maps["point_parts"], rois, frame, 1)
            t.append(time.perf_counter())
            c, r = head.heads(head.encode(pooled_rpn, pooled_part, count))
            t.append(time.perf_counter())
            from apro3d.box_ops.structures import RefinerOutput
            from apro3d.roi_refiners.box_coding import decode_residuals

            out = RefinerOutput(boxes=decode_residuals(r, rois)[None], scores=torch.sigmoid(c)[None],
                                labels=fixed_labels[None],
                                valid=torch.ones(1, rois.shape[0], dtype=torch.bool))
            select_detections(out, PostProcessConfig())
            t.append(time.perf_counter())
            if run == 0:
                info = {"points": int(points.shape[0]), "voxels": int(v.coords.shape[0]), "rois": int(rois.shape[0]),
                        "occupied_roi_voxels": int((count > 0).sum())}
                continue
            for k, a, b in zip(stages[:-1], t[:-1], t[1:], strict=True):
                times[k].append(b - a)
            times["total"].append(t[-1] - t[0])
    return {k: _median(v) for k, v in times.items()}, info


def pooling_times(repeats: int, data: Path) -> list[tuple[int, float, float, float, int]]:
    import torch

    from apro3d.roi_refiners.roiaware_pool import assign_roi_voxels, roiaware_avg_pool, roiaware_max_pool
    from apro3d.voxel_backbones.parta2 import PARTA2_KITTI, PartA2RPN

    points = torch.from_numpy(_load_points("kitti_fov", data))
    torch.manual_seed(0)
    rpn = PartA2RPN(PARTA2_KITTI).train()  # training-mode NMS: 512 proposals to take 100 / 128 from
    with torch.no_grad():
        out = rpn(points, 1)
    up, parts = out.features["up_x1"], out.features["point_parts"]
    rows = []
    for k in (100, 128):
        rois = out.proposals.boxes[0][out.proposals.valid[0]][:k].contiguous()
        frame = torch.zeros(rois.shape[0], dtype=torch.int64)
        ta, tm, tv = [], [], []
        for run in range(repeats + 1):
            t0 = time.perf_counter()
            a = assign_roi_voxels(up.xyz, up.batch_index, rois, frame, 1, 12, 128)
            t1 = time.perf_counter()
            roiaware_max_pool(up.features, a)
            t2 = time.perf_counter()
            roiaware_avg_pool(parts.features, a)
            t3 = time.perf_counter()
            if run:
                ta.append(t1 - t0)
                tm.append(t2 - t1)
                tv.append(t3 - t2)
        rows.append((rois.shape[0], _median(ta), _median(tm), _median(tv), int(a.point.shape[0])))
    return rows, len(up)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="torch and numba threads (default: all)")
    p.add_argument("--data", type=_data_dir, default=DATA,
                   help="test data folder (default: tests/data)")
    args = p.parse_args()
    warnings.simplefilter("ignore")
    import numba
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
        numba.set_num_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}, numba threads {numba.get_num_threads()}, "
          f"{args.repeats} repeats (median ms)\n")
    results = {}
    for name in ("kitti_fov", "synthetic"):
        results[name] = stage_times(name, args.repeats, args.data)
    names = list(results)
    print("| stage | " + " | ".join(names) + " |")
    print("|---|" + "---:|" * len(names))
    for stage in results[names[0]][0]:
        print(f"| {stage} | " + " | ".join(f"{results[n][0][stage]:.1f}" for n in names) + " |")
    for key in ("points", "voxels", "rois", "occupied_roi_voxels"):
        print(f"| ({key}) | " + " | ".join(str(results[n][1][key]) for n in names) + " |")
    rows, n_points = pooling_times(args.repeats, args.data)
    print(f"\nRoI-aware pooling, 12^3 grid, max 128 points per voxel, {n_points} up_x1 points (KITTI 000008 FOV)\n")
    print("| ROIs | assign ms | max-pool 16 ch ms | avg-pool 4 ch ms | (point-voxel entries) |")
    print("|---:|---:|---:|---:|---:|")
    for r, a, m, v, e in rows:
        print(f"| {r} | {a:.2f} | {m:.2f} | {v:.2f} | {e} |")


if __name__ == "__main__":
    main()
