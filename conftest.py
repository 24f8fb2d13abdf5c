"""Repository-wide pytest configuration: markers and shared data locations."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent


def _find_shared_data() -> Path:
    """APRO3D_SHARED_DATA, else ../shared/data beside the checkout, else the workplace's copy."""
    if "APRO3D_SHARED_DATA" in os.environ:
        return Path(os.environ["APRO3D_SHARED_DATA"])
    for candidate in (REPO_ROOT.parent / "shared" / "data", Path("/work/shared/data")):
        if candidate.is_dir():
            return candidate
    return REPO_ROOT.parent / "shared" / "data"


SHARED_DATA = _find_shared_data()


def _cuda_available() -> bool:
    try:
        import torch
    except ImportError:
        return False
    return torch.cuda.is_available()


def pytest_collection_modifyitems(config, items):
    if _cuda_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "needs_cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"shared test data not found at {SHARED_DATA} (set APRO3D_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def kitti_samples(shared_data: Path) -> Path:
    return shared_data / "kitti_samples"


@pytest.fixture(scope="session")
def nuscenes_samples(shared_data: Path) -> Path:
    return shared_data / "nuscenes_samples"


@pytest.fixture(scope="session")
def reference_dir(shared_data: Path) -> Path:
    return shared_data / "reference"
