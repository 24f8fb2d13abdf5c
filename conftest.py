"""Repository-wide pytest configuration: markers and the test data (tests/data, see its README)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent

# `make test` runs the suite on pytest-xdist workers, one per core. A worker left on torch's default
# (all cores) shares those cores with the other workers' threads, and this suite's small CPU matmuls
# run several times slower oversubscribed than on one thread each; so each worker, and any process a
# test starts, gets one OpenMP thread unless the caller chose a count. (Set before any test module
# imports torch: xdist names the worker in PYTEST_XDIST_WORKER before it reads this file.) numba's own
# count is left alone: the kernel-path tests compare its parallel and serial paths.
if os.environ.get("PYTEST_XDIST_WORKER") and "OMP_NUM_THREADS" not in os.environ:
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ.setdefault("MKL_NUM_THREADS", "1")


def _test_data() -> Path:
    """tests/data of this checkout, or the copy named by APRO3D_TEST_DATA (same layout)."""
    override = os.environ.get("APRO3D_TEST_DATA")
    return Path(override) if override else REPO_ROOT / "tests" / "data"


TEST_DATA = _test_data()


def _cuda_available() -> bool:
    try:
        import torch
    except ImportError:
        return False
    return torch.cuda.is_available()


def _heavy_minutes(item) -> float:
    mark = item.get_closest_marker("heavy")
    return float(mark.kwargs.get("minutes", 0.0)) if mark else 0.0


def heavy_first(items: list, workers: int) -> list:
    """``items`` reordered so that the ``heavy`` tests open the blocks of tests that xdist's
    ``worksteal`` scheduler hands the workers at the start (it splits the collection into ``workers``
    contiguous blocks, the first ``n // workers`` items to the first worker, and so on; an idle worker
    later steals from the end of a busy one's block). Longest first, each heavy test goes to the
    block with the fewest heavy minutes so far (longest-processing-time assignment), so the longest
    test has a worker of its own and the others share the remaining ones. Without this the longest
    test could start last on a worker and alone decide the suite's wall time. The other items keep
    their order."""
    heavy = sorted((it for it in items if _heavy_minutes(it) > 0), key=_heavy_minutes, reverse=True)
    if workers < 2 or not heavy:
        return list(items)
    heavy_ids = {id(it) for it in heavy}
    rest = [it for it in items if id(it) not in heavy_ids]
    sizes, left = [], len(items)
    for k in range(workers):  # the block sizes of WorkStealingScheduling.check_schedule
        size = left // (workers - k)
        sizes.append(size)
        left -= size
    blocks: list[list] = [[] for _ in range(workers)]
    load = [0.0] * workers
    for it in heavy:
        k = min(range(workers), key=lambda j: (load[j], j))
        blocks[k].append(it)
        load[k] += _heavy_minutes(it)
    out: list = []
    for k in range(workers):
        out += blocks[k]
        take = max(0, sizes[k] - len(blocks[k]))
        out += rest[:take]
        rest = rest[take:]
    return out + rest


def pytest_collection_modifyitems(config, items):
    # under xdist (each worker collects; every worker computes the same order, as xdist requires)
    if os.environ.get("PYTEST_XDIST_WORKER"):
        items[:] = heavy_first(items, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    if _cuda_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "needs_cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The test data folder: kitti_samples/, nuscenes_samples/, reference/."""
    if not TEST_DATA.is_dir():
        where = "APRO3D_TEST_DATA" if "APRO3D_TEST_DATA" in os.environ else "the checkout"
        pytest.fail(f"test data not found at {TEST_DATA} (from {where}); tests/data is part of the "
                    "repository: restore it with git, or point APRO3D_TEST_DATA at a copy of it")
    return TEST_DATA


@pytest.fixture(scope="session")
def kitti_samples(shared_data: Path) -> Path:
    return shared_data / "kitti_samples"


@pytest.fixture(scope="session")
def nuscenes_samples(shared_data: Path) -> Path:
    return shared_data / "nuscenes_samples"


@pytest.fixture(scope="session")
def reference_dir(shared_data: Path) -> Path:
    return shared_data / "reference"


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """A full KITTI object dataset, for the checks on frames whose full scans the repo cannot carry."""
    root = os.environ.get("APRO3D_KITTI_ROOT")
    if not root:
        pytest.skip("needs full KITTI scans that tests/data does not carry: set APRO3D_KITTI_ROOT to a "
                    "KITTI object dataset root (training/velodyne, training/label_2, training/calib)")
    path = Path(root)
    if not (path / "training" / "velodyne").is_dir():
        pytest.fail(f"APRO3D_KITTI_ROOT: expected a KITTI root with training/velodyne, got {path}")
    return path


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """A 4-frame synthetic world (2 train, 2 val, seed 5, a coarse 0.4 degree scan), generated once per
    session for every test that trains or evaluates end to end. Read-only by convention: a test that
    must change a dataset makes its own."""
    from apro3d.datasets3d.synthetic import LidarConfig, generate_dataset

    root = tmp_path_factory.mktemp("tiny_world") / "synthetic"
    generate_dataset(root, frames=4, seed=5, val_frames=2, lidar_config=LidarConfig.hdl64e(azimuth_step_deg=0.4))
    return root
