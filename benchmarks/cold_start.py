"""Benchmark of the first call of every public ``apro3d.box_ops`` function in a fresh process.

    python benchmarks/cold_start.py [--threads N] [--only NAME ...] [--repeat R]

What a user meets right after ``pip install ./packages/box_ops``: the numba kernels are compiled on
first use and cached on disk (``njit(cache=True)``), so the very first call of a function pays
numba's compile, and the first call in any later process pays loading the cache.

For each function, two fresh Python processes (subprocesses) share one new, empty
``NUMBA_CACHE_DIR`` (a temp dir, removed afterwards):

- cold: the cache is empty. ``import s`` is ``import apro3d.box_ops`` plus resolving the name
  (the lazy import of its submodule); ``cold first call s`` is the first call on a small,
  KITTI-like input at the function's default dtype (float32 numpy arrays; synthetic data built
  before the clock starts, so nothing outside the checkout is read);
- warm: a second process with the same cache dir (filled by the cold run); ``warm first call s``.

With ``--repeat R`` each pair of processes runs R times (each time with a new empty cache) and the
table shows the smallest time of each column (the machine's other load only ever adds time).

Targets: cold first call <= 2 s, warm first call <= 0.3 s. Two extra rows show what bounds any
numba-backed function, whatever its kernels: ``numba import`` (a fresh ``import numba``, which the
lazy import of a kernel module pays once per process), and ``floor: one tiny njit kernel`` (the
first call of a one-line ``njit(cache=True)`` function: numba's compiler and cache start-up).
Run it while the machine is quiet and say the load (``uptime``) with the table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

COLD_TARGET_S = 2.0
WARM_TARGET_S = 0.3

# name -> python source of the call, run with ``np`` (numpy), ``f`` (the function) and the inputs
# of ``_inputs`` in scope
CALLS = {
    "iou_bev": "f(boxes, gt)",
    "iou_3d": "f(boxes, gt)",
    "iou_bev_aligned": "f(boxes, boxes_b)",
    "iou_3d_aligned": "f(boxes, boxes_b)",
    "iou_2d": "f(img_a, img_b)",
    "nms_bev": "f(boxes, scores, 0.7, post_max_size=100)",
    "multiclass_nms": "f(boxes, scores, labels, [0.7, 0.5, 0.5], post_max_size=100)",
    "points_in_boxes": "f(points, gt)",
    "points_in_boxes_mask": "f(points, gt)",
    "farthest_point_sample": "f(xyz, 512)",
    "ball_query": "f(xyz, centers, 0.8, 16)",
    "group_points": "f(features, idx)",
    "three_nn": "f(xyz, centers)",
    "three_interpolate": "f(known_features, nn_idx, nn_weight)",
    "corners": "f(boxes)",
    "bev_corners": "f(boxes)",
    "rotate_points_z": "f(points3[None], np.float32([0.3]))",
    "points_to_box_frame": "f(points3[:64], boxes[:64])",
    "limit_period": "f(boxes[:, 6])",
    "enlarge": "f(boxes, np.float32([0.2, 0.2, 0.2]))",
    "camera_to_lidar": "f(boxes_cam, calib)",
    "lidar_to_camera": "f(boxes, calib)",
    "lidar_points_to_rect": "f(points3, calib)",
    "rect_points_to_lidar": "f(points3, calib)",
    "project_to_image": "f(points_rect, calib['P2'])",
}

# What the inputs are, for the docs and the table's footer.
INPUTS = (
    "boxes: 200 proposals (float32 (200, 7)) scattered around gt: 16 KITTI-sized objects in "
    "[0, 70] x [-40, 40] m; aligned: 200 pairs; image boxes 200 x 16; nms: 200 boxes, 3 labels; "
    "points: 8192 (float32 (8192, 4)); point ops: one frame of 4096 points, 512 centres, "
    "K = 16, 16 channels"
)

_INPUT_SOURCE = r"""
import numpy as np
rng = np.random.default_rng(0)
def _boxes(n):
    xyz = np.stack([rng.uniform(0, 70, n), rng.uniform(-40, 40, n), rng.uniform(-2, 0, n)], 1)
    size = np.stack([rng.uniform(3.2, 4.8, n), rng.uniform(1.5, 1.9, n), rng.uniform(1.4, 1.7, n)], 1)
    return np.concatenate([xyz, size, rng.uniform(-np.pi, np.pi, (n, 1))], 1).astype(np.float32)
