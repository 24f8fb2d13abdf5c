"""The numba.cuda points-in-boxes kernels, run under NUMBA_ENABLE_CUDASIM=1, equal the CPU kernels.

The simulator flag must be set before numba.cuda is first imported, so the check runs in a fresh
interpreter. Inputs are tiny: the simulator runs every thread in Python.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import numpy as np
    from numba import cuda
    assert cuda.simulator_enabled if hasattr(cuda, "simulator_enabled") else True
    from apro3d.box_ops import points as P

    rng = np.random.default_rng(0)
    checked = 0
    for dtype in (np.float32, np.float64):
        boxes = np.array([[0, 0, 0, 4, 2, 2, 0.4], [1, 0.5, 0, 2, 2, 2, -0.3],
                          [5, 5, 0.5, 1, 1, 1, 2.0], [-3, 2, 0, 2, 1, 1, 0.0]])
        points = np.concatenate([rng.uniform(-5, 7, (40, 3)),
                                 boxes[:, :3] + rng.uniform(-0.4, 0.4, (4, 3)),
                                 # exactly on faces of the axis-aligned box 3
                                 [[-4.0, 2.0, 0.0], [-3.0, 2.5, 0.5], [-2.0, 1.5, -0.5], [-2.0, 1.5, -0.75]]])
        points = np.column_stack([points, rng.uniform(0, 1, len(points))]).astype(dtype)
        for extra in (0.0, np.array([0.5, 0.0, 0.25])):
            params = P._box_params_numpy(boxes, np.broadcast_to(extra, (3,)).astype(np.float64))
            d_points = cuda.to_device(points)
            d_params = cuda.to_device(params)
            d_first = cuda.to_device(np.full(len(points), -7, dtype=np.int64))
            d_mask = cuda.to_device(np.full((len(points), len(boxes)), 9, dtype=np.uint8))
            P.launch_points_in_boxes_cuda(d_points, d_params, d_first, mask=False)
            P.launch_points_in_boxes_cuda(d_points, d_params, d_mask, mask=True)
            first = d_first.copy_to_host()
            mask = d_mask.copy_to_host()
            np.testing.assert_array_equal(first, P.points_in_boxes(points, boxes, extra=extra))
            np.testing.assert_array_equal(mask.astype(bool),
                                          P.points_in_boxes_mask(points, boxes, extra=extra))
            assert set(np.unique(mask)) <= {0, 1}
            assert first[-4:].tolist() == [3, 3, 3, -1], first[-4:]  # faces inclusive
            assert (first >= 0).sum() >= 7 and (first == -1).sum() >= 20
            checked += 1
    # an empty launch writes nothing
    out = cuda.to_device(np.full(0, -7, dtype=np.int64))
    P.launch_points_in_boxes_cuda(cuda.to_device(np.zeros((0, 3))), cuda.to_device(params), out, mask=False)
    print("CHECKED", checked)
    """
)


def test_cuda_kernels_match_cpu_under_simulator():
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1")
    result = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "CHECKED 4" in result.stdout
