"""Which points lie inside which rotated 3D boxes.

A point is inside a box when, in the box's canonical frame (``geometry.points_to_box_frame``),
``|x| <= dx'/2, |y| <= dy'/2, |z| <= dz'/2``: points on a face count as inside. ``dx', dy', dz'``
are the sizes grown by ``extra`` (``geometry.enlarge`` / OpenPCDet's ``enlarge_box3d``: the margin
is added to the *size*, so each face moves out by ``extra / 2``).

Where it runs:

- numpy arrays and CPU tensors: a numba ``njit(parallel=True, cache=True)`` kernel. The boxes'
  axis-aligned BEV bounds are binned into a uniform grid (a CSR list of box ids per cell, ids
  ascending), so each point is tested exactly only against the few boxes whose bounds share its
  cell; points in empty cells cost one lookup.
- CUDA tensors: ``numba.cuda`` kernels (``_points_cuda``: one thread per point testing every box
  for the index, one thread per point-box pair for the mask), reading the tensors zero-copy and
  launched by ``cuda_launch.launch_torch`` on the tensors' GPU and its current torch stream.
  ``numba.cuda`` is imported on first use only.

The inside test is ``inside.in_box_frame``, the one every kernel shares.

All tests are computed in float64 whatever the input dtype, from box parameters (centre, half
sizes, cos/sin of the heading) prepared once per call.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

from ._arrays import check_array, check_boxes, check_same_kind, is_cuda, is_torch
from .inside import in_box_frame
from .numba_threads import start_numba_threads

start_numba_threads()  # before any parallel kernel runs: keeps torch's thread count

__all__ = ["points_in_boxes", "points_in_boxes_mask"]

# columns of the per-box parameter table handed to the kernels
_CX, _CY, _CZ, _HX, _HY, _HZ, _COS, _SIN = range(8)
_NPARAM = 8


# ------------------------------------------------------------------------------------------------
# argument handling
# ------------------------------------------------------------------------------------------------

def _check_inputs(points: Any, boxes: Any, extra: Any) -> np.ndarray:
    check_array(points, "points", (None, ">=3"))
    check_boxes(boxes, "boxes")
    check_same_kind(points=points, boxes=boxes)
    if isinstance(extra, bool):
        raise ValueError("extra: expected a number or a (3,) sequence of numbers, got bool")
    try:
        ext = np.asarray(extra.detach().cpu() if is_torch(extra) else extra, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"extra: expected a finite scalar or (3,) per-axis margin, got {extra!r}") from None
    if ext.ndim == 0:
        ext = np.full(3, float(ext))
    if ext.shape != (3,) or not np.isfinite(ext).all():
        raise ValueError(f"extra: expected a finite scalar or (3,) per-axis margin, got {extra!r}")
    return ext


def _box_params_numpy(boxes: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """(M, 8) float64: centre, half sizes (grown by extra / 2), cos and sin of the heading."""
    b = np.asarray(boxes, dtype=np.float64)
    params = np.empty((b.shape[0], _NPARAM), dtype=np.float64)
    params[:, 0:3] = b[:, 0:3]
    params[:, 3:6] = (b[:, 3:6] + extra) * 0.5
    params[:, _COS] = np.cos(b[:, 6])
    params[:, _SIN] = np.sin(b[:, 6])
    if b.shape[0] and (params[:, 3:6] < 0).any():
        raise ValueError(f"extra: a margin of {extra.tolist()} makes a box size negative")
    return params


def _box_params_torch(boxes: Any, extra: np.ndarray) -> Any:
    """Same table as ``_box_params_numpy``, computed on the boxes' device."""
    import torch

    b = boxes.detach().to(torch.float64)
    ext = torch.as_tensor(extra, dtype=torch.float64, device=b.device)
    half = (b[:, 3:6] + ext) * 0.5
    if b.shape[0] and bool((half < 0).any()):
        raise ValueError(f"extra: a margin of {extra.tolist()} makes a box size negative")
    return torch.cat([b[:, 0:3], half, torch.cos(b[:, 6:7]), torch.sin(b[:, 6:7])], dim=1).contiguous()


# ------------------------------------------------------------------------------------------------
# CPU kernels
# ------------------------------------------------------------------------------------------------

@numba.njit(cache=True, inline="always")
def _inside(px, py, pz, params, j):
    # faces count as inside (strict_xy False); ``_points_cuda`` runs this same source on the GPU
    return in_box_frame(px, py, pz, params[j, _CX], params[j, _CY], params[j, _CZ], params[j, _HX],
                        params[j, _HY], params[j, _HZ], params[j, _COS], params[j, _SIN], False)[0]


