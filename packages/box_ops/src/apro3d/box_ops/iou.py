"""Exact intersection-over-union of rotated 3D boxes (BEV and 3D) and of axis-aligned image boxes.

Boxes are ``(N, >=7)`` ``[x, y, z, dx, dy, dz, heading, ...]`` (LiDAR frame, z at the centre,
heading counter-clockwise from +x); trailing columns are ignored. The rotated-rectangle
intersection is exact: convex clipping computed in float64 whatever the input dtype, returned in
the input dtype (float64 if either input is float64).

- BEV IoU: area(A ∩ B) / area(A ∪ B) of the footprints ``(x, y, dx, dy, heading)``.
- 3D IoU: BEV intersection × overlap of the z extents, over the union of the volumes.

numpy in → numpy out; torch in → torch out on the same device. CPU inputs run numba kernels on all
cores (``numba.set_num_threads`` controls how many); CUDA tensors run numba.cuda kernels on torch's
current stream with no copy to the host. Results are not differentiable.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._arrays import (
    check_array,
    check_boxes,
    check_same_kind,
    common_float_dtype,
    describe,
    is_cuda,
    is_torch,
)

# Below this many pairs (aligned: boxes) the serial kernel wins: waking the thread pool costs more
# than the work. Serial kernels also compile several times faster than the parallel ones, so a
# small first call never pays for a parallel compile. With one numba thread the aligned and
# image-box IoU (whose serial kernels are the same loops) never run parallel.
_SERIAL_PAIRS = 40_000
_SERIAL_ALIGNED = 4096


def _serial(work: int, limit: int) -> bool:
    import numba

    return work <= limit or numba.get_num_threads() == 1


def _cpu_view(x: Any, dtype: np.dtype) -> np.ndarray:
    """C-contiguous numpy view in ``dtype`` (a float32 -> float64 widening is exact), so the kernels
    compile for two signatures only."""
    if is_torch(x):
        x = x.detach().numpy()
    return np.ascontiguousarray(x, dtype=dtype)


def _cuda_input(x: Any, dtype: np.dtype) -> Any:
    return x.detach().to(_torch_dtype(dtype)).contiguous()


def _wrap(out: np.ndarray, ref: Any) -> Any:
    if is_torch(ref):
        import torch

        return torch.from_numpy(out)
    return out


def _check_pair(a: Any, b: Any, aligned: bool) -> None:
    check_boxes(a, "a")
    check_boxes(b, "b")
    check_same_kind(a=a, b=b)
    if aligned and a.shape[0] != b.shape[0]:
        raise ValueError(f"b: expected as many boxes as a ({a.shape[0]}) for an aligned IoU, "
                         f"got {describe(b)}")


def _torch_dtype(np_dtype: np.dtype):
    import torch

    return torch.float64 if np_dtype == np.float64 else torch.float32


def _pairwise(a: Any, b: Any, use_z: bool) -> Any:
    _check_pair(a, b, aligned=False)
    dtype = common_float_dtype(a, b)
    n, m = a.shape[0], b.shape[0]
    if is_cuda(a):
        import torch

        from . import _iou_cuda
        from .cuda_launch import launch_torch

        out = torch.zeros((n, m), dtype=_torch_dtype(dtype), device=a.device)
        if n and m:  # an empty tensor has no device pointer to hand over
            a_in, b_in = _cuda_input(a, dtype), _cuda_input(b, dtype)
            launch_torch(_iou_cuda.iou_matrix, a_in, b_in, out, use_z)
        return out
    from . import _iou_cpu

    out = np.zeros((n, m), dtype=dtype)
    # by size only: the parallel kernel also prunes pairs by a sweep, which pays on one thread too
    kernel = _iou_cpu.iou_matrix_serial if n * m <= _SERIAL_PAIRS else _iou_cpu.iou_matrix
    kernel(_cpu_view(a, dtype), _cpu_view(b, dtype), out, use_z)
    return _wrap(out, a)


def _aligned(a: Any, b: Any, use_z: bool) -> Any:
    _check_pair(a, b, aligned=True)
    dtype = common_float_dtype(a, b)
    n = a.shape[0]
    if is_cuda(a):
        import torch

        from . import _iou_cuda
        from .cuda_launch import launch_torch

        out = torch.zeros((n,), dtype=_torch_dtype(dtype), device=a.device)
        if n:
            a_in, b_in = _cuda_input(a, dtype), _cuda_input(b, dtype)
            launch_torch(_iou_cuda.iou_aligned, a_in, b_in, out, use_z)
        return out
    from . import _iou_cpu

    # float64 in and out whatever the dtype: one compiled signature, and the cast of an (N,)
    # result is free.
    out = np.zeros((n,), dtype=np.float64)
    kernel = _iou_cpu.iou_aligned_serial if _serial(n, _SERIAL_ALIGNED) else _iou_cpu.iou_aligned
    kernel(_cpu_view(a, np.float64), _cpu_view(b, np.float64), out, use_z)
    return _wrap(out.astype(dtype, copy=False), a)


def iou_bev(a: Any, b: Any) -> Any:
    """Pairwise bird's-eye-view IoU of rotated boxes.

    a: (N, >=7) float, b: (M, >=7) float, same array kind and device.
    Returns (N, M) float in [0, 1].
    """
    return _pairwise(a, b, use_z=False)


def iou_3d(a: Any, b: Any) -> Any:
    """Pairwise 3D IoU of rotated (about z) boxes: BEV intersection × z overlap / union of volumes.

    a: (N, >=7) float, b: (M, >=7) float. Returns (N, M) float in [0, 1].
    """
    return _pairwise(a, b, use_z=True)


def iou_bev_aligned(a: Any, b: Any) -> Any:
    """BEV IoU of corresponding boxes: a (N, >=7), b (N, >=7) → (N,) with IoU(a[i], b[i])."""
    return _aligned(a, b, use_z=False)


def iou_3d_aligned(a: Any, b: Any) -> Any:
    """3D IoU of corresponding boxes: a (N, >=7), b (N, >=7) → (N,) with IoU(a[i], b[i])."""
    return _aligned(a, b, use_z=True)


def _check_boxes_2d(x: Any, name: str) -> None:
    check_array(x, name, (None, 4))
    if x.shape[0]:
        w = x[:, 2] - x[:, 0]
        h = x[:, 3] - x[:, 1]
        bad = (w <= 0) | (h <= 0)
        if bool(bad.any()):
            row = int(np.nonzero(bad.cpu().numpy() if is_torch(bad) else bad)[0][0])
            box = (x[row].tolist())
            raise ValueError(f"{name}: expected x2 > x1 and y2 > y1 (positive width and height), "
                             f"got {box} in row {row}")


def iou_2d(a: Any, b: Any) -> Any:
    """Pairwise IoU of axis-aligned image boxes.

    a: (N, 4), b: (M, 4) float ``[x1, y1, x2, y2]`` with x2 > x1, y2 > y1, in continuous
    coordinates: width is ``x2 - x1`` (no "+1 pixel" convention of the old KITTI/VOC code).
    Returns (N, M) float in [0, 1].
    """
    _check_boxes_2d(a, "a")
    _check_boxes_2d(b, "b")
    check_same_kind(a=a, b=b)
    dtype = common_float_dtype(a, b)
    n, m = a.shape[0], b.shape[0]
    if is_cuda(a):
        import torch

        from . import _iou_cuda
        from .cuda_launch import launch_torch

        out = torch.zeros((n, m), dtype=_torch_dtype(dtype), device=a.device)
        if n and m:
            launch_torch(_iou_cuda.iou_2d, _cuda_input(a, dtype), _cuda_input(b, dtype), out)
        return out
    from . import _iou_cpu

    # One compiled signature (float64); image-box matrices are small, so the final cast is cheap.
    out = np.zeros((n, m), dtype=np.float64)
    if n and m:
        a_np, b_np = _cpu_view(a, np.float64), _cpu_view(b, np.float64)
        if _serial(n * m, _SERIAL_PAIRS):
            _iou_cpu.iou_2d_rows(a_np, b_np, out, 0, n)
        else:
            _iou_cpu.iou_2d_matrix(a_np, b_np, out)
    return _wrap(out.astype(dtype, copy=False), a)
