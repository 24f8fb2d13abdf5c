"""A numba kernel does not change torch's intra-op thread count (``box_ops.numba_threads``).

numba's ``omp`` threading layer shares the OpenMP runtime with torch; a pool started by the first
parallel kernel call left torch on numba's thread count (measured: ``torch.set_num_threads(1)``,
then the first ``pool_points`` call, then ``torch.get_num_threads()`` 2). That is what made the DDP
test's one-process oracle (``apps/tests/test_ddp_model.py``) normalise BatchNorm on 2 threads while
the ranks' first step ran on 1. The case runs in a fresh interpreter (the pool starts once per process)
with numba's count (2) above torch's (1); it failed before ``start_numba_threads``.
"""

from __future__ import annotations

import os
import subprocess
import sys

POOL = """
import torch
torch.set_num_threads(1)
from apro3d.box_ops.structures import PointFeatures
from apro3d.roi_refiners.pooling import pool_points
g = torch.Generator().manual_seed(0)
xyz = torch.rand(20000, 3, generator=g) * 20
points = PointFeatures(xyz=xyz, features=torch.rand(20000, 8, generator=g),
                       batch_index=torch.zeros(20000, dtype=torch.int64), stride=1)
rois = torch.cat([torch.rand(64, 3, generator=g) * 20, torch.full((64, 3), 3.0), torch.zeros(64, 1)], 1)
pool_points(points, rois, torch.zeros(64, dtype=torch.int64), 32, (0.5, 0.5, 0.5), 1)
print(torch.get_num_threads())
"""

def _run(code: str) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.split()[-1]


def test_pooling_keeps_torchs_thread_count():
    assert _run(POOL) == "1"
