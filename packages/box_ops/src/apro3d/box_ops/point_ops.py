"""Point-cloud operators of point-based detectors (PointNet++ / PointRCNN), batched and dense.

The layout is OpenPCDet's ``pointnet2_batch``: every frame of a batch has the same number of
points, ``xyz (B, N, 3)`` and ``features (B, C, N)``.

- ``farthest_point_sample(xyz, S) -> (B, S)``: greedy farthest point sampling from index 0.
- ``ball_query(xyz, centers, radius, K) -> idx (B, S, K), count (B, S)``: the first ``K`` points in
  index order with squared distance ``< radius**2``; slots after ``count`` repeat the first hit,
  rows without a hit are all 0 (use ``count`` to mask them).
- ``group_points(features, idx) -> (B, C, S, K)``: ``features[b, :, idx[b, s, k]]``.
- ``three_nn(unknown, known) -> dist (B, n, 3), idx (B, n, 3)``: the three nearest known points,
  Euclidean distance ascending.
- ``three_interpolate(features, idx, weight) -> (B, C, n)``: ``sum_j weight[..., j] * features[..., idx[..., j]]``.

numpy in -> numpy out, torch in -> torch out on the same device; indices and counts are int64.
Distances are computed in float64 as ``dx*dx + dy*dy + dz*dz`` everywhere, so the integer results
are identical on CPU and GPU whatever the float dtype; ties go to the lower point index.
``group_points`` and ``three_interpolate`` are differentiable with torch (w.r.t. ``features``, and
``weight`` for the interpolation); their backward passes scatter-add the gradient.

Where it runs: numpy arrays and CPU tensors use numba ``njit(parallel=True, cache=True)`` kernels
(``_point_ops_cpu``): FPS prunes with Morton-ordered leaves and groups of leaves and runs frames in
parallel (its 4096 sequential picks of ~3 us each are too short to split); ball query (3D cells
of at least the radius) and three-NN (BEV columns) build a grid per frame and run the queries in
parallel, or whole frames in parallel when there are many small ones; the backward passes
scatter-add per (frame, channel) row, without atomics and in a fixed order. CUDA tensors use
numba.cuda kernels (``_point_ops_cuda``) reading the tensors zero-copy and launched by
``cuda_launch.launch_torch`` on the tensors' GPU and its current torch stream; their backward
passes are torch ``scatter_add_``. Nothing compiles, and ``numba.cuda`` is not imported, before
first use.

Differences from OpenPCDet: its FPS never picks points within ~3 cm of the origin
(``x² + y² + z² <= 1e-3``, its padding convention); this one treats every point alike. Its
``three_nn`` works on float32 squared distances and pads with index 0 when fewer than three points
are known; here ``known`` must hold at least three points.
"""

from __future__ import annotations

import operator
from typing import Any

import numpy as np

from ._arrays import check_array, check_same_kind, common_float_dtype, describe, is_cuda, is_torch

__all__ = ["farthest_point_sample", "ball_query", "group_points", "three_nn", "three_interpolate"]


# ------------------------------------------------------------------------------------------------
# argument handling
# ------------------------------------------------------------------------------------------------

def _check_count(value: Any, name: str, low: int, high: int | None = None, high_name: str = "") -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: expected an int, got {type(value).__name__} {value!r}")
    v = operator.index(value)
    if v < low or (high is not None and v > high):
        bound = f"{low} <= {name}" + (f" <= {high} ({high_name})" if high is not None else "")
        raise ValueError(f"{name}: expected {bound}, got {v}")
    return v


def _check_index(idx: Any, name: str, shape: tuple, upper: int, upper_name: str) -> None:
    """Integer (int32 / int64) indices of the given shape, all in [0, upper)."""
    check_array(idx, name, shape, floating=False)
    if is_torch(idx):
        import torch

        ok = idx.dtype in (torch.int32, torch.int64)
        size = idx.numel()
    else:
        ok = idx.dtype in (np.int32, np.int64)
        size = idx.size
    if not ok:
        raise ValueError(f"{name}: expected dtype int64 or int32, got {describe(idx)}")
    if size:
        if is_torch(idx):
            lo_t, hi_t = torch.aminmax(idx)
            lo, hi = int(lo_t), int(hi_t)
        else:
            lo, hi = int(idx.min()), int(idx.max())
        if lo < 0 or hi >= upper:
            raise ValueError(f"{name}: expected indices in [0, {upper}) ({upper_name}), "
                             f"got values in [{lo}, {hi}]")