@numba.njit(cache=True)
def _build_grid(params):
    """Bin the boxes' BEV bounds into a uniform grid.

    Returns (grid_lo (2,), grid_hi (2,), inv_cell, nx, ny, cell_start (nx*ny+1,), cell_boxes):
    the boxes whose bounds touch cell ``c`` are ``cell_boxes[cell_start[c]:cell_start[c + 1]]``,
    in ascending order.
    """
    m = params.shape[0]
    lo = np.empty((m, 2))
    hi = np.empty((m, 2))
    sides = np.empty(m)
    for j in range(m):
        c = abs(params[j, _COS])
        s = abs(params[j, _SIN])
        ex = c * params[j, _HX] + s * params[j, _HY]
        ey = s * params[j, _HX] + c * params[j, _HY]
        # pad so that rounding in the bounds can never prune a point the exact test accepts
        pad = 1e-7 * (abs(params[j, _CX]) + abs(params[j, _CY]) + ex + ey) + 1e-9
        ex += pad
        ey += pad
        lo[j, 0] = params[j, _CX] - ex
        lo[j, 1] = params[j, _CY] - ey
        hi[j, 0] = params[j, _CX] + ex
        hi[j, 1] = params[j, _CY] + ey
        sides[j] = max(2.0 * ex, 2.0 * ey)
    grid_lo = np.array([lo[:, 0].min(), lo[:, 1].min()])
    grid_hi = np.array([hi[:, 0].max(), hi[:, 1].max()])
    x0 = grid_lo[0]
    y0 = grid_lo[1]
    width = grid_hi[0] - x0
    height = grid_hi[1] - y0
    # cells about half the median box extent: a box touches ~9 cells, a point meets few boxes;
    # the grid is capped at 1024 x 1024 cells for scenes of tiny boxes far apart, and the cell
    # doubles while the box-cell entries would exceed a budget (a few huge boxes among many
    # small ones would otherwise cover millions of small cells each)
    cell = 0.5 * np.median(sides)
    cell = max(cell, width / 1024.0, height / 1024.0, 1e-6)
    budget = 64 * m + (1 << 20)
    while True:
        inv_cell = 1.0 / cell
        entries = 0.0
        for j in range(m):
            entries += (np.floor((hi[j, 0] - x0) * inv_cell) - np.floor((lo[j, 0] - x0) * inv_cell) + 1.0) \
                * (np.floor((hi[j, 1] - y0) * inv_cell) - np.floor((lo[j, 1] - y0) * inv_cell) + 1.0)
        if entries <= budget:
            break
        cell *= 2.0
    nx = min(int(width * inv_cell) + 1, 1025)
    ny = min(int(height * inv_cell) + 1, 1025)
    counts = np.zeros(nx * ny + 1, dtype=np.int64)
    for j in range(m):
        ix0 = min(int((lo[j, 0] - x0) * inv_cell), nx - 1)
        ix1 = min(int((hi[j, 0] - x0) * inv_cell), nx - 1)
        iy0 = min(int((lo[j, 1] - y0) * inv_cell), ny - 1)
        iy1 = min(int((hi[j, 1] - y0) * inv_cell), ny - 1)
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                counts[ix * ny + iy + 1] += 1
    cell_start = np.cumsum(counts)
    fill = cell_start[:-1].copy()
    cell_boxes = np.empty(cell_start[-1], dtype=np.int64)
    for j in range(m):  # ascending j, so each cell's list is sorted
        ix0 = min(int((lo[j, 0] - x0) * inv_cell), nx - 1)
        ix1 = min(int((hi[j, 0] - x0) * inv_cell), nx - 1)
        iy0 = min(int((lo[j, 1] - y0) * inv_cell), ny - 1)
        iy1 = min(int((hi[j, 1] - y0) * inv_cell), ny - 1)
        for ix in range(ix0, ix1 + 1):
            for iy in range(iy0, iy1 + 1):
                k = ix * ny + iy
                cell_boxes[fill[k]] = j
                fill[k] += 1
    return grid_lo, grid_hi, inv_cell, nx, ny, cell_start, cell_boxes


@numba.njit(cache=True, inline="always")
def _cell_of(px, py, grid_lo, grid_hi, inv_cell, nx, ny):
    """Grid cell of a point, or -1 when it lies outside every box's bounds."""
    if px < grid_lo[0] or py < grid_lo[1] or px > grid_hi[0] or py > grid_hi[1]:
        return -1
    # same formula (and clamp) as the binning of box bounds, so monotone rounding keeps a point
    # inside a box's bounds inside the box's cells
    ix = min(int((px - grid_lo[0]) * inv_cell), nx - 1)
    iy = min(int((py - grid_lo[1]) * inv_cell), ny - 1)
    return ix * ny + iy


_BLOCK = 4096  # points per parallel task
_PARALLEL_FROM = 4 * _BLOCK  # fewer points run on the calling thread only


@numba.njit(cache=True, parallel=True)
def _first_box_cpu(points, params, grid_lo, grid_hi, inv_cell, nx, ny, cell_start, cell_boxes, out):
    n = points.shape[0]
    nblocks = (n + _BLOCK - 1) // _BLOCK
    for blk in numba.prange(nblocks):
        for i in range(blk * _BLOCK, min(n, (blk + 1) * _BLOCK)):
            px = np.float64(points[i, 0])
            py = np.float64(points[i, 1])
            pz = np.float64(points[i, 2])
            out[i] = -1
            cell = _cell_of(px, py, grid_lo, grid_hi, inv_cell, nx, ny)
            if cell < 0:
                continue
            for k in range(cell_start[cell], cell_start[cell + 1]):
                j = cell_boxes[k]
                if _inside(px, py, pz, params, j):
                    out[i] = j
                    break