gt = _boxes(16)
boxes = gt[rng.integers(0, 16, 200)].copy()
boxes[:, :3] += rng.normal(0, 0.6, (200, 3)).astype(np.float32)
boxes[:, 6] += rng.normal(0, 0.3, 200).astype(np.float32)
boxes_b = boxes + rng.normal(0, 0.2, boxes.shape).astype(np.float32)
boxes_b[:, 3:6] = np.abs(boxes_b[:, 3:6]) + 0.1
scores = rng.random(200).astype(np.float32)
labels = rng.integers(0, 3, 200)
img_a = np.sort(rng.uniform(0, 1200, (200, 2, 2)), 1).reshape(200, 4)
img_a = (img_a + np.float64([0, 0, 1, 1])).astype(np.float32)
img_b = img_a[:16] + np.float32(5.0)
points = np.concatenate([rng.uniform(0, 70, (8192, 1)), rng.uniform(-40, 40, (8192, 1)),
                         rng.uniform(-2.5, 1.0, (8192, 1)), rng.random((8192, 1))], 1).astype(np.float32)
points3 = np.ascontiguousarray(points[:, :3])
xyz = points3[None, :4096].copy()
centers = xyz[:, :512].copy()
features = rng.standard_normal((1, 16, 4096)).astype(np.float32)
idx = rng.integers(0, 4096, (1, 512, 16))
known_features = rng.standard_normal((1, 16, 512)).astype(np.float32)
nn_idx = rng.integers(0, 512, (1, 4096, 3))
nn_weight = np.full((1, 4096, 3), 1.0 / 3.0, dtype=np.float32)
calib = {
    "P2": np.float64([[721.5, 0, 609.6, 44.9], [0, 721.5, 172.9, 0.2], [0, 0, 1, 0.003]]),
    "R0_rect": np.eye(3),
    "Tr_velo_to_cam": np.float64([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27]]),
}
boxes_cam = np.concatenate([boxes[:, [1, 2, 0]] * np.float32([-1, -1, 1]), boxes[:, [3, 5, 4]],
                            boxes[:, 6:7]], 1).astype(np.float32)
points_rect = (points3 + np.float32([0, 0, 80])).astype(np.float32)
"""

# The child: time the import and the first call of one function, print them as JSON.
_CHILD = r"""
import json, sys, time
name, call = sys.argv[1], sys.argv[2]
scope = {}
exec(compile(INPUTS, "<inputs>", "exec"), scope)
t0 = time.perf_counter()
import apro3d.box_ops as box_ops
f = getattr(box_ops, name)
t1 = time.perf_counter()
scope["f"] = f
call_code = compile(call, "<call>", "eval")
eval(call_code, scope)
t2 = time.perf_counter()
eval(call_code, scope)
t3 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "first": t2 - t1, "second": t3 - t2,
                  "numba_loaded": "numba" in sys.modules}))
"""

_NUMBA_IMPORT = r"""
import json, time
t0 = time.perf_counter()
import numba
print(json.dumps({"import": time.perf_counter() - t0, "first": 0.0, "second": 0.0, "numba_loaded": True}))
"""

_FLOOR = r"""
import json, time
t0 = time.perf_counter()
import numba
t1 = time.perf_counter()
import numpy as np
import cold_start_probe
x = np.zeros(4)
t2 = time.perf_counter()
cold_start_probe.add_one(x)
t3 = time.perf_counter()
cold_start_probe.add_one(x)
t4 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "first": t3 - t2, "second": t4 - t3, "numba_loaded": True}))
"""

_FLOOR_MODULE = '''"""A one-line kernel written by benchmarks/cold_start.py to measure numba's own start-up."""
import numba