def _same_dtype(a: Any, b: Any, name_a: str, name_b: str) -> None:
    if a.dtype != b.dtype:
        raise ValueError(f"{name_b}: expected the dtype of {name_a} ({a.dtype}), got {describe(b)}")


def _np(x: Any, dtype: Any = None) -> np.ndarray:
    """C-contiguous numpy view (or copy) of a numpy array or CPU tensor."""
    if is_torch(x):
        x = x.detach().numpy()
    return np.ascontiguousarray(x, dtype=dtype)


_COORD_LIMIT = 1e100  # the CPU kernels' grids multiply extents; far below float64 overflow


def _coords(x: Any, name: str) -> np.ndarray:
    """float64 C-contiguous coordinates for the CPU kernels, within +-_COORD_LIMIT."""
    arr = _np(x, np.float64)
    if arr.size and np.abs(arr).max() > _COORD_LIMIT:
        raise ValueError(f"{name}: expected coordinates within +-{_COORD_LIMIT:g}, got a magnitude of "
                         f"{np.abs(arr).max():g} in {describe(x)}")
    return arr


def _torch_out(result: np.ndarray) -> Any:
    import torch

    return torch.from_numpy(result)


def _launch_cuda(name: str, *args) -> None:
    """Kernel ``name`` of ``_point_ops_cuda`` on torch CUDA tensors (the tensors' GPU and stream)."""
    from . import _point_ops_cuda  # imports numba.cuda: first CUDA use only
    from .cuda_launch import launch_torch

    launch_torch(_point_ops_cuda.launch, name, *args)


# ------------------------------------------------------------------------------------------------
# farthest point sampling
# ------------------------------------------------------------------------------------------------

def farthest_point_sample(xyz: Any, num_samples: int) -> Any:
    """Greedy farthest point sampling of ``num_samples`` points per frame, starting at index 0.

    xyz: (B, N, 3) float32/float64. Pick ``t + 1`` is the point whose squared distance to its
    nearest earlier pick is largest (ties: the lowest index). Returns (B, S) int64 indices into N,
    same kind and device as ``xyz``. With fewer than ``S`` distinct points, once every point is
    at distance 0 the remaining picks are index 0 (as the original).
    """
    check_array(xyz, "xyz", (None, None, 3))
    b, n = xyz.shape[0], xyz.shape[1]
    s = _check_count(num_samples, "num_samples", 0, n, "the number of points N")
    if is_cuda(xyz):
        import torch

        out = torch.empty((b, s), dtype=torch.int64, device=xyz.device)
        if b and s:
            scratch = torch.empty((b, n), dtype=torch.float64, device=xyz.device)
            _launch_cuda("fps", xyz, out, scratch)
        return out
    out = np.empty((b, s), dtype=np.int64)
    if b and s:
        from . import _point_ops_cpu

        coords = _coords(xyz, "xyz")
        if b == 1 or _point_ops_cpu.serial(b, 1, b):
            # one frame is one sequential greedy loop: no parallel region (whose idle threads
            # would only spin, and whose compile would make the first call slow)
            for frame in range(b):
                _point_ops_cpu.fps_frame(coords[frame], s, out[frame])
        else:
            _point_ops_cpu.fps(coords, s, out)
    return _torch_out(out) if is_torch(xyz) else out


# ------------------------------------------------------------------------------------------------
# ball query
# ------------------------------------------------------------------------------------------------