@numba.njit(cache=True, parallel=True)
def _mask_cpu(points, params, grid_lo, grid_hi, inv_cell, nx, ny, cell_start, cell_boxes, out):
    n = points.shape[0]
    nblocks = (n + _BLOCK - 1) // _BLOCK
    for blk in numba.prange(nblocks):
        for i in range(blk * _BLOCK, min(n, (blk + 1) * _BLOCK)):
            px = np.float64(points[i, 0])
            py = np.float64(points[i, 1])
            pz = np.float64(points[i, 2])
            # each row is cleared here rather than by np.zeros: one pass over the (P, M) output,
            # first touched by the thread that fills it
            out[i, :] = False
            cell = _cell_of(px, py, grid_lo, grid_hi, inv_cell, nx, ny)
            if cell < 0:
                continue
            for k in range(cell_start[cell], cell_start[cell + 1]):
                j = cell_boxes[k]
                if _inside(px, py, pz, params, j):
                    out[i, j] = True


def _run_cpu(points_np: np.ndarray, params: np.ndarray, mask: bool) -> np.ndarray:
    n, m = points_np.shape[0], params.shape[0]
    if not points_np.flags.c_contiguous:
        # one compiled layout per dtype; strided views (e.g. a column slice) are rare here
        points_np = np.ascontiguousarray(points_np)
    if n == 0 or m == 0:
        return np.zeros((n, m), dtype=np.bool_) if mask else np.full(n, -1, dtype=np.int64)
    # both kernels write every output element
    out = np.empty((n, m), dtype=np.bool_) if mask else np.empty(n, dtype=np.int64)
    grid_lo, grid_hi, inv_cell, nx, ny, cell_start, cell_boxes = _build_grid(params)
    kernel = _mask_cpu if mask else _first_box_cpu
    args = (points_np, params, grid_lo, grid_hi, inv_cell, nx, ny, cell_start, cell_boxes, out)
    if n < _PARALLEL_FROM:
        # a few thousand points take tens of microseconds: waking the thread pool costs more
        threads = numba.get_num_threads()
        numba.set_num_threads(1)
        try:
            kernel(*args)
        finally:
            numba.set_num_threads(threads)
    else:
        kernel(*args)
    return out


# ------------------------------------------------------------------------------------------------
# CUDA kernels (compiled on first use)
# ------------------------------------------------------------------------------------------------

def launch_points_in_boxes_cuda(points, params, out, *, mask: bool, stream=0) -> None:
    """Run the CUDA kernel on numba device arrays (or anything with ``__cuda_array_interface__``).

    points (P, 3+) float32/float64; params (M, 8) float64 from the box parameter table;
    out (P,) int64 for the first containing box, or (P, M) uint8 (0/1) when ``mask``.
    Separate from the torch entry point so that it runs under ``NUMBA_ENABLE_CUDASIM=1``.
    """
    from . import _points_cuda  # imports numba.cuda: first use only

    _points_cuda.launch(points, params, out, mask=mask, stream=stream)


def _run_cuda(points: Any, boxes: Any, extra: np.ndarray, mask: bool) -> Any:
    import torch

    from .cuda_launch import launch_torch

    params = _box_params_torch(boxes, extra)
    n, m = points.shape[0], boxes.shape[0]
    # both kernels write every output element
    if mask:
        out = torch.empty((n, m), dtype=torch.uint8, device=points.device)
    else:
        out = torch.empty((n,), dtype=torch.int64, device=points.device)
    if n == 0 or m == 0:
        if not mask:
            out.fill_(-1)
        return out.view(torch.bool) if mask else out
    launch_torch(launch_points_in_boxes_cuda, points, params, out, mask=mask)
    return out.view(torch.bool) if mask else out


# ------------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------------

def _dispatch(points: Any, boxes: Any, extra: Any, mask: bool) -> Any:
    ext = _check_inputs(points, boxes, extra)
    if is_cuda(points):
        return _run_cuda(points, boxes, ext, mask)
    if is_torch(points):
        import torch

        pts = points.detach().numpy()
        params = _box_params_numpy(boxes.detach().numpy(), ext)
        return torch.from_numpy(_run_cpu(pts, params, mask))
    return _run_cpu(points, _box_params_numpy(boxes, ext), mask)


def points_in_boxes(points: Any, boxes: Any, extra: Any = 0.0) -> Any:
    """Index of the box containing each point, -1 for none.

    points: (P, 3+) float (columns after x, y, z ignored); boxes: (M, 7+) float;
    extra: scalar or (3,) margin added to every box's dx, dy, dz (faces move out by extra / 2).
    Returns (P,) int64, same kind and device as ``points``. Where boxes overlap, the lowest box
    index wins. A point on a face is inside.
    """
    return _dispatch(points, boxes, extra, mask=False)


def points_in_boxes_mask(points: Any, boxes: Any, extra: Any = 0.0) -> Any:
    """Containment of every point in every box: (P, M) bool (same rules as ``points_in_boxes``)."""
    return _dispatch(points, boxes, extra, mask=True)

