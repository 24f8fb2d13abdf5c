"""PointRCNN on the CPU: latency per stage on a real KITTI frame. Prints a Markdown table.

Input: KITTI training frame 000008, the official FOV crop (velodyne_reduced/), cropped to the
point-cloud range; the model of ``configs/kitti/pointrcnn.yaml`` (OpenPCDet's pointrcnn.yaml,
4,038,819 parameters, randomly initialised: latency does not depend on the weights except through
the number of proposals, which is reported). Eval mode, no grad; median of ``--repeats`` runs after
one warm-up (which also compiles the numba kernels), with 1 torch / numba thread and with all.

Stages: input sampling to 16384 points; each set-abstraction level (FPS + ball query + grouping +
MLP + max-pool); the four feature-propagation levels (three-NN + interpolation + MLP); the point head
(FC layers + box decoding); proposal NMS (9000 -> 100 at 0.85); RoI point pooling (512 points per
proposal); the refinement network (xyz up-layer, 3 SA layers, cls / reg FC, box decoding).

    python benchmarks/pointrcnn.py [--repeats 5] [--data DIR]

``--data`` is the test data folder (default: tests/data of this checkout).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = ("sampling", "SA 1 (4096)", "SA 2 (1024)", "SA 3 (256)", "SA 4 (64)", "FP x4", "point head",
          "NMS", "RoI pooling", "refinement head", "total (sum)")


from _data import DATA  # noqa: E402  (benchmarks/ is on sys.path)
from _data import data_dir as _data_dir  # noqa: E402


def _model():
    from apro3d.app.experiment import build_model, load_config

    cfg = load_config(REPO / "configs" / "kitti" / "pointrcnn.yaml")
    return build_model(cfg.model).eval(), cfg


def _points(data: Path, pcr):
    import numpy as np
    import torch

    raw = np.fromfile(data / "kitti_samples" / "training" / "velodyne_reduced" / "000008.bin",
                      dtype=np.float32).reshape(-1, 4)
    lo, hi = np.asarray(pcr[:3]), np.asarray(pcr[3:])
    raw = raw[np.all((raw[:, :3] >= lo) & (raw[:, :3] < hi), axis=1)]
    return torch.from_numpy(np.concatenate([np.zeros((len(raw), 1), np.float32), raw], 1))


def run_once(det, points) -> tuple[dict[str, float], int]:
    import torch

    from apro3d.box_ops.structures import PointFeatures
    from apro3d.roi_refiners.box_coding import decode_residuals

    rpn, head = det.rpn, det.refiner
    t: dict[str, float] = {}
    clock = time.perf_counter
    s0 = clock()
    sampled = rpn.sample(points, 1)
    t["sampling"] = clock() - s0
    xyz = sampled[..., :3].contiguous()
    feats = sampled[..., 3:].transpose(1, 2).contiguous()
    l_xyz, l_feat = [xyz], [feats]
    for k, sa in enumerate(rpn.backbone_3d.SA_modules):
        s0 = clock()
        nx, nf = sa(l_xyz[-1], l_feat[-1])
        t[STAGES[1 + k]] = clock() - s0
        l_xyz.append(nx)
        l_feat.append(nf)
    s0 = clock()
    for i in range(len(rpn.backbone_3d.FP_modules) - 1, -1, -1):
        l_feat[i] = rpn.backbone_3d.FP_modules[i](l_xyz[i], l_xyz[i + 1], l_feat[i], l_feat[i + 1])
    t["FP x4"] = clock() - s0
    s0 = clock()
    pf = l_feat[0][0].T.contiguous()
    cls, codes = rpn.point_head(pf)
    boxes = rpn.point_head.decode(codes, xyz[0], cls)
    t["point head"] = clock() - s0
    s0 = clock()
    props = rpn.proposal_layer(boxes[None], cls[None])
    t["NMS"] = clock() - s0
    bi = torch.zeros(xyz.shape[1], dtype=torch.int64)
    scores = torch.sigmoid(cls).max(dim=1, keepdim=True).values
    features = {"point_features": PointFeatures(xyz[0], pf, bi, 1),
                "point_scores": PointFeatures(xyz[0], scores, bi, 1)}
    valid = props.valid
    frame, slot = valid.nonzero(as_tuple=True)
    rois = props.boxes[frame, slot]
    s0 = clock()
    pooled = head.pool(features, rois, frame, 1)
    t["RoI pooling"] = clock() - s0
    s0 = clock()
    c, r = head.head(pooled)
    decode_residuals(r, rois)
    torch.sigmoid(c)
    t["refinement head"] = clock() - s0
    t["total (sum)"] = sum(t.values())
    return t, int(valid.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--data", type=_data_dir, default=DATA,
                    help="test data folder (default: tests/data)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import numba
    import torch

    det, cfg = _model()
    points = _points(args.data, cfg.model.rpn.point_cloud_range)
    all_threads = os.cpu_count() or 1
    columns = {}
    n_props = 0
    with torch.no_grad():
        for threads in sorted({1, all_threads}):
            torch.set_num_threads(threads)
            numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
            runs = [run_once(det, points) for _ in range(args.repeats + 1)][1:]
            n_props = runs[-1][1]
            columns[threads] = {k: 1e3 * statistics.median(r[0][k] for r in runs) for k in STAGES}
    print(f"PointRCNN (configs/kitti/pointrcnn.yaml) on KITTI 000008 (FOV crop, {len(points)} points in range "
          f"-> 16384 sampled), {n_props} proposals, median of {args.repeats} runs, ms\n")
    heads = " | ".join(f"{t} thread{'s' if t > 1 else ''}" for t in columns)
    print(f"| stage | {heads} |")
    print("|---|" + "---:|" * len(columns))
    for k in STAGES:
        print(f"| {k} | " + " | ".join(f"{columns[t][k]:.1f}" for t in columns) + " |")


if __name__ == "__main__":
    main()
