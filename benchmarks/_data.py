"""Where the benchmarks find real frames: the repository's test data, or a folder given by --data."""

from __future__ import annotations

import argparse
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"  # tests/data/README.md says what is there


def data_dir(value: str) -> Path:
    """--data: a folder laid out like tests/data (kitti_samples/training/...)."""
    path = Path(value)
    if not (path / "kitti_samples" / "training").is_dir():
        raise argparse.ArgumentTypeError(f"expected a folder with kitti_samples/training (like tests/data), got {path}")
    return path
