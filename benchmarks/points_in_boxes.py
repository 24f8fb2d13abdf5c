"""Benchmark of apro3d.box_ops.points_in_boxes / points_in_boxes_mask on real KITTI scans.

    .venv/bin/python benchmarks/points_in_boxes.py [--runs 7] [--frame 000008] [--data DIR]

Points: a full KITTI velodyne scan from the test data (tests/data) (float32 x, y, z, reflectance,
~120k points). Boxes: the frame's labelled objects in the LiDAR frame (via ``camera_to_lidar``)
and M proposals drawn around them (centre sigma 0.6 m, sizes ±15 %, heading sigma 0.3 rad,
10 % uniform background boxes in the KITTI range), M = 100 and 512. Each entry is the median
wall time of ``--runs`` calls after a warm-up call (which also compiles the numba kernels);
"1 thread" is ``numba.set_num_threads(1)``, "all cores" every numba thread. The baseline is a
vectorised numpy brute force (every point in every box's frame). Results are checked against it
before timing; a mismatch aborts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numba
import numpy as np
from _timing import median_ms, one_and_all_threads

from apro3d.box_ops import camera_to_lidar, points_in_boxes, points_in_boxes_mask

REPO = Path(__file__).resolve().parents[1]


from _data import DATA  # noqa: E402  (benchmarks/ is on sys.path)
from _data import data_dir as _data_dir  # noqa: E402


def load_frame(root: Path, frame: str) -> tuple[np.ndarray, np.ndarray]:
    points = np.fromfile(root / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)
    calib = {}
    for line in (root / "calib" / f"{frame}.txt").read_text().splitlines():
        if ":" in line:
            key, rest = line.split(":", 1)
            calib[key] = np.array(rest.split(), dtype=np.float64)
    calib = {"P2": calib["P2"].reshape(3, 4), "R0_rect": calib["R0_rect"].reshape(3, 3),
             "Tr_velo_to_cam": calib["Tr_velo_to_cam"].reshape(3, 4)}
    cam = []
    for line in (root / "label_2" / f"{frame}.txt").read_text().splitlines():
        f = line.split()
        if f and f[0] != "DontCare":
            h, w, l, x, y, z, ry = (float(v) for v in f[8:15])
            cam.append([x, y, z, l, h, w, ry])
    return points, camera_to_lidar(np.array(cam), calib)


def proposals(rng: np.random.Generator, gt: np.ndarray, m: int) -> np.ndarray:
    n_bg = m // 10
    fg = gt[rng.integers(0, len(gt), m - n_bg)].copy()
    fg[:, 0:2] += 0.6 * rng.normal(size=(len(fg), 2))
    fg[:, 2] += 0.2 * rng.normal(size=len(fg))
    fg[:, 3:6] *= rng.uniform(0.85, 1.15, (len(fg), 3))
    fg[:, 6] += 0.3 * rng.normal(size=len(fg))
    bg = np.column_stack([rng.uniform(0, 70.4, n_bg), rng.uniform(-40, 40, n_bg),
                          rng.normal(-1, 0.2, n_bg), rng.normal(3.9, 0.3, n_bg),
                          rng.normal(1.6, 0.1, n_bg), rng.normal(1.56, 0.1, n_bg),
                          rng.uniform(-np.pi, np.pi, n_bg)])
    return np.concatenate([fg, bg])


def numpy_mask(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Brute force: (P, M) containment, every point in every box's frame."""
    p = points[:, :3].astype(np.float64)
    out = np.empty((len(p), len(boxes)), dtype=bool)
    for j, b in enumerate(boxes.astype(np.float64)):
        c, s = np.cos(b[6]), np.sin(b[6])
        d = p - b[:3]
        lx = d[:, 0] * c + d[:, 1] * s
        ly = d[:, 1] * c - d[:, 0] * s
        out[:, j] = (np.abs(lx) <= b[3] / 2) & (np.abs(ly) <= b[4] / 2) & (np.abs(d[:, 2]) <= b[5] / 2)
    return out


def numpy_first(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    mask = numpy_mask(points, boxes)
    return np.where(mask.any(axis=1), mask.argmax(axis=1), -1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--frame", default="000008", help="a frame with a full scan (tests/data: 000006, 000008)")
    parser.add_argument("--data", type=_data_dir, default=DATA, help="test data folder (default: tests/data)")
    args = parser.parse_args()
    if args.runs < 1:
        raise SystemExit("--runs must be positive")
    root = args.data / "kitti_samples" / "training"
    if not (root / "velodyne" / f"{args.frame}.bin").is_file():
        raise SystemExit(f"--frame: no full scan {root / 'velodyne' / (args.frame + '.bin')} (see --data)")
    points, gt = load_frame(root, args.frame)
    rng = np.random.default_rng(0)
    rows = []
    for m in (100, 512):
        boxes = proposals(rng, gt, m)
        for dtype in (np.float32, np.float64):
            p, b = points.astype(dtype), boxes.astype(dtype)
            ref = numpy_mask(p, b)
            if not (np.array_equal(points_in_boxes_mask(p, b), ref)
                    and np.array_equal(points_in_boxes(p, b), numpy_first(p, b))):
                raise SystemExit(f"{m} boxes, {dtype.__name__}: ours and the numpy brute force disagree")
            inside = int(ref.any(axis=1).sum())
            name = f"{len(p) // 1000}k x {m} {np.dtype(dtype).name}"
            first = one_and_all_threads(lambda p=p, b=b: points_in_boxes(p, b), args.runs)
            mask = one_and_all_threads(lambda p=p, b=b: points_in_boxes_mask(p, b), args.runs)
            base = median_ms(lambda p=p, b=b: numpy_first(p, b), max(3, args.runs // 2))
            rows.append((name, inside, *first, *mask, base))
    print(f"frame {args.frame}: {len(points)} points, {len(gt)} labelled boxes; "
          f"numba threads {numba.config.NUMBA_NUM_THREADS}; median of {args.runs} runs, ms")
    header = ("case", "pts in a box", "index 1 thr", "index all", "mask 1 thr", "mask all", "numpy brute")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name, inside, f1, fa, m1, ma, base in rows:
        print(f"| {name} | {inside} | {f1:.2f} | {fa:.2f} | {m1:.2f} | {ma:.2f} | {base:.1f} |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
