"""One training step of each shipped synthetic config (configs/synthetic/*.yaml), CPU, batch 2.

A step is what the trainer does: forward with the ground truth, the sum of the losses, backward,
grad-norm clipping, AdamW + one-cycle step. Every model is built from its YAML and trained on the
same fixed batches: 2 x 2 frames of the synthetic world (``generate_frame(seed 0, index 0..3)``,
points and boxes cropped to the config's point-cloud range, no augmentation), the two batches
alternating. The models are stepped in turn inside one process (so that a busy machine slows them
alike); after one warm-up step each, the median of ``--repeats`` steps is printed per thread count,
wall clock and process CPU time (on a machine busier than its cores, wall time grows with the load
while CPU time stays close to the work done), with the ratio of each two-stage model to its RPN alone
(apro3d / second, parta2_rfe / parta2, pointrcnn_rfe / pointrcnn).

``--threads N`` sets torch's and numba's thread counts both: numba's OpenMP threading layer shares
libgomp with torch, and a parallel numba kernel launched with numba's count (all cores unless
NUMBA_NUM_THREADS says otherwise) would leave torch on that count too. The count torch really used
is checked after the steps.

    python benchmarks/train_step.py [--repeats 5] [--threads 1 2] [--configs second apro3d]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings
from pathlib import Path

import numba
import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs" / "synthetic"
BASE = {"apro3d": "second", "parta2_rfe": "parta2", "pointrcnn_rfe": "pointrcnn"}


def batches(cfg, n_batches: int = 2, batch_size: int = 2):
    """``n_batches`` (points with batch index (N, 5), GroundTruth) of consecutive synthetic frames."""
    from apro3d.box_ops.structures import GroundTruth
    from apro3d.datasets3d.synthetic.dataset import generate_frame

    rng = np.asarray(cfg.model.rpn.point_cloud_range, dtype=np.float64)
    classes = tuple(cfg.data.classes)
    out = []
    for k in range(n_batches):
        pts, boxes, labels = [], [], []
        for b in range(batch_size):
            f = generate_frame(cfg.data.synthetic.seed if cfg.data.synthetic else 0, k * batch_size + b)
            p = f.points
            p = p[((p[:, :3] >= rng[:3]) & (p[:, :3] < rng[3:])).all(1)]
            pts.append(np.concatenate([np.full((len(p), 1), b, np.float32), p.astype(np.float32)], 1))
            names = f.labels.labels.type
            ok = np.isin(names, classes) & np.isfinite(f.labels.boxes).all(1)
            bx = f.labels.boxes[ok]
            c = bx[:, :2]
            inside = ((c >= rng[:2]) & (c < rng[3:5])).all(1)
            boxes.append(torch.from_numpy(bx[inside][:, :7]).float())
            labels.append(torch.tensor([classes.index(n) for n in names[ok][inside]], dtype=torch.int64))
        m = max(1, max(len(x) for x in boxes))
        gt = GroundTruth(
            torch.zeros(batch_size, m, 7),
            torch.zeros(batch_size, m, dtype=torch.int64),
            torch.zeros(batch_size, m, dtype=torch.bool),
        )
        for b in range(batch_size):
            n = len(boxes[b])
            gt.boxes[b, :n], gt.labels[b, :n], gt.valid[b, :n] = boxes[b], labels[b], True
        out.append((torch.from_numpy(np.concatenate(pts)), gt))
    return out


class Stepper:
    """A model of one config with its optimiser, stepped the trainer's way."""

    def __init__(self, name: str):
        from apro3d.app.experiment import build_model, load_config
        from apro3d.app.optim import build_optimizer

        self.name = name
        cfg = load_config(CONFIGS / f"{name}.yaml")
        torch.manual_seed(0)
        self.model = build_model(cfg.model).train()
        self.optimizer, self.scheduler = build_optimizer(self.model.parameters(), cfg.optim, 10_000)
        self.clip = cfg.optim.grad_norm_clip
        self.cfg = cfg

    def step(self, batch) -> tuple[float, float]:
        """(wall seconds, process CPU seconds) of one step."""
        points, gt = batch
        t, c = time.perf_counter(), time.process_time()
        out = self.model(points, gt.boxes.shape[0], gt)
        total = sum(out.losses.values())
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.clip)
        self.optimizer.step()
        self.scheduler.step()
        return time.perf_counter() - t, time.process_time() - c


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--configs", nargs="+", default=None, help="config names (default: all shipped)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    names = args.configs or sorted(p.stem for p in CONFIGS.glob("*.yaml"))
    steppers = [Stepper(n) for n in names]
    data = {}
    for s in steppers:  # configs with the same data and range share their batches
        key = (tuple(s.cfg.model.rpn.point_cloud_range), s.cfg.data.synthetic)
        if key not in data:
            data[key] = batches(s.cfg)
        s.batches = data[key]
    print(f"torch {torch.__version__}, batch 2, median of {args.repeats} steps after 1 warm-up, "
          f"models alternated; load average {os.getloadavg()[0]:.1f}\n")
    print("| config | threads | step (ms) | CPU (ms) | vs RPN alone |")
    print("|---|---:|---:|---:|---:|")
    for threads in args.threads:
        torch.set_num_threads(threads)
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        times = {s.name: [] for s in steppers}
        for i in range(args.repeats + 1):
            for s in steppers:
                dt = s.step(s.batches[i % len(s.batches)])
                if i:
                    times[s.name].append(dt)
        if torch.get_num_threads() != threads:
            raise RuntimeError(f"torch ran on {torch.get_num_threads()} threads, not the {threads} asked for")
        med = {n: statistics.median(w for w, _ in t) * 1e3 for n, t in times.items()}
        cpu = {n: statistics.median(c for _, c in t) * 1e3 for n, t in times.items()}
        for n in names:
            ratio = f"{med[n] / med[BASE[n]]:.2f}x" if BASE.get(n) in med else ""
            print(f"| {n} | {threads} | {med[n]:.0f} | {cpu[n]:.0f} | {ratio} |", flush=True)


if __name__ == "__main__":
    main()