@numba.njit(cache=True)
def add_one(x):
    for i in range(x.shape[0]):
        x[i] += 1.0
'''


def _env(cache_dir: str, threads: int | None) -> dict:
    env = dict(os.environ)
    env["NUMBA_CACHE_DIR"] = cache_dir
    src = str(REPO / "packages" / "box_ops" / "src")
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if threads is not None:
        env["NUMBA_NUM_THREADS"] = str(threads)
    return env


def _run(code: list[str], env: dict) -> dict:
    proc = subprocess.run([sys.executable, "-c", *code], env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"child failed ({' '.join(code[1:])}):\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def measure(name: str, threads: int | None) -> tuple[dict, dict]:
    """(cold, warm) timings of ``name`` in two fresh processes sharing one new cache dir."""
    with tempfile.TemporaryDirectory(prefix="numba-cold-") as cache:
        env = _env(cache, threads)
        if name == "numba import":
            code = [_NUMBA_IMPORT]
            return _run(code, env), _run(code, env)
        if name == "floor: one tiny njit kernel":
            # the probe module is written into a temp dir of its own, first on the path
            probe_root = Path(cache) / "probe"
            probe_root.mkdir()
            (probe_root / "cold_start_probe.py").write_text(_FLOOR_MODULE)
            env["PYTHONPATH"] = str(probe_root)
            code = [_FLOOR]
            return _run(code, env), _run(code, env)
        code = [_CHILD.replace("INPUTS", repr(_INPUT_SOURCE)), name, CALLS[name]]
        return _run(code, env), _run(code, env)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None,
                        help="NUMBA_NUM_THREADS of the child processes (default: inherited)")
    parser.add_argument("--only", nargs="+", metavar="NAME", choices=sorted(CALLS),
                        help="measure only these functions")
    parser.add_argument("--repeat", type=int, default=1, help="runs per function; the table shows the minimum")
    parser.add_argument("--no-bounds", action="store_true", help="skip the numba import and floor rows")
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat: expected a positive int, got {args.repeat}")
    if args.threads is not None and args.threads < 1:
        parser.error(f"--threads: expected a positive int, got {args.threads}")

    names = list(args.only or CALLS)
    if not args.no_bounds:
        names += ["numba import", "floor: one tiny njit kernel"]
    threads = args.threads if args.threads is not None else os.environ.get("NUMBA_NUM_THREADS", "numba default")
    load = os.getloadavg()
    print(f"cold start of apro3d.box_ops: python {sys.version.split()[0]}, numba threads {threads}, "
          f"repeat {args.repeat}, load average at start {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    header = f"{'function':<30} {'import s':>9} {'cold first call s':>18} {'warm first call s':>18} " \
             f"{'second call ms':>15}  target met"
    print(header)
    print("-" * len(header))
    for name in names:
        runs = [measure(name, args.threads) for _ in range(args.repeat)]
        imp = min(min(c["import"], w["import"]) for c, w in runs)
        cold = min(c["first"] for c, _ in runs)
        warm = min(w["first"] for _, w in runs)
        second = min(w["second"] for _, w in runs)
        if name == "numba import":
            met = "(bound: paid once per process by the first kernel module)"
        elif name.startswith("floor"):
            met = "(bound: the least any numba kernel costs)"
        else:
            ok = cold <= COLD_TARGET_S and warm <= WARM_TARGET_S
            met = "yes" if ok else "no" + ("" if cold <= COLD_TARGET_S else " (cold)") + \
                ("" if warm <= WARM_TARGET_S else " (warm)")
        print(f"{name:<30} {imp:>9.2f} {cold:>18.2f} {warm:>18.2f} {1e3 * second:>15.2f}  {met}", flush=True)
    load = os.getloadavg()
    print(f"targets: cold first call <= {COLD_TARGET_S} s, warm first call <= {WARM_TARGET_S} s; "
          f"load average at end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"inputs: {INPUTS}")


if __name__ == "__main__":
    main()
