"""Small configurations and inputs shared by the voxel_backbones tests."""

from __future__ import annotations

import dataclasses
import warnings

import numba
import pytest
import torch

from apro3d.voxel_backbones.presets import KITTI_CLASSES, SYNTHETIC
from apro3d.voxel_backbones.second import SECONDConfig
from apro3d.voxel_backbones.voxelizer import VoxelizerConfig

# A 6.4 x 6.4 x 4 m world at 0.1 m: grid 64 x 64 x 40, BEV map 8 x 8. Small enough for a CPU unit test,
# deep enough in z (40 voxels) for the real layer structure.
TINY_RANGE = (0.0, -3.2, -3.0, 6.4, 3.2, 1.0)


def tiny_config(**changes) -> SECONDConfig:
    cfg = SECONDConfig(
        voxelizer=VoxelizerConfig(point_cloud_range=TINY_RANGE, voxel_size=(0.1, 0.1, 0.1),
                                  max_points_per_voxel=5, max_voxels_train=4000, max_voxels_test=6000),
        head=dataclasses.replace(SYNTHETIC.head, classes=KITTI_CLASSES),
        num_point_features=4,
    )
    return dataclasses.replace(cfg, **changes)


def random_points(n_per_frame: int, batch_size: int, rng: torch.Generator, point_range=TINY_RANGE) -> torch.Tensor:
    lo = torch.tensor(point_range[:3])
    hi = torch.tensor(point_range[3:])
    frames = []
    for b in range(batch_size):
        xyz = lo + torch.rand(n_per_frame, 3, generator=rng) * (hi - lo) * 0.999
        r = torch.rand(n_per_frame, 1, generator=rng)
        frames.append(torch.cat([torch.full((n_per_frame, 1), float(b)), xyz, r], dim=1))
    return torch.cat(frames)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # these tests run tiny tensors: on a shared 2-core machine, intra-op threads only add contention
    # (an 8 x 8 conv is ~15x slower with 2 threads under load); restored so other packages are unaffected
    # numba's too: a parallel box_ops kernel sets the shared OpenMP thread count to numba's (all
    # cores unless NUMBA_NUM_THREADS says otherwise), which torch then uses as well
    before = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    yield
    torch.set_num_threads(before[0])
    numba.set_num_threads(before[1])


@pytest.fixture(autouse=True)
def _quiet_spconv_dense_warning():
    # spconv 2.3.6's SparseConvTensor.dense() indexes with a list (a torch UserWarning, not ours)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Using a non-tuple sequence", category=UserWarning)
        yield


@pytest.fixture
def make_tiny_config():
    """Factory: ``make_tiny_config(**changes) -> SECONDConfig`` over ``TINY_RANGE``."""
    return tiny_config


@pytest.fixture
def make_points():
    """Factory: ``make_points(n_per_frame, batch_size, generator, point_range=TINY_RANGE)``."""
    return random_points


@pytest.fixture
def tiny_range():
    return TINY_RANGE