def _check_radius(radius: Any) -> float:
    if isinstance(radius, bool) or not isinstance(radius, (int, float, np.integer, np.floating)):
        raise ValueError(f"radius: expected a positive finite number, got {type(radius).__name__} {radius!r}")
    r = float(radius)
    if not (np.isfinite(r) and r > 0):
        raise ValueError(f"radius: expected a positive finite number, got {radius!r}")
    return r


def ball_query(xyz: Any, centers: Any, radius: float, num_samples: int) -> tuple[Any, Any]:
    """The first ``num_samples`` points (index order) within ``radius`` of each centre.

    xyz: (B, N, 3), centers: (B, S, 3) float (same kind and device). A point is within the ball
    when its squared distance is ``< radius**2`` (strict). Returns ``idx (B, S, K)`` int64 and
    ``count (B, S)`` int64 (hits kept, at most K): ``idx[b, s, :count]`` ascending, the rest
    repeat ``idx[b, s, 0]``; a row without a hit is all 0.
    """
    check_array(xyz, "xyz", (None, None, 3))
    check_array(centers, "centers", (xyz.shape[0], None, 3))
    check_same_kind(xyz=xyz, centers=centers)
    r = _check_radius(radius)
    k = _check_count(num_samples, "num_samples", 1)
    b, s = centers.shape[0], centers.shape[1]
    if is_cuda(xyz):
        import torch

        idx = torch.empty((b, s, k), dtype=torch.int64, device=xyz.device)
        count = torch.empty((b, s), dtype=torch.int64, device=xyz.device)
        if b and s:
            _launch_cuda("ball_query", xyz, centers, r, k, idx, count)
        return idx, count
    idx = np.empty((b, s, k), dtype=np.int64)
    count = np.empty((b, s), dtype=np.int64)
    if b and s:
        from . import _point_ops_cpu

        xyz_np, centers_np = _coords(xyz, "xyz"), _coords(centers, "centers")
        if _point_ops_cpu.serial(b * s, _point_ops_cpu.SERIAL_QUERIES, b):
            for frame in range(b):
                _point_ops_cpu.ball_frame(xyz_np[frame], centers_np[frame], r, k, idx[frame], count[frame])
        else:
            kernel = (_point_ops_cpu.ball_query_frames if _point_ops_cpu.by_frames(b, s, _point_ops_cpu._BQ_BLOCK)
                      else _point_ops_cpu.ball_query)
            kernel(xyz_np, centers_np, r, k, idx, count)
    if is_torch(xyz):
        return _torch_out(idx), _torch_out(count)
    return idx, count


# ------------------------------------------------------------------------------------------------
# grouping
# ------------------------------------------------------------------------------------------------

def _group_forward(features: Any, idx: Any) -> Any:
    b, c = features.shape[0], features.shape[1]
    s, k = idx.shape[1], idx.shape[2]
    if is_cuda(features):
        import torch

        out = torch.empty((b, c, s, k), dtype=features.dtype, device=features.device)
        if out.numel():
            _launch_cuda("group_points", features, idx.to(torch.int64), out)
        return out
    out = np.empty((b, c, s, k), dtype=_np(features).dtype)
    if out.size:
        from . import _point_ops_cpu

        kernel = (_point_ops_cpu.group_points_serial if _point_ops_cpu.serial(out.size, _point_ops_cpu.SERIAL_ELEMENTS)
                  else _point_ops_cpu.group_points)
        kernel(_np(features), _np(idx, np.int64), out)
    return _torch_out(out) if is_torch(features) else out


def _group_backward(grad: Any, idx: Any, n: int) -> Any:
    """Scatter-add of grad (B, C, S, K) back to (B, C, N): numba on the CPU, torch on CUDA."""
    import torch

    b, c, s, k = grad.shape
    if not grad.is_cuda:
        out = np.empty((b, c, n), dtype=common_float_dtype(grad))
        if out.size:
            from . import _point_ops_cpu

            _point_ops_cpu.group_points_grad(_np(grad), _np(idx, np.int64), out)
        return torch.from_numpy(out)
    out = torch.zeros((b, c, n), dtype=grad.dtype, device=grad.device)
    flat = idx.to(torch.int64).reshape(b, 1, s * k).expand(b, c, s * k)
    return out.scatter_add_(2, flat, grad.reshape(b, c, s * k))


