"""datasets3d throughput: synthetic frames generated, KITTI frames loaded, KITTI evaluation time.

    python benchmarks/datasets3d.py [--frames 40] [--eval-frames 500 3769] [--data DIR]

Prints one table. KITTI loading runs on the real frames of the test data (``--data``, default
tests/data: the 13 FOV-cropped frames of ImageSets/sample.txt) and on the synthetic set generated here.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


DATA = REPO / "tests" / "data"  # the repository's test data (tests/data/README.md)


def _data_dir(value: str) -> Path:
    """--data: a folder laid out like tests/data (kitti_samples/ImageSets/sample.txt ...)."""
    path = Path(value)
    if not (path / "kitti_samples" / "ImageSets" / "sample.txt").is_file():
        raise argparse.ArgumentTypeError(f"expected a folder with kitti_samples/ImageSets/sample.txt "
                                         f"(like tests/data), got {path}")
    return path


def bench_synthetic(out: Path, frames: int) -> tuple[list, Path]:
    from apro3d.datasets3d.synthetic import generate_dataset, generate_frame

    generate_frame(0, 0)  # compile (or load the cached) numba kernel outside the timing
    t = time.perf_counter()
    generate_dataset(out, frames, seed=0, val_frames=max(1, frames // 5))
    dt = time.perf_counter() - t
    rows = [("synthetic: generate + write (0.2° azimuth, 64 beams)", f"{frames} frames", f"{dt:.2f} s",
             f"{frames / dt:.1f} frames/s", f"200 frames ≈ {200 * dt / frames:.0f} s")]
    return rows, out


def bench_loading(name: str, root: Path, split: str, repeats: int, velodyne: str = "velodyne") -> list:
    from apro3d.datasets3d.augment import (
        Compose,
        GTSampler,
        RandomFlipX,
        RandomRotation,
        RandomScaling,
        build_gt_database,
    )
    from apro3d.datasets3d.batching import TorchFrameDataset
    from apro3d.datasets3d.kitti import KittiDataset

    ds = KittiDataset(root, split=split, velodyne=velodyne)
    for i in range(len(ds)):  # warm the file cache and compile outside the timing
        ds[i]
    rows = []
    n = len(ds) * repeats
    t = time.perf_counter()
    for _ in range(repeats):
        for i in range(len(ds)):
            ds[i]
    dt = time.perf_counter() - t
    rows.append((f"{name}: load (FOV crop, no augmentation)", f"{n} frames", f"{dt:.2f} s",
                 f"{n / dt:.1f} frames/s", ""))
    t = time.perf_counter()
    db = build_gt_database(ds)
    dt_db = time.perf_counter() - t
    rows.append((f"{name}: build_gt_database", f"{len(db)} objects", f"{dt_db:.2f} s", "", ""))
    aug = Compose([GTSampler(db, ds.classes, {"Car": 15, "Pedestrian": 10, "Cyclist": 10}, min_points=5),
                   RandomFlipX(), RandomRotation(), RandomScaling()])
    tds = TorchFrameDataset(ds, aug, seed=0)
    tds[0]
    t = time.perf_counter()
    for r in range(repeats):
        tds.set_epoch(r)
        for i in range(len(tds)):
            tds[i]
    dt = time.perf_counter() - t
    rows.append((f"{name}: load + GT sampling + flip/rotate/scale", f"{n} frames", f"{dt:.2f} s",
                 f"{n / dt:.1f} frames/s", ""))
    return rows


def _write_eval_set(root: Path, frames: int, rng: np.random.Generator) -> tuple[Path, Path]:
    from apro3d.datasets3d.kitti.labels import format_label_line

    gt_dir, dt_dir = root / "label_2", root / "results"
    gt_dir.mkdir(parents=True)
    dt_dir.mkdir()
    classes = ("Car", "Pedestrian", "Cyclist", "Van", "DontCare")
    dims = {"Car": (1.5, 1.6, 3.9), "Pedestrian": (1.75, 0.6, 0.8), "Cyclist": (1.7, 0.6, 1.8),
            "Van": (2.2, 1.9, 5.0), "DontCare": (-1, -1, -1)}
    for f in range(frames):
        gt, dt = [], []
        for _ in range(10):
            name = classes[int(rng.choice(5, p=[0.55, 0.2, 0.1, 0.05, 0.1]))]
            x1, y1 = rng.uniform(0, 1100), rng.uniform(100, 300)
            w, h = rng.uniform(15, 140), rng.uniform(15, 70)
            loc = (rng.uniform(-15, 15), 1.6, rng.uniform(5, 60))
            ry, trunc, occ = rng.uniform(-np.pi, np.pi), rng.choice([0.0, 0.2, 0.4]), int(rng.integers(0, 3))
            gt.append(format_label_line(name, trunc, occ, ry, (x1, y1, x1 + w, y1 + h), dims[name], loc, ry)
                      if name != "DontCare" else
                      format_label_line(name, -1, -1, -10, (x1, y1, x1 + w, y1 + h), dims[name],
                                        (-1000, -1000, -1000), -10))
            if name != "DontCare" and len(dt) < 45:
                j = rng.normal(0, 0.3, 3)
                dt.append(format_label_line(name if name != "Van" else "Car", 0, 0, ry,
                                            (x1 + j[0] * 5, y1 + j[1] * 5, x1 + w, y1 + h), dims[name],
                                            (loc[0] + j[0], loc[1], loc[2] + j[2]), ry + j[1] * 0.2,
                                            float(rng.random())))
        while len(dt) < 50:  # false positives
            name = ("Car", "Pedestrian", "Cyclist")[int(rng.integers(0, 3))]
            x1, y1 = rng.uniform(0, 1100), rng.uniform(100, 300)
            dt.append(format_label_line(name, 0, 0, 0.0, (x1, y1, x1 + 40, y1 + 30), dims[name],
                                        (rng.uniform(-15, 15), 1.6, rng.uniform(5, 60)), 0.0,
                                        float(rng.random() * 0.5)))
        (gt_dir / f"{f:06d}.txt").write_text("\n".join(gt) + "\n")
        (dt_dir / f"{f:06d}.txt").write_text("\n".join(dt) + "\n")
    return gt_dir, dt_dir


def bench_evaluation(tmp: Path, sizes: list[int]) -> list:
    try:
        from apro3d.datasets3d.kitti import evaluate
    except (ImportError, AttributeError) as exc:
        return [("KITTI evaluate", "-", "-", "-", f"not available: {exc}")]
    rows = []
    rng = np.random.default_rng(0)
    gt_dir, dt_dir = _write_eval_set(tmp / "eval", max(sizes), rng)
    ids = [f"{i:06d}" for i in range(max(sizes))]
    evaluate(gt_dir, dt_dir, ids[:20])  # compile the kernels outside the timing
    for n in sizes:
        t = time.perf_counter()
        res = evaluate(gt_dir, dt_dir, ids[:n])
        dt = time.perf_counter() - t
        car = res["Car"]["3d"]["R40"]["moderate"]
        rows.append(("KITTI evaluate (10 GT, 50 detections per frame)", f"{n} frames", f"{dt:.2f} s",
                     f"{n / dt:.0f} frames/s", f"Car 3D R40 moderate {car:.2f}"))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=40, help="synthetic frames to generate (default 40)")
    p.add_argument("--eval-frames", type=int, nargs="+", default=[500, 3769])
    p.add_argument("--data", type=_data_dir, default=DATA, help="test data folder (default: tests/data)")
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        syn_rows, syn_root = bench_synthetic(tmp / "synthetic", args.frames)
        rows += syn_rows
        kitti = args.data / "kitti_samples"
        n_real = len((kitti / "ImageSets" / "sample.txt").read_text().split())
        rows += bench_loading(f"real KITTI samples ({n_real}, velodyne_reduced)", kitti, "sample", repeats=3,
                              velodyne="velodyne_reduced")
        rows += bench_loading(f"synthetic KITTI ({args.frames})", syn_root, "trainval", repeats=1)
        rows += bench_evaluation(tmp, args.eval_frames)
    header = ("what", "size", "time", "rate", "note")
    widths = [max(len(str(r[i])) for r in [*rows, header]) for i in range(5)]
    print(f"datasets3d benchmark ({os.cpu_count()} CPUs visible, numba threads: "
          f"{os.environ.get('NUMBA_NUM_THREADS', 'default')})")
    for r in [header, tuple("-" * w for w in widths), *rows]:
        print(" | ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
