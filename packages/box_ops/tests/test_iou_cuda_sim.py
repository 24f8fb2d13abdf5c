"""The numba.cuda IoU / NMS kernels under the CUDA simulator, against the CPU kernels.

``NUMBA_ENABLE_CUDASIM`` must be set before ``numba.cuda`` is first imported, so the kernels run in
a subprocess that prints its results as JSON; the comparison happens here. The simulator runs
every CUDA thread as a Python thread, so the inputs are a handful of boxes chosen to reach every
branch of the clipper (disjoint, touching, nested both ways, partial, identical, turned by pi).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from apro3d.box_ops import iou_2d, iou_3d, iou_3d_aligned, iou_bev, iou_bev_aligned, nms_bev

A = np.array(
    [
        [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3],
        [0.5, 0.2, 0.3, 3.5, 1.8, 1.4, 0.3 + math.pi],
        [10.0, 10.0, 0.0, 1.0, 1.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 12.0, 10.0, 3.0, -0.7],
        [2.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0],
        [1.0, -0.5, 2.0, 0.01, 0.02, 0.5, 1.2],
    ]
)
B = np.array(
    [
        [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3],  # identical to A[0]
        [4.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0],  # touches A[4]
        [0.3, -0.1, 0.5, 1.0, 0.8, 1.0, 2.0],  # inside A[0] and A[3]
        [1.0, 1.0, -0.2, 3.0, 3.0, 2.0, math.pi / 4],
        [-30.0, 5.0, 0.0, 2.0, 4.0, 1.0, 0.1],  # far from everything
    ]
)
TALL = np.concatenate([A + [dx, 0, 0, 0, 0, 0, 0] for dx in (0.0, 0.5, 1.0)])  # 18 rows
IMG_A = np.array([[0.0, 0.0, 10.0, 10.0], [5.0, 5.0, 20.0, 30.0], [100.0, 0.0, 101.0, 1.0]])
IMG_B = np.array([[0.0, 0.0, 5.0, 10.0], [10.0, 0.0, 20.0, 10.0], [6.0, 6.0, 8.0, 8.0]])

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from numba import cuda
    from numba import config
    assert config.ENABLE_CUDASIM, "the simulator must be on"
    from apro3d.box_ops import _iou_cuda

    data = json.loads(sys.stdin.read())
    out = {}
    for dtype in ("float64", "float32"):
        a = cuda.to_device(np.array(data["a"], dtype=dtype))
        b = cuda.to_device(np.array(data["b"], dtype=dtype))
        for use_z, name in ((False, "bev"), (True, "3d")):
            m = cuda.to_device(np.zeros((len(data["a"]), len(data["b"])), dtype=dtype))
            _iou_cuda.iou_matrix(a, b, m, use_z)
            out[f"{name}_{dtype}"] = m.copy_to_host().tolist()
            al = cuda.to_device(np.zeros(len(data["b"]), dtype=dtype))
            a_head = cuda.to_device(np.array(data["a"][:len(data["b"])], dtype=dtype))
            _iou_cuda.iou_aligned(a_head, b, al, use_z)
            out[f"{name}_aligned_{dtype}"] = al.copy_to_host().tolist()
    # more rows than one 16 x 16 block holds: catches a grid laid out with rows and columns swapped
    tall = np.array(data["tall"])
    m = cuda.to_device(np.zeros((len(tall), 3)))
    _iou_cuda.iou_matrix(cuda.to_device(tall), cuda.to_device(np.array(data["b"][:3])), m, False)
    out["tall"] = m.copy_to_host().tolist()
    ia = cuda.to_device(np.array(data["img_a"]))
    ib = cuda.to_device(np.array(data["img_b"]))
    m = cuda.to_device(np.zeros((len(data["img_a"]), len(data["img_b"]))))
    _iou_cuda.iou_2d(ia, ib, m)
    out["iou_2d"] = m.copy_to_host().tolist()

    for k, (boxes, thr, max_keep) in enumerate(data["nms"]):
        boxes = np.array(boxes)
        n = len(boxes)
        words = _iou_cuda.nms_mask_words(n)
        mask = cuda.to_device(np.zeros((n, words), dtype=np.uint64))
        _iou_cuda.nms_mask(cuda.to_device(boxes), thr, mask)
        removed = cuda.to_device(np.zeros(words, dtype=np.uint64))
        keep = cuda.to_device(np.zeros(min(n, max_keep), dtype=np.int64))
        count = cuda.to_device(np.zeros(1, dtype=np.int64))
        _iou_cuda.nms_reduce(mask, max_keep, removed, keep, count, threads=8)
        c = int(count.copy_to_host()[0])
        out[f"nms_{k}"] = keep.copy_to_host()[:c].tolist()
        out[f"nms_mask_{k}"] = [[int(w) for w in row] for row in mask.copy_to_host()]
    print(json.dumps(out))
    """
)


