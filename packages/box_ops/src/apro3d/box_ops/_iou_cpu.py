"""numba CPU kernels for rotated-box overlap and greedy NMS.

All geometry runs in float64 whatever the input dtype. The scalar helpers at the top call no other
function, so ``_iou_cuda`` compiles the very same Python source (``.py_func``) as CUDA device
functions: CPU and GPU results come from one implementation of the clipping.

How the exact intersection is computed: box B is expressed in box A's frame, where A is the
axis-aligned rectangle ``[-ahx, ahx] x [-ahy, ahy]``. Separating-axis tests on both boxes' axes
reject disjoint pairs, containment tests accept nested pairs, and everything else clips B's four
corners against A's four sides (Sutherland-Hodgman) and takes the shoelace area. Working relative to
A's centre keeps the coordinates at the size of the boxes, so 1 cm boxes 70 m from the origin keep
their digits.

Importing this module compiles nothing; kernels compile on first call (cached on disk). numba's
``inline="always"`` copies and re-types a helper's IR at every call site: the clipping is inlined
once, into ``pair_iou`` (kept inlined, as plain calls measured slower), and no helper calls it
twice. Small calls run the serial kernels, whose compile is much cheaper than that of the
``parallel=True`` ones.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .numba_threads import start_numba_threads

start_numba_threads()  # before any parallel kernel runs: keeps torch's thread count

# Scratch polygon capacity. Clipping a quadrilateral by four half-planes yields at most 8 vertices
# for a convex input; 24 also covers the worst case a rounding-induced non-convex chain could
# produce (each half-plane adds at most half of the current count), so no write can overflow.
SCRATCH = 24

# Relative and absolute slack added to bounding extents so that pruning never rejects a pair whose
# true intersection is positive because of rounding in the extent itself.
_REL_SLACK = 1e-12
_ABS_SLACK = 1e-12


@njit(cache=True, inline="always")
def rect_inter_area(tx, ty, c, s, ahx, ahy, bhx, bhy, px, py):
    """Area of A ∩ B for A = [-ahx, ahx] x [-ahy, ahy] and B centred at (tx, ty) in A's frame,
    turned by the angle with cosine ``c`` and sine ``s`` relative to A, half sizes (bhx, bhy).

    ``px, py``: float64 scratch of shape (2, SCRATCH): two polygon buffers, used in turn.
    """
    ac = abs(c)
    as_ = abs(s)
    # B's extent along A's axes.
    ebx = ac * bhx + as_ * bhy
    eby = as_ * bhx + ac * bhy
    if abs(tx) >= ahx + ebx or abs(ty) >= ahy + eby:
        return 0.0
    # A's centre and extent in B's frame.
    u = -(c * tx + s * ty)
    v = s * tx - c * ty
    eax = ac * ahx + as_ * ahy
    eay = as_ * ahx + ac * ahy
    if abs(u) >= bhx + eax or abs(v) >= bhy + eay:
        return 0.0
    area_a = 4.0 * ahx * ahy
    area_b = 4.0 * bhx * bhy
    if abs(tx) + ebx <= ahx and abs(ty) + eby <= ahy:
        return area_b
    if abs(u) + eax <= bhx and abs(v) + eay <= bhy:
        return area_a
    # B's corners in A's frame, counter-clockwise.
    cx = c * bhx
    sx = s * bhx
    cy = c * bhy
    sy = s * bhy
    px[0, 0] = tx + cx - sy
    py[0, 0] = ty + sx + cy
    px[0, 1] = tx - cx - sy
    py[0, 1] = ty - sx + cy
    px[0, 2] = tx - cx + sy
    py[0, 2] = ty - sx - cy
    px[0, 3] = tx + cx + sy
    py[0, 3] = ty + sx - cy
    n = 4
    src = 0  # the buffer row holding the current polygon
    for side in range(4):
        # side 0: x <= ahx, 1: -x <= ahx, 2: y <= ahy, 3: -y <= ahy
        use_x = side < 2
        lim = ahx if use_x else ahy
        sign = 1.0 if side % 2 == 0 else -1.0
        # B (hence every polygon clipped from it) lies inside this half-plane: nothing to cut.
        if sign * (tx if use_x else ty) + (ebx if use_x else eby) <= lim:
            continue
        dst = 1 - src
        m = 0
        ix = px[src, n - 1]
        iy = py[src, n - 1]
        vi = sign * (ix if use_x else iy)
        for k in range(n):
            jx = px[src, k]
            jy = py[src, k]
            vj = sign * (jx if use_x else jy)
            if (vi <= lim) != (vj <= lim) and m < SCRATCH:
                t = (lim - vi) / (vj - vi)
                if use_x:
                    px[dst, m] = sign * lim
                    py[dst, m] = iy + t * (jy - iy)
                else:
                    px[dst, m] = ix + t * (jx - ix)
                    py[dst, m] = sign * lim
                m += 1
            if vj <= lim and m < SCRATCH:
                px[dst, m] = jx
                py[dst, m] = jy
                m += 1
            ix = jx
            iy = jy
            vi = vj
        n = m
        if n < 3:
            return 0.0
        src = dst
    acc = 0.0
    for k in range(n):
        kn = k + 1 if k + 1 < n else 0
        acc += px[src, k] * py[src, kn] - px[src, kn] * py[src, k]
    inter = 0.5 * abs(acc)
    if inter > area_a:
        inter = area_a
    if inter > area_b:
        inter = area_b
    return inter


@njit(cache=True, inline="always")
def rect_inter_upper_bound(tx, ty, c, s, ahx, ahy, bhx, bhy):
    """Cheap upper bound of the intersection area: A ∩ (B's bounding box in A's frame)."""
    ac = abs(c)
    as_ = abs(s)
    ebx = ac * bhx + as_ * bhy
    eby = as_ * bhx + ac * bhy
    wx = min(ahx, tx + ebx) - max(-ahx, tx - ebx)
    wy = min(ahy, ty + eby) - max(-ahy, ty - eby)
    if wx <= 0.0 or wy <= 0.0:
        return 0.0
    ub = wx * wy
    b_area = 4.0 * bhx * bhy
    if ub > b_area:
        ub = b_area
    return ub


@njit(cache=True)
def box_params(boxes):
    """(N, >=7) boxes -> (N, 12) float64: x, y, hx, hy, cos, sin, z0, z1, aabb x0, x1, y0, y1."""
    n = boxes.shape[0]
    out = np.empty((n, 12), dtype=np.float64)
    for i in range(n):
        x = np.float64(boxes[i, 0])
        y = np.float64(boxes[i, 1])
        z = np.float64(boxes[i, 2])
        hx = 0.5 * np.float64(boxes[i, 3])
        hy = 0.5 * np.float64(boxes[i, 4])
        hz = 0.5 * np.float64(boxes[i, 5])
        h = np.float64(boxes[i, 6])
        c = math.cos(h)
        s = math.sin(h)
        ex = (abs(c) * hx + abs(s) * hy) * (1.0 + _REL_SLACK) + _ABS_SLACK
        ey = (abs(s) * hx + abs(c) * hy) * (1.0 + _REL_SLACK) + _ABS_SLACK
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = hx
        out[i, 3] = hy
        out[i, 4] = c
        out[i, 5] = s
        out[i, 6] = z - hz
        out[i, 7] = z + hz
        out[i, 8] = x - ex
        out[i, 9] = x + ex
        out[i, 10] = y - ey
        out[i, 11] = y + ey
    return out


@njit(cache=True, inline="always")
def pair_iou(pa, i, pb, j, use_z, px, py):
    """IoU of box i of params ``pa`` and box j of params ``pb``: BEV, or 3D when ``use_z``."""
    area_a = 4.0 * pa[i, 2] * pa[i, 3]
    area_b = 4.0 * pb[j, 2] * pb[j, 3]
    hz = 0.0
    if use_z:
        hz = min(pa[i, 7], pb[j, 7]) - max(pa[i, 6], pb[j, 6])
        if hz <= 0.0:
            return 0.0
    # exact BEV intersection, with B expressed in A's frame
    ca = pa[i, 4]
    sa = pa[i, 5]
    cb = pb[j, 4]
    sb = pb[j, 5]
    dx = pb[j, 0] - pa[i, 0]
    dy = pb[j, 1] - pa[i, 1]
    tx = ca * dx + sa * dy
    ty = ca * dy - sa * dx
    c = cb * ca + sb * sa
    s = sb * ca - cb * sa
    inter = rect_inter_area(tx, ty, c, s, pa[i, 2], pa[i, 3], pb[j, 2], pb[j, 3], px, py)
    if use_z:
        inter = inter * hz
        va = area_a * (pa[i, 7] - pa[i, 6])
        vb = area_b * (pb[j, 7] - pb[j, 6])
        union = va + vb - inter
    else:
        union = area_a + area_b - inter
    if inter <= 0.0:
        return 0.0
    iou = inter / union
    if iou > 1.0:
        iou = 1.0
    return iou


@njit(cache=True, parallel=True)
def iou_matrix(a, b, out, use_z):
    """out[i, j] = IoU(a[i], b[j]); ``out`` must be zero-filled: only overlapping pairs are written.

    Pruning: b is sorted by the left edge of its bounding box, so each row scans only the b boxes
    whose bounding box can overlap in x, then tests y (and z), and clips only what is left.
    """
    n = a.shape[0]
    m = b.shape[0]
    if n == 0 or m == 0:
        return
    pa = box_params(a)
    pb = box_params(b)
    order = np.argsort(pb[:, 8])
    pb = pb[order]  # contiguous rows in sweep order
    x0_sorted = pb[:, 8].copy()
    max_w = 0.0
    for j in range(m):
        w = pb[j, 9] - pb[j, 8]
        if w > max_w:
            max_w = w
    for i in prange(n):
        px = np.empty((2, SCRATCH), dtype=np.float64)
        py = np.empty((2, SCRATCH), dtype=np.float64)
        ax0 = pa[i, 8]
        ay0 = pa[i, 10]
        ay1 = pa[i, 11]
        lo = np.searchsorted(x0_sorted, ax0 - max_w)
        hi = np.searchsorted(x0_sorted, pa[i, 9], side="right")
        for k in range(lo, hi):
            if pb[k, 9] < ax0 or pb[k, 11] < ay0 or pb[k, 10] > ay1:
                continue
            if use_z and (pb[k, 7] <= pa[i, 6] or pb[k, 6] >= pa[i, 7]):
                continue
            iou = pair_iou(pa, i, pb, k, use_z, px, py)
            if iou > 0.0:
                out[i, order[k]] = iou


@njit(cache=True)
def iou_matrix_serial(a, b, out, use_z):
    """Same result as ``iou_matrix`` without the thread-pool start, for small calls."""
    n = a.shape[0]
    m = b.shape[0]
    if n == 0 or m == 0:
        return
    pa = box_params(a)
    pb = box_params(b)
    px = np.empty((2, SCRATCH), dtype=np.float64)
    py = np.empty((2, SCRATCH), dtype=np.float64)
    for i in range(n):
        for j in range(m):
            if pb[j, 9] < pa[i, 8] or pb[j, 8] > pa[i, 9] or pb[j, 11] < pa[i, 10] or pb[j, 10] > pa[i, 11]:
                continue
            if use_z and (pb[j, 7] <= pa[i, 6] or pb[j, 6] >= pa[i, 7]):
                continue
            iou = pair_iou(pa, i, pb, j, use_z, px, py)
            if iou > 0.0:
                out[i, j] = iou


@njit(cache=True, parallel=True)
def iou_aligned(a, b, out, use_z):
    """out[i] = IoU(a[i], b[i])."""
    n = a.shape[0]
    if n == 0:
        return
    pa = box_params(a)
    pb = box_params(b)
    n_chunks = min(n, 64)
    for chunk in prange(n_chunks):
        px = np.empty((2, SCRATCH), dtype=np.float64)
        py = np.empty((2, SCRATCH), dtype=np.float64)
        for i in range(chunk * n // n_chunks, (chunk + 1) * n // n_chunks):
            out[i] = pair_iou(pa, i, pb, i, use_z, px, py)


@njit(cache=True)
def iou_aligned_serial(a, b, out, use_z):
    """Same result as ``iou_aligned`` on the calling thread, for small calls."""
    n = a.shape[0]
    if n == 0:
        return
    pa = box_params(a)
    pb = box_params(b)
    px = np.empty((2, SCRATCH), dtype=np.float64)
    py = np.empty((2, SCRATCH), dtype=np.float64)
    for i in range(n):
        out[i] = pair_iou(pa, i, pb, i, use_z, px, py)


@njit(cache=True)
def iou_2d_rows(a, b, out, i0, i1):
    """Rows ``i0 <= i < i1`` of the image-box IoU matrix (the serial kernel, and one parallel task).

    Axis-aligned image boxes (x1, y1, x2, y2), continuous coordinates (no +1 pixel).
    """
    m = b.shape[0]
    for i in range(i0, i1):
        ax1 = np.float64(a[i, 0])
        ay1 = np.float64(a[i, 1])
        ax2 = np.float64(a[i, 2])
        ay2 = np.float64(a[i, 3])
        area_a = (ax2 - ax1) * (ay2 - ay1)
        for j in range(m):
            bx1 = np.float64(b[j, 0])
            by1 = np.float64(b[j, 1])
            bx2 = np.float64(b[j, 2])
            by2 = np.float64(b[j, 3])
            w = min(ax2, bx2) - max(ax1, bx1)
            h = min(ay2, by2) - max(ay1, by1)
            if w <= 0.0 or h <= 0.0:
                out[i, j] = 0.0
                continue
            inter = w * h
            area_b = (bx2 - bx1) * (by2 - by1)
            out[i, j] = min(inter / (area_a + area_b - inter), 1.0)


@njit(cache=True, parallel=True)
def iou_2d_matrix(a, b, out):
    """``iou_2d_rows`` over every row, rows in parallel."""
    for i in prange(a.shape[0]):
        iou_2d_rows(a, b, out, i, i + 1)


@njit(cache=True)
def nms_sorted(boxes, iou_threshold, max_keep):
    """Greedy NMS over ``boxes`` already sorted by descending score.

    Returns the kept positions (int64, in order). A candidate is suppressed by an already kept box
    when their exact BEV IoU is strictly greater than ``iou_threshold`` (>= 0).

    Instead of the N x N overlap matrix, each candidate is compared only with the kept boxes in the
    3 x 3 neighbourhood of a uniform grid whose cells are at least as wide as the widest bounding
    box (two boxes whose bounding boxes overlap have centres at most one cell apart), and the exact
    IoU is only computed when the cheap bound ``A ∩ bbox(B)`` could still exceed the threshold.
    Greedy NMS is sequential by nature; this kernel runs on one core.
    """
    n = boxes.shape[0]
    keep = np.empty(min(n, max_keep), dtype=np.int64)
    if n == 0 or max_keep == 0:
        return keep[:0]
    p = box_params(boxes)
    cell = 0.0
    x_min = p[0, 0]
    x_max = p[0, 0]
    y_min = p[0, 1]
    y_max = p[0, 1]
    for i in range(n):
        cell = max(cell, p[i, 9] - p[i, 8], p[i, 11] - p[i, 10])
        x_min = min(x_min, p[i, 0])
        x_max = max(x_max, p[i, 0])
        y_min = min(y_min, p[i, 1])
        y_max = max(y_max, p[i, 1])
    cell = cell * (1.0 + 1e-9) + 1e-9
    # A far outlier with tiny boxes would ask for a huge grid: coarsen until it is O(N) cells.
    max_cells = 4 * n + 64
    while ((x_max - x_min) / cell + 1.0) * ((y_max - y_min) / cell + 1.0) > max_cells:
        cell *= 2.0
    nx = int((x_max - x_min) / cell) + 1
    ny = int((y_max - y_min) / cell) + 1
    head = np.full(nx * ny, -1, dtype=np.int64)
    nxt = np.empty(n, dtype=np.int64)
    gx = np.empty(n, dtype=np.int64)
    gy = np.empty(n, dtype=np.int64)
    for i in range(n):
        gx[i] = min(int((p[i, 0] - x_min) / cell), nx - 1)
        gy[i] = min(int((p[i, 1] - y_min) / cell), ny - 1)
    px = np.empty((2, SCRATCH), dtype=np.float64)
    py = np.empty((2, SCRATCH), dtype=np.float64)
    thr = iou_threshold
    n_keep = 0
    for i in range(n):
        suppressed = False
        area_i = 4.0 * p[i, 2] * p[i, 3]
        for cx in range(max(gx[i] - 1, 0), min(gx[i] + 2, nx)):
            if suppressed:
                break
            for cy in range(max(gy[i] - 1, 0), min(gy[i] + 2, ny)):
                if suppressed:
                    break
                k = head[cx * ny + cy]
                while k >= 0:
                    if not (p[k, 9] < p[i, 8] or p[k, 8] > p[i, 9]
                            or p[k, 11] < p[i, 10] or p[k, 10] > p[i, 11]):
                        area_k = 4.0 * p[k, 2] * p[k, 3]
                        # IoU > thr  <=>  inter * (1 + thr) > thr * (area_k + area_i)
                        ca = p[k, 4]
                        sa = p[k, 5]
                        dx = p[i, 0] - p[k, 0]
                        dy = p[i, 1] - p[k, 1]
                        tx = ca * dx + sa * dy
                        ty = ca * dy - sa * dx
                        c = p[i, 4] * ca + p[i, 5] * sa
                        s = p[i, 5] * ca - p[i, 4] * sa
                        ub = rect_inter_upper_bound(tx, ty, c, s, p[k, 2], p[k, 3], p[i, 2], p[i, 3])
                        if ub * (1.0 + thr) * (1.0 + 1e-9) > thr * (area_k + area_i):
                            if pair_iou(p, k, p, i, False, px, py) > thr:
                                suppressed = True
                                break
                    k = nxt[k]
        if not suppressed:
            keep[n_keep] = i
            n_keep += 1
            if n_keep == max_keep:
                break
            cell_id = gx[i] * ny + gy[i]
            nxt[i] = head[cell_id]
            head[cell_id] = i
    return keep[:n_keep]