def _interp_backward(grad: Any, features: Any, idx: Any, weight: Any, need_f: bool, need_w: bool):
    """Gradients of ``three_interpolate`` w.r.t. features (B, C, m) and weight (B, n, 3)."""
    import torch

    b, c, n = grad.shape
    grad_f = grad_w = None
    if not grad.is_cuda:
        from . import _point_ops_cpu

        g, i64 = _np(grad), _np(idx, np.int64)
        if need_f:
            out = np.empty(tuple(features.shape), dtype=g.dtype)
            if out.size:
                _point_ops_cpu.three_interpolate_grad(g, i64, _np(weight), out)
            grad_f = torch.from_numpy(out)
        if need_w:
            out = np.empty(tuple(weight.shape), dtype=g.dtype)
            if out.size:
                if c:
                    _point_ops_cpu.three_interpolate_grad_weight(g, _np(features), i64, out)
                else:
                    out[...] = 0
            grad_w = torch.from_numpy(out)
        return grad_f, grad_w
    idx = idx.to(torch.int64)
    if need_f:
        grad_f = torch.zeros_like(features)
        for j in range(3):
            col = idx[:, :, j].unsqueeze(1).expand(b, c, n)
            grad_f.scatter_add_(2, col, grad * weight[:, :, j].unsqueeze(1))
    if need_w:
        grad_w = torch.empty_like(weight)
        for j in range(3):
            col = idx[:, :, j].unsqueeze(1).expand(b, c, n)
            grad_w[:, :, j] = (grad * features.gather(2, col)).sum(1)
    return grad_f, grad_w


_GroupPoints = None


def _group_function():
    global _GroupPoints
    if _GroupPoints is None:
        import torch

        class GroupPoints(torch.autograd.Function):
            @staticmethod
            def forward(ctx, features, idx):
                ctx.save_for_backward(idx)
                ctx.n = features.shape[2]
                return _group_forward(features.detach(), idx)

            @staticmethod
            def backward(ctx, grad):
                (idx,) = ctx.saved_tensors
                return _group_backward(grad.contiguous(), idx, ctx.n), None

        _GroupPoints = GroupPoints
    return _GroupPoints


def group_points(features: Any, idx: Any) -> Any:
    """Gather ``features (B, C, N)`` at ``idx (B, S, K)`` -> ``(B, C, S, K)``.

    ``idx`` is int64 or int32 with values in ``[0, N)`` (e.g. from ``ball_query``). With torch the
    result is differentiable w.r.t. ``features`` (the gradient is scatter-added back to N).
    """
    check_array(features, "features", (None, None, None), finite=False)
    b, n = features.shape[0], features.shape[2]
    _check_index(idx, "idx", (b, None, None), n, "the number of points N of features")
    check_same_kind(features=features, idx=idx)
    if is_torch(features):
        if features.requires_grad:
            return _group_function().apply(features, idx)
        return _group_forward(features, idx)
    return _group_forward(features, idx)


# ------------------------------------------------------------------------------------------------
# three nearest neighbours and interpolation
# ------------------------------------------------------------------------------------------------

