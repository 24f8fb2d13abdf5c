"""``python -m apro3d.datasets3d.synthetic --out DIR --frames N --seed S [--split-val K]``."""

from __future__ import annotations

import argparse
import sys
import time


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m apro3d.datasets3d.synthetic",
        description="Write a seeded synthetic LiDAR dataset in the KITTI layout.")
    parser.add_argument("--out", required=True, help="dataset root to create")
    parser.add_argument("--frames", type=int, required=True, help="number of frames")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--split-val", type=int, default=0, metavar="K",
                        help="put the last K frames in ImageSets/val.txt (default 0)")
    parser.add_argument("--azimuth-step", type=float, default=None, metavar="DEG",
                        help="horizontal angle between firings, degrees (default 0.2)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    args = parser.parse_args(argv)

    from apro3d.datasets3d.synthetic.dataset import generate_dataset
    from apro3d.datasets3d.synthetic.lidar import LidarConfig

    lidar = LidarConfig.hdl64e() if args.azimuth_step is None else LidarConfig.hdl64e(
        azimuth_step_deg=args.azimuth_step)
    start = time.perf_counter()
    try:
        out = generate_dataset(args.out, args.frames, args.seed, args.split_val, lidar_config=lidar,
                               overwrite=args.overwrite)
    except ValueError as exc:
        parser.error(str(exc))
    print(f"wrote {args.frames} frames to {out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