def _nms_problems():
    rng = np.random.default_rng(0)
    # 70 boxes: the bitmask spans two 64-bit words, so the word/bit arithmetic is exercised.
    crowd = np.zeros((70, 7))
    crowd[:, 0:2] = rng.normal(scale=1.5, size=(70, 2))
    crowd[:, 3] = rng.uniform(2.0, 4.0, 70)
    crowd[:, 4] = rng.uniform(1.0, 2.0, 70)
    crowd[:, 5] = 1.5
    crowd[:, 6] = rng.uniform(-3, 3, 70)
    return [(np.r_[A, B], 0.1, 100), (crowd, 0.3, 100), (crowd, 0.0, 5)]


@pytest.fixture(scope="module")
def sim_results():
    problems = _nms_problems()
    payload = {
        "a": A.tolist(), "b": B.tolist(), "img_a": IMG_A.tolist(), "img_b": IMG_B.tolist(),
        "nms": [(boxes.tolist(), thr, k) for boxes, thr, k in problems], "tall": TALL.tolist(),
    }
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], input=json.dumps(payload), capture_output=True,
                          text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), problems


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_sim_iou_kernels_equal_cpu(sim_results, dtype):
    res, _ = sim_results
    a, b = A.astype(dtype), B.astype(dtype)
    tol = 1e-12 if dtype == "float64" else 1e-6
    bev = iou_bev(a, b)
    assert (bev > 0).sum() >= 6 and (bev == 0).sum() >= 6  # both sides of every test were taken
    np.testing.assert_allclose(res[f"bev_{dtype}"], bev, rtol=0, atol=tol)
    np.testing.assert_allclose(res[f"3d_{dtype}"], iou_3d(a, b), rtol=0, atol=tol)
    np.testing.assert_allclose(res[f"bev_aligned_{dtype}"], iou_bev_aligned(a[: len(b)], b), rtol=0, atol=tol)
    np.testing.assert_allclose(res[f"3d_aligned_{dtype}"], iou_3d_aligned(a[: len(b)], b), rtol=0, atol=tol)


@pytest.mark.slow
def test_sim_iou_2d_and_multi_block_grid_equal_cpu(sim_results):
    res, _ = sim_results
    want = iou_bev(TALL, B[:3])
    assert (want[16:] > 0).any()
    np.testing.assert_allclose(res["tall"], want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res["iou_2d"], iou_2d(IMG_A, IMG_B), rtol=0, atol=1e-12)


@pytest.mark.slow
def test_sim_nms_equals_cpu(sim_results):
    res, problems = sim_results
    for k, (boxes, thr, max_keep) in enumerate(problems):
        # the boxes were handed to the kernels in index order: treat that as the score order
        scores = np.arange(len(boxes), 0, -1, dtype=np.float64)
        np.testing.assert_array_equal(res[f"nms_{k}"], nms_bev(boxes, scores, thr, post_max_size=max_keep))
        # the bitmask itself: bit j of row i <=> j > i and IoU > thr
        iou = iou_bev(boxes, boxes)
        n = len(boxes)
        bits = np.zeros((n, n), dtype=bool)
        for i, row in enumerate(res[f"nms_mask_{k}"]):
            for w, word in enumerate(row):
                for jj in range(64):
                    if (word >> jj) & 1:
                        bits[i, w * 64 + jj] = True
        want = np.triu(iou > thr, k=1)
        np.testing.assert_array_equal(bits, want)
    assert len(res["nms_1"]) > 5 and len(res["nms_2"]) == 5