def three_nn(unknown: Any, known: Any) -> tuple[Any, Any]:
    """The three nearest ``known (B, m, 3)`` points of every ``unknown (B, n, 3)`` point.

    Returns ``dist (B, n, 3)`` (Euclidean, ascending, dtype of ``unknown``) and ``idx (B, n, 3)``
    int64 into m; equal distances are ordered by index. ``known`` needs at least 3 points per frame
    (unless n is 0).
    """
    check_array(unknown, "unknown", (None, None, 3))
    check_array(known, "known", (unknown.shape[0], None, 3))
    check_same_kind(unknown=unknown, known=known)
    _same_dtype(unknown, known, "unknown", "known")
    b, n, m = unknown.shape[0], unknown.shape[1], known.shape[1]
    if n and m < 3:
        raise ValueError(f"known: expected at least 3 points per frame, got {describe(known)}")
    if is_cuda(unknown):
        import torch

        dist = torch.empty((b, n, 3), dtype=unknown.dtype, device=unknown.device)
        idx = torch.empty((b, n, 3), dtype=torch.int64, device=unknown.device)
        if b and n:
            _launch_cuda("three_nn", unknown, known, dist, idx)
        return dist, idx
    dist = np.empty((b, n, 3), dtype=np.float64)
    idx = np.empty((b, n, 3), dtype=np.int64)
    if b and n:
        from . import _point_ops_cpu

        unknown_np, known_np = _coords(unknown, "unknown"), _coords(known, "known")
        if _point_ops_cpu.serial(b * n, _point_ops_cpu.SERIAL_QUERIES, b):
            for frame in range(b):
                _point_ops_cpu.three_nn_frame(unknown_np[frame], known_np[frame], 0, n, dist[frame], idx[frame])
        else:
            kernel = (_point_ops_cpu.three_nn_frames if _point_ops_cpu.by_frames(b, n, _point_ops_cpu._NN_BLOCK)
                      else _point_ops_cpu.three_nn)
            kernel(unknown_np, known_np, dist, idx)
    dist = dist.astype(common_float_dtype(unknown), copy=False)
    if is_torch(unknown):
        return _torch_out(dist), _torch_out(idx)
    return dist, idx


def _interp_forward(features: Any, idx: Any, weight: Any) -> Any:
    b, c = features.shape[0], features.shape[1]
    n = idx.shape[1]
    if is_cuda(features):
        import torch

        out = torch.empty((b, c, n), dtype=features.dtype, device=features.device)
        if out.numel():
            _launch_cuda("three_interpolate", features, idx.to(torch.int64), weight, out)
        return out
    f = _np(features)
    out = np.empty((b, c, n), dtype=f.dtype)
    if out.size:
        from . import _point_ops_cpu

        kernel = (_point_ops_cpu.three_interpolate_serial
                  if _point_ops_cpu.serial(out.size, _point_ops_cpu.SERIAL_ELEMENTS)
                  else _point_ops_cpu.three_interpolate)
        kernel(f, _np(idx, np.int64), _np(weight), out)
    return _torch_out(out) if is_torch(features) else out


_ThreeInterpolate = None


def _interp_function():
    global _ThreeInterpolate
    if _ThreeInterpolate is None:
        import torch

        class ThreeInterpolate(torch.autograd.Function):
            @staticmethod
            def forward(ctx, features, idx, weight):
                ctx.save_for_backward(features, idx, weight)
                return _interp_forward(features.detach(), idx, weight.detach())

            @staticmethod
            def backward(ctx, grad):
                features, idx, weight = ctx.saved_tensors
                grad_f, grad_w = _interp_backward(grad.contiguous(), features.detach(), idx, weight.detach(),
                                                  ctx.needs_input_grad[0], ctx.needs_input_grad[2])
                return grad_f, None, grad_w

        _ThreeInterpolate = ThreeInterpolate
    return _ThreeInterpolate


def three_interpolate(features: Any, idx: Any, weight: Any) -> Any:
    """Weighted sum of three known features per unknown point.

    features: (B, C, m) float; idx: (B, n, 3) int64/int32 in ``[0, m)`` (from ``three_nn``);
    weight: (B, n, 3), same dtype as ``features`` (typically inverse distances normalised to sum
    to 1). Returns (B, C, n). With torch it is differentiable w.r.t. ``features`` and ``weight``.
    """
    check_array(features, "features", (None, None, None), finite=False)
    b, m = features.shape[0], features.shape[2]
    _check_index(idx, "idx", (b, None, 3), m, "the number of known points m of features")
    check_array(weight, "weight", (b, idx.shape[1], 3), finite=False)
    check_same_kind(features=features, idx=idx, weight=weight)
    _same_dtype(features, weight, "features", "weight")
    if is_torch(features) and (features.requires_grad or weight.requires_grad):
        return _interp_function().apply(features, idx, weight)
    return _interp_forward(features, idx, weight)
