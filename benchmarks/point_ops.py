"""Benchmark of apro3d.box_ops.point_ops on a real KITTI frame at PointRCNN's sizes.

    .venv/bin/python benchmarks/point_ops.py [--runs 5] [--frame 000008] [--batch 1] [--data DIR]

Points: the frame's official FOV crop (``velodyne_reduced``, float32 x, y, z) sampled to 16384
points as PointRCNN's data pipeline does (without replacement when the crop has enough points).
Centres of the ball queries and the known points of three-NN are the frame's FPS picks
(16384 -> 4096), as in the first set-abstraction level. The last two rows are the refinement
head's shapes: ``--rois`` small clouds of 512 points (resampled from the frame, centred and scaled
to car size), FPS to 128 and a ball query around those. Each entry is the median wall time of
``--runs`` calls after a warm-up call (which also compiles the numba kernels); "1 thread" is
``numba.set_num_threads(1)``, "all cores" every numba thread. The baseline is a straightforward
numpy/torch version (CPU, torch's own threads): for FPS the textbook loop in numpy (vectorised over
the points), ``torch.cdist`` (direct differences, chunked) + ``topk`` for ball query and three-NN,
``gather`` for grouping and interpolation. Ours is checked against the baseline before timing; a
mismatch aborts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numba
import numpy as np
import torch
from _timing import median_ms, one_and_all_threads

from apro3d.box_ops import ball_query, farthest_point_sample, group_points, three_interpolate, three_nn

REPO = Path(__file__).resolve().parents[1]
CHUNK = 1024  # centres per cdist chunk in the baselines (keeps the distance matrix ~64 MB)


from _data import DATA  # noqa: E402  (benchmarks/ is on sys.path)
from _data import data_dir as _data_dir  # noqa: E402


def load_points(data: Path, frame: str, n: int, seed: int) -> np.ndarray:
    path = data / "kitti_samples" / "training" / "velodyne_reduced" / f"{frame}.bin"
    if not path.is_file():
        raise SystemExit(f"--frame: no FOV crop {path} (see --data)")
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]
    rng = np.random.default_rng(seed)
    return np.ascontiguousarray(pts[rng.choice(len(pts), n, replace=len(pts) < n)])


# ------------------------------------------------------------------------------------------------
# straightforward torch baselines
# ------------------------------------------------------------------------------------------------

def numpy_fps(xyz: np.ndarray, s: int) -> np.ndarray:
    """The textbook loop (vectorised over points and frames; numpy beats torch's per-op overhead)."""
    b, n, _ = xyz.shape
    x, y, z = (np.ascontiguousarray(xyz[..., a], dtype=np.float64) for a in range(3))
    dist = np.full((b, n), np.inf)
    out = np.empty((b, s), dtype=np.int64)
    pick = np.zeros(b, dtype=np.int64)
    rows = np.arange(b)
    for t in range(s):
        out[:, t] = pick
        dx = x - x[rows, pick][:, None]
        dy = y - y[rows, pick][:, None]
        dz = z - z[rows, pick][:, None]
        np.minimum(dist, dx * dx + dy * dy + dz * dz, out=dist)
        pick = dist.argmax(axis=1)
    return out


def torch_ball_query(xyz: torch.Tensor, centers: torch.Tensor, radius: float, k: int):
    if xyz.shape[0] > 1:  # frame by frame keeps the distance matrices small
        parts = [torch_ball_query(xyz[i:i + 1], centers[i:i + 1], radius, k) for i in range(xyz.shape[0])]
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    b, n, _ = xyz.shape
    idx_all, cnt_all = [], []
    ar = torch.arange(n)
    for lo in range(0, centers.shape[1], CHUNK):
        c = centers[:, lo:lo + CHUNK].double()
        d = torch.cdist(c, xyz.double(), compute_mode="donot_use_mm_for_euclid_dist")
        inside = d * d < radius * radius
        keyed = torch.where(inside, ar, n)  # the first K hits in index order = the K smallest keys
        first = keyed.topk(k, dim=2, largest=False, sorted=True).values
        cnt = inside.sum(dim=2).clamp(max=k)
        pad = torch.where(cnt > 0, first[..., 0], 0)[..., None]
        slot = torch.arange(k)
        idx_all.append(torch.where(slot < cnt[..., None], first, pad))
        cnt_all.append(cnt)
    return torch.cat(idx_all, 1), torch.cat(cnt_all, 1)


def torch_three_nn(unknown: torch.Tensor, known: torch.Tensor):
    dist, idx = [], []
    for lo in range(0, unknown.shape[1], CHUNK):
        d = torch.cdist(unknown[:, lo:lo + CHUNK].double(), known.double(),
                        compute_mode="donot_use_mm_for_euclid_dist")
        v, i = d.topk(3, dim=2, largest=False, sorted=True)
        dist.append(v.to(unknown.dtype))
        idx.append(i)
    return torch.cat(dist, 1), torch.cat(idx, 1)


def torch_group(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    b, c, _ = features.shape
    s, k = idx.shape[1:]
    return features.gather(2, idx.reshape(b, 1, s * k).expand(b, c, s * k)).reshape(b, c, s, k)


def torch_interpolate(features: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    b, c, _ = features.shape
    n = idx.shape[1]
    out = 0
    for j in range(3):
        out = out + weight[:, None, :, j] * features.gather(2, idx[:, None, :, j].expand(b, c, n))
    return out


# ------------------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--frame", default="000008")
    parser.add_argument("--data", type=_data_dir, default=DATA, help="test data folder (default: tests/data)")
    parser.add_argument("--batch", type=int, default=1, help="frames per call (copies of the frame, resampled)")
    parser.add_argument("--rois", type=int, default=128, help="ROIs per call in the refinement-head rows")
    args = parser.parse_args()
    if args.runs < 1 or args.batch < 1 or args.rois < 1:
        raise SystemExit("--runs, --batch and --rois must be positive")
    xyz = np.stack([load_points(args.data, args.frame, 16384, seed) for seed in range(args.batch)])
    xyz_t = torch.from_numpy(xyz)
    rng = np.random.default_rng(0)
    slow_runs = max(1, min(3, args.runs))
    rows = []

    def row(name, ours, base, target=""):
        one, allc = one_and_all_threads(ours, args.runs)
        rows.append((name, one, allc, median_ms(base, slow_runs), target))

    # FPS
    picks = farthest_point_sample(xyz, 4096)
    if not np.array_equal(picks, numpy_fps(xyz, 4096)):
        raise SystemExit("FPS: ours and the numpy loop disagree")
    row("FPS 16384 -> 4096", lambda: farthest_point_sample(xyz, 4096), lambda: numpy_fps(xyz, 4096), "< 60")
    centers = np.ascontiguousarray(np.take_along_axis(xyz, picks[..., None], axis=1))
    centers_t = torch.from_numpy(centers)

    # ball query
    for radius, k, target in ((0.5, 32, "< 30"), (1.0, 16, ""), (0.1, 16, ""), (4.0, 32, "")):
        idx, count = ball_query(xyz, centers, radius, k)
        ref_idx, ref_count = torch_ball_query(xyz_t, centers_t, radius, k)
        if not (torch.equal(torch.from_numpy(idx), ref_idx) and torch.equal(torch.from_numpy(count), ref_count)):
            raise SystemExit(f"ball query r {radius} K {k}: ours and the cdist version disagree")
        row(f"ball query 4096 x 16384, r {radius}, K {k}",
            lambda r=radius, k=k: ball_query(xyz, centers, r, k),
            lambda r=radius, k=k: torch_ball_query(xyz_t, centers_t, r, k), target)

    # three-NN: every point against the 4096 FPS picks
    dist, nn_idx = three_nn(xyz, centers)
    ref_dist, ref_nn = torch_three_nn(xyz_t, centers_t)
    # topk does not promise the lower index among equal distances (the picks are themselves
    # points, so distance-0 ties do not occur; duplicates in the frame would make them)
    if not (torch.equal(torch.from_numpy(nn_idx), ref_nn) and torch.allclose(torch.from_numpy(dist), ref_dist)):
        raise SystemExit("three-NN: ours and the cdist version disagree")
    row("three-NN 16384 x 4096", lambda: three_nn(xyz, centers), lambda: torch_three_nn(xyz_t, centers_t))

    # grouping: 64 channels at the r 0.5 / K 32 balls
    feats = rng.normal(size=(args.batch, 64, 16384)).astype(np.float32)
    feats_t = torch.from_numpy(feats)
    gidx, _ = ball_query(xyz, centers, 0.5, 32)
    gidx_t = torch.from_numpy(gidx)
    if not torch.equal(torch.from_numpy(group_points(feats, gidx)), torch_group(feats_t, gidx_t)):
        raise SystemExit("group_points: ours and gather disagree")
    row("group_points 64 ch, 4096 x 32", lambda: group_points(feats, gidx), lambda: torch_group(feats_t, gidx_t))

    # interpolation: 128 channels from the 4096 picks back to 16384 points
    w = 1.0 / (dist + 1e-8)
    w = (w / w.sum(-1, keepdims=True)).astype(np.float32)
    kfeats = rng.normal(size=(args.batch, 128, 4096)).astype(np.float32)
    kf_t, w_t, nn_t = torch.from_numpy(kfeats), torch.from_numpy(w), torch.from_numpy(nn_idx)
    if not torch.allclose(torch.from_numpy(three_interpolate(kfeats, nn_idx, w)),
                          torch_interpolate(kf_t, nn_t, w_t), rtol=1e-5, atol=1e-6):
        raise SystemExit("three_interpolate: ours and gather disagree")
    row("three_interpolate 128 ch, 4096 -> 16384", lambda: three_interpolate(kfeats, nn_idx, w),
        lambda: torch_interpolate(kf_t, nn_t, w_t))

    # PointRCNN's refinement head: set abstraction inside each ROI (512 points per ROI, 128
    # centres, r 0.2, K 16), many small frames at once
    rois = np.stack([load_points(args.data, args.frame, 16384, seed)[:512] for seed in range(100, 100 + args.rois)])
    rois = rois - rois.mean(axis=1, keepdims=True)  # a canonical frame per ROI
    rois *= np.float32(0.25)  # ~car-sized clouds
    roi_picks = farthest_point_sample(rois, 128)
    if not np.array_equal(roi_picks, numpy_fps(rois, 128)):
        raise SystemExit("FPS (ROIs): ours and the numpy loop disagree")
    row(f"FPS {args.rois} ROIs x 512 -> 128", lambda: farthest_point_sample(rois, 128),
        lambda: numpy_fps(rois, 128))
    roi_centres = np.ascontiguousarray(np.take_along_axis(rois, roi_picks[..., None], axis=1))
    rois_t, roi_centres_t = torch.from_numpy(rois), torch.from_numpy(roi_centres)
    idx, count = ball_query(rois, roi_centres, 0.2, 16)
    ref_idx, ref_count = torch_ball_query(rois_t, roi_centres_t, 0.2, 16)
    if not (torch.equal(torch.from_numpy(idx), ref_idx) and torch.equal(torch.from_numpy(count), ref_count)):
        raise SystemExit("ball query (ROIs): ours and the cdist version disagree")
    row(f"ball query {args.rois} ROIs x (128 x 512), r 0.2, K 16", lambda: ball_query(rois, roi_centres, 0.2, 16),
        lambda: torch_ball_query(rois_t, roi_centres_t, 0.2, 16))

    print(f"frame {args.frame} (FOV crop sampled to 16384 points), batch {args.batch}; "
          f"numba threads {numba.config.NUMBA_NUM_THREADS}, torch threads {torch.get_num_threads()}; "
          f"median of {args.runs} runs ({slow_runs} for the torch baseline), ms")
    header = ("op", "ours 1 thread", "ours all cores", "numpy/torch baseline", "target")
    print("| " + " | ".join(header) + " |")
    print("|---|---:|---:|---:|---|")
    for name, one, allc, base, target in rows:
        print(f"| {name} | {one:.2f} | {allc:.2f} | {base:.1f} | {target} |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
