"""numba CPU kernels for ``point_ops`` (compiled on first use, cached on disk).

Every distance is computed in float64 as ``dx * dx + dy * dy + dz * dz`` (the same formula, in
the same order, as the CUDA kernels and the brute-force references in the tests), so results are
identical whatever the input dtype and wherever they run.
"""

from __future__ import annotations

import numba
import numpy as np

from .numba_threads import start_numba_threads

start_numba_threads()  # before any parallel kernel runs: keeps torch's thread count


@numba.njit(cache=True)
def _soa(xyz):
    """float64 x, y, z columns of (N, 3) points."""
    n = xyz.shape[0]
    x = np.empty(n)
    y = np.empty(n)
    z = np.empty(n)
    for i in range(n):
        x[i] = np.float64(xyz[i, 0])
        y[i] = np.float64(xyz[i, 1])
        z[i] = np.float64(xyz[i, 2])
    return x, y, z


# ------------------------------------------------------------------------------------------------
# farthest point sampling
# ------------------------------------------------------------------------------------------------

_LEAF = 32  # points per leaf of the FPS index
_GROUP = 16  # leaves per group


@numba.njit(cache=True, inline="always")
def _spread3(v):
    """The 10 low bits of v spaced three apart (bit k -> bit 3k)."""
    v &= 0x3FF
    v = (v | (v << 16)) & 0x30000FF
    v = (v | (v << 8)) & 0x300F00F
    v = (v | (v << 4)) & 0x30C30C3
    v = (v | (v << 2)) & 0x9249249
    return v


@numba.njit(cache=True)
def _min_max(a, i0, i1):
    """(min, max) of ``a[i0:i1]`` (i1 > i0), the first of equal values kept, as numpy's min / max.

    A plain loop instead of ``a.min()``: numba's reductions each add seconds to the first compile.
    """
    lo = a[i0]
    hi = a[i0]
    for i in range(i0 + 1, i1):
        v = a[i]
        if v < lo:
            lo = v
        if v > hi:
            hi = v
    return lo, hi


@numba.njit(cache=True)
def _int_zeros(n):
    """int64 zeros (a loop: ``np.zeros`` is one more numpy overload to compile)."""
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = 0
    return out


@numba.njit(cache=True)
def _gather3(x, y, z, order):
    """``x[order], y[order], z[order]`` by a loop (fancy indexing is slow to compile)."""
    n = order.shape[0]
    gx = np.empty(n)
    gy = np.empty(n)
    gz = np.empty(n)
    for t in range(n):
        gx[t] = x[order[t]]
        gy[t] = y[order[t]]
        gz[t] = z[order[t]]
    return gx, gy, gz


_RADIX_BITS = 15  # two passes over the 30-bit Morton codes


@numba.njit(cache=True)
def _morton_order(x, y, z):
    """Point order along a 3D Morton (Z-order) curve, 10 bits per axis (equal codes by index).

    A stable two-pass radix sort of the codes (ties stay in index order), which numba compiles
    much faster than its general sort.
    """
    n = x.shape[0]
    lo0, hi0 = _min_max(x, 0, n)
    lo1, hi1 = _min_max(y, 0, n)
    lo2, hi2 = _min_max(z, 0, n)
    ext = max(hi0 - lo0, hi1 - lo1, hi2 - lo2)
    scale = 1023.0 / ext if ext > 0 else 0.0
    codes = np.empty(n, dtype=np.int64)
    for i in range(n):
        q0 = min(int((x[i] - lo0) * scale), 1023)
        q1 = min(int((y[i] - lo1) * scale), 1023)
        q2 = min(int((z[i] - lo2) * scale), 1023)
        codes[i] = _spread3(q0) | (_spread3(q1) << 1) | (_spread3(q2) << 2)
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        order[i] = i
    spare = np.empty(n, dtype=np.int64)
    buckets = 1 << _RADIX_BITS
    count = np.empty(buckets + 1, dtype=np.int64)
    for shift in range(0, 2 * _RADIX_BITS, _RADIX_BITS):
        for d in range(buckets + 1):
            count[d] = 0
        for i in range(n):
            count[((codes[i] >> shift) & (buckets - 1)) + 1] += 1
        for d in range(buckets):
            count[d + 1] += count[d]
        for t in range(n):  # in the current order: stable
            i = order[t]
            d = (codes[i] >> shift) & (buckets - 1)
            spare[count[d]] = i
            count[d] += 1
        order, spare = spare, order
    return order


@numba.njit(cache=True, inline="always")
def _box_gap2(box, i, cx, cy, cz):
    """Squared distance from (cx, cy, cz) to the axis-aligned box ``box[i] = [x0, x1, y0, y1, z0, z1]``."""
    gx = max(box[i, 0] - cx, 0.0, cx - box[i, 1])
    gy = max(box[i, 2] - cy, 0.0, cy - box[i, 3])
    gz = max(box[i, 4] - cz, 0.0, cz - box[i, 5])
    return gx * gx + gy * gy + gz * gz


@numba.njit(cache=True)
def fps_frame(xyz, num_samples, out):
    """Greedy FPS of one frame into ``out`` (S,), exact, ties to the lowest index.

    The points are cut into leaves of ``_LEAF`` consecutive points along a Morton curve, and the
    leaves into groups of ``_GROUP``; leaves and groups keep their bounding box and the largest
    current min-distance among their points (with the lowest index reaching it). A new pick can
    only lower the distances inside a box nearer (squared) than that box's largest distance, so
    after the first picks most groups, and most leaves of the others, are skipped; the next pick is
    the best group's best point. Rounding is monotone, so a box distance computed in float64 never
    exceeds a computed point distance (same formula): the skips are exact.
    """
    n = xyz.shape[0]
    if num_samples == 0:
        return
    x0, y0, z0 = _soa(xyz)
    order = _morton_order(x0, y0, z0)
    nleaf = (n + _LEAF - 1) // _LEAF
    for leaf in range(nleaf):
        # a leaf's points in ascending index order (insertion sort of at most _LEAF): the first
        # maximum met is the lowest index
        a = leaf * _LEAF
        e = min(n, a + _LEAF)
        for t in range(a + 1, e):
            v = order[t]
            u = t
            while u > a and order[u - 1] > v:
                order[u] = order[u - 1]
                u -= 1
            order[u] = v
    px = np.empty(n)
    py = np.empty(n)
    pz = np.empty(n)
    dist = np.empty(n)
    for t in range(n):
        px[t] = x0[order[t]]
        py[t] = y0[order[t]]
        pz[t] = z0[order[t]]
        dist[t] = np.inf
    ngroup = (nleaf + _GROUP - 1) // _GROUP
    box = np.empty((nleaf, 6))
    leaf_max = np.empty(nleaf)
    leaf_arg = np.empty(nleaf, dtype=np.int64)  # original index of the leaf's best point
    gbox = np.empty((ngroup, 6))
    group_max = np.empty(ngroup)
    group_arg = np.empty(ngroup, dtype=np.int64)
    for leaf in range(nleaf):
        a = leaf * _LEAF
        e = min(n, a + _LEAF)
        box[leaf, 0], box[leaf, 1] = _min_max(px, a, e)
        box[leaf, 2], box[leaf, 3] = _min_max(py, a, e)
        box[leaf, 4], box[leaf, 5] = _min_max(pz, a, e)
        leaf_arg[leaf] = order[a]  # the leaf is sorted: its first index is its lowest
        leaf_max[leaf] = np.inf
    for g in range(ngroup):
        a = g * _GROUP
        e = min(nleaf, a + _GROUP)
        for c in range(0, 6, 2):
            lo = box[a, c]
            hi = box[a, c + 1]
            for leaf in range(a + 1, e):
                if box[leaf, c] < lo:
                    lo = box[leaf, c]
                if box[leaf, c + 1] > hi:
                    hi = box[leaf, c + 1]
            gbox[g, c] = lo
            gbox[g, c + 1] = hi
        arg = leaf_arg[a]
        for leaf in range(a + 1, e):
            if leaf_arg[leaf] < arg:
                arg = leaf_arg[leaf]
        group_arg[g] = arg
        group_max[g] = np.inf
    pick = 0
    for step in range(num_samples):
        out[step] = pick
        cx = x0[pick]
        cy = y0[pick]
        cz = z0[pick]
        for g in range(ngroup):
            gm = group_max[g]
            if gm == 0.0 or _box_gap2(gbox, g, cx, cy, cz) >= gm:
                continue
            la = g * _GROUP
            le = min(nleaf, la + _GROUP)
            for leaf in range(la, le):
                lm = leaf_max[leaf]
                if lm == 0.0 or _box_gap2(box, leaf, cx, cy, cz) >= lm:
                    continue
                a = leaf * _LEAF
                e = min(n, a + _LEAF)
                best = -1.0
                bestj = a
                for j in range(a, e):
                    dx = px[j] - cx
                    dy = py[j] - cy
                    dz = pz[j] - cz
                    dj = min(dist[j], dx * dx + dy * dy + dz * dz)
                    dist[j] = dj
                    if dj > best:  # strict: ties keep the earlier, lower index
                        best = dj
                        bestj = j
                leaf_max[leaf] = best
                leaf_arg[leaf] = order[bestj]
            best = -1.0
            besti = n
            for leaf in range(la, le):
                lm = leaf_max[leaf]
                if lm > best or (lm == best and leaf_arg[leaf] < besti):
                    best = lm
                    besti = leaf_arg[leaf]
            group_max[g] = best
            group_arg[g] = besti
        best = -1.0
        besti = n
        for g in range(ngroup):
            gm = group_max[g]
            if gm > best or (gm == best and group_arg[g] < besti):
                best = gm
                besti = group_arg[g]
        pick = besti


@numba.njit(cache=True, parallel=True)
def fps(xyz, num_samples, out):
    """xyz (B, N, 3) float; out (B, S) int64. Frames run in parallel."""
    for b in numba.prange(xyz.shape[0]):
        fps_frame(xyz[b], num_samples, out[b])


# ------------------------------------------------------------------------------------------------
# ball query
# ------------------------------------------------------------------------------------------------

_CELL_CAP = 4  # at most this many grid cells per point
_BQ_BLOCK = 64  # centres per parallel task


@numba.njit(cache=True)
def _grid_shape(x, y, z, radius):
    """Origin, cell size and (nx, ny, nz) of a uniform grid over one frame's points.

    Cells are at least ``radius`` (grown by 1e-6 so that rounding never puts a point within the
    radius more than one cell away) and grow until the grid has at most ``_CELL_CAP`` cells per
    point.
    """
    n = x.shape[0]
    x0, x1 = _min_max(x, 0, n)
    y0, y1 = _min_max(y, 0, n)
    z0, z1 = _min_max(z, 0, n)
    wx = x1 - x0
    wy = y1 - y0
    wz = z1 - z0
    cell = radius * (1.0 + 1e-6)
    cap = _CELL_CAP * n + 64
    while True:
        nx = int(wx / cell) + 1
        ny = int(wy / cell) + 1
        nz = int(wz / cell) + 1
        if float(nx) * float(ny) * float(nz) <= cap:
            break
        cell *= 1.25
    return x0, y0, z0, cell, nx, ny, nz


@numba.njit(cache=True)
def _build_grid(x, y, z, radius):
    """CSR of point indices per grid cell; each cell's list is ascending (counting sort)."""
    n = x.shape[0]
    x0, y0, z0, cell, nx, ny, nz = _grid_shape(x, y, z, radius)
    inv = 1.0 / cell
    cell_of = np.empty(n, dtype=np.int64)
    start = _int_zeros(nx * ny * nz + 1)
    for i in range(n):
        ix = min(int((x[i] - x0) * inv), nx - 1)
        iy = min(int((y[i] - y0) * inv), ny - 1)
        iz = min(int((z[i] - z0) * inv), nz - 1)
        c = (ix * ny + iy) * nz + iz
        cell_of[i] = c
        start[c + 1] += 1
    fill = np.empty(nx * ny * nz, dtype=np.int64)
    for c in range(nx * ny * nz):
        start[c + 1] += start[c]
        fill[c] = start[c]
    members = np.empty(n, dtype=np.int64)
    for i in range(n):  # ascending i: every cell's list is sorted
        c = cell_of[i]
        members[fill[c]] = i
        fill[c] += 1
    sx, sy, sz = _gather3(x, y, z, members)
    return x0, y0, z0, inv, nx, ny, nz, start, members, sx, sy, sz


@numba.njit(cache=True)
def _ball_linear(x, y, z, cx, cy, cz, r2, k, row):
    """Scan every point in index order, stopping at the k-th hit; returns the hit count."""
    cnt = 0
    for j in range(x.shape[0]):
        dx = x[j] - cx
        dy = y[j] - cy
        dz = z[j] - cz
        if dx * dx + dy * dy + dz * dz < r2:
            row[cnt] = j
            cnt += 1
            if cnt == k:
                break
    return cnt


@numba.njit(cache=True)
def _ball_one(x, y, z, x0, y0, z0, inv, nx, ny, nz, start, members, sx, sy, sz,
              cx, cy, cz, r2, k, linear_from, row):
    """Ball query of one centre into ``row`` (K,); returns the hit count (at most K).

    The 27 cells around the centre hold every point within the radius. ``row[:cnt]`` is kept
    sorted and holds the smallest hit indices seen so far; a cell's points are in ascending index
    order, so once the row is full a cell is left at its first index above the row's last.
    A centre whose cells hold more than ``linear_from`` points scans all points in index order
    instead (it stops at the K-th hit, which is cheaper when the ball covers most of the frame).
    """
    # cells of the centre, unclamped: a centre outside the grid has fewer (or no) neighbours
    fx = int(np.floor((cx - x0) * inv))
    fy = int(np.floor((cy - y0) * inv))
    fz = int(np.floor((cz - z0) * inv))
    ax0 = max(fx - 1, 0)
    ax1 = min(fx + 1, nx - 1)
    ay0 = max(fy - 1, 0)
    ay1 = min(fy + 1, ny - 1)
    az0 = max(fz - 1, 0)
    az1 = min(fz + 1, nz - 1)
    if ax1 < ax0 or ay1 < ay0 or az1 < az0:
        return 0
    cand = 0
    for ix in range(ax0, ax1 + 1):
        for iy in range(ay0, ay1 + 1):
            base = (ix * ny + iy) * nz
            cand += start[base + az1 + 1] - start[base + az0]
    if cand > linear_from:
        return _ball_linear(x, y, z, cx, cy, cz, r2, k, row)
    cnt = 0
    for ix in range(ax0, ax1 + 1):
        for iy in range(ay0, ay1 + 1):
            base = (ix * ny + iy) * nz
            for iz in range(az0, az1 + 1):
                c = base + iz
                for t in range(start[c], start[c + 1]):
                    j = members[t]
                    if cnt == k and j > row[k - 1]:
                        break
                    dx = sx[t] - cx
                    dy = sy[t] - cy
                    dz = sz[t] - cz
                    if dx * dx + dy * dy + dz * dz < r2:
                        if cnt < k:
                            pos = cnt
                            cnt += 1
                        else:
                            pos = k - 1  # drops the largest index
                        while pos > 0 and row[pos - 1] > j:
                            row[pos] = row[pos - 1]
                            pos -= 1
                        row[pos] = j
    return cnt


@numba.njit(cache=True)
def _ball_centres(x, y, z, x0, y0, z0, inv, nx, ny, nz, start, members, sx, sy, sz,
                  cb, q0, q1, r2, k, linear_from, idx_b, count_b):
    """Centres ``q0:q1`` of one frame (grid built), padding included."""
    for q in range(q0, q1):
        row = idx_b[q]
        cnt = _ball_one(x, y, z, x0, y0, z0, inv, nx, ny, nz, start, members, sx, sy, sz,
                        np.float64(cb[q, 0]), np.float64(cb[q, 1]), np.float64(cb[q, 2]),
                        r2, k, linear_from, row)
        count_b[q] = cnt
        first = row[0] if cnt > 0 else 0
        for t in range(cnt, k):
            row[t] = first


@numba.njit(cache=True)
def ball_frame(xyz_b, cb, radius, k, idx_b, count_b):
    """One whole frame on the calling thread."""
    n = xyz_b.shape[0]
    if n == 0:
        idx_b[:, :] = 0
        count_b[:] = 0
        return
    x, y, z = _soa(xyz_b)
    x0, y0, z0, inv, nx, ny, nz, start, members, sx, sy, sz = _build_grid(x, y, z, radius)
    _ball_centres(x, y, z, x0, y0, z0, inv, nx, ny, nz, start, members, sx, sy, sz,
                  cb, 0, cb.shape[0], radius * radius, k, max(n // 8, 4 * k), idx_b, count_b)


@numba.njit(cache=True, parallel=True)
def ball_query_frames(xyz, centers, radius, k, idx, count):
    """Like ``ball_query``, with the frames in parallel (many small frames, e.g. one per ROI)."""
    for b in numba.prange(xyz.shape[0]):
        ball_frame(xyz[b], centers[b], radius, k, idx[b], count[b])


@numba.njit(cache=True, parallel=True)
def ball_query(xyz, centers, radius, k, idx, count):
    """xyz (B, N, 3), centers (B, S, 3) float; idx (B, S, K), count (B, S) int64.

    Frame by frame: the grid is built on the calling thread (one counting sort), then blocks of
    centres run in parallel.
    """
    nb, n, s = xyz.shape[0], xyz.shape[1], centers.shape[1]
    nblk = (s + _BQ_BLOCK - 1) // _BQ_BLOCK
    for b in range(nb):
        if n == 0:
            idx[b] = 0
            count[b] = 0
            continue
        x, y, z = _soa(xyz[b])
        x0, y0, z0, inv, nx, ny, nz, start, members, sx, sy, sz = _build_grid(x, y, z, radius)
        for blk in numba.prange(nblk):
            _ball_centres(x, y, z, x0, y0, z0, inv, nx, ny, nz, start, members, sx, sy, sz,
                          centers[b], blk * _BQ_BLOCK, min(s, (blk + 1) * _BQ_BLOCK), radius * radius, k,
                          max(n // 8, 4 * k), idx[b], count[b])


# Small calls run serial kernels on the calling thread: waking the thread pool costs more than the
# work, and a serial kernel compiles several times faster than a parallel one, so a small first
# call never pays for a parallel compile. With one numba thread nothing runs parallel. Serial ball
# query and three-NN loop over the frames in Python, so only up to SERIAL_FRAMES frames.
SERIAL_QUERIES = 2048  # ball-query centres or three-NN unknown points, over the whole batch
SERIAL_ELEMENTS = 1 << 18  # output elements of grouping and interpolation
SERIAL_FRAMES = 64


def serial(work: int, limit: int, frames: int = 1) -> bool:
    return frames <= SERIAL_FRAMES and (work <= limit or numba.get_num_threads() == 1)


def by_frames(frames: int, queries: int, block: int) -> bool:
    """Parallelise over frames rather than over the queries of each frame?

    Yes when there are enough frames to keep every thread busy, or too few queries per frame to
    split: one parallel region per frame costs a few microseconds, a lot for a small frame.
    """
    return frames > 1 and (frames >= 2 * numba.get_num_threads() or queries < 4 * block)


# ------------------------------------------------------------------------------------------------
# grouping and interpolation
# ------------------------------------------------------------------------------------------------

_ROW_BLOCK = 4096  # output elements of one feature row per parallel task (forward passes)


@numba.njit(cache=True, parallel=True)
def group_points(features, idx, out):
    """features (B, C, N); idx (B, S, K) int64; out (B, C, S, K).

    Tasks are blocks of centres of one (frame, channel) row, so that a few rows (xyz: C = 3)
    still spread over every thread.
    """
    nb, nc = features.shape[0], features.shape[1]
    s, k = idx.shape[1], idx.shape[2]
    per = max(1, _ROW_BLOCK // max(k, 1))
    nblk = (s + per - 1) // per
    for t in numba.prange(nb * nc * nblk):
        bc = t // nblk
        blk = t - bc * nblk
        b = bc // nc
        c = bc - b * nc
        f = features[b, c]
        o = out[b, c]
        ib = idx[b]
        for i in range(blk * per, min(s, (blk + 1) * per)):
            for j in range(k):
                o[i, j] = f[ib[i, j]]


@numba.njit(cache=True)
def group_points_serial(features, idx, out):
    """Same result as ``group_points`` on the calling thread, for small calls."""
    nb, nc = features.shape[0], features.shape[1]
    s, k = idx.shape[1], idx.shape[2]
    for b in range(nb):
        ib = idx[b]
        for c in range(nc):
            f = features[b, c]
            o = out[b, c]
            for i in range(s):
                for j in range(k):
                    o[i, j] = f[ib[i, j]]


@numba.njit(cache=True, parallel=True)
def group_points_grad(grad, idx, out):
    """Backward of ``group_points``: out (B, C, N) = scatter-add of grad (B, C, S, K) at idx.

    One task per (frame, channel) row, which no other task writes: no atomics, and the sums run
    in a fixed order (deterministic).
    """
    nb, nc = grad.shape[0], grad.shape[1]
    s, k = idx.shape[1], idx.shape[2]
    for bc in numba.prange(nb * nc):
        b = bc // nc
        c = bc - b * nc
        o = out[b, c]
        o[:] = 0
        g = grad[b, c]
        ib = idx[b]
        for i in range(s):
            for j in range(k):
                o[ib[i, j]] += g[i, j]


@numba.njit(cache=True)
def _column_grid(kx, ky, kz):
    """BEV columns over one frame's known points, about two points per column (CSR, SoA).

    LiDAR points spread in x, y far more than in z, so columns (all z) are the natural cells.
    """
    m = kx.shape[0]
    x0, x1 = _min_max(kx, 0, m)
    y0, y1 = _min_max(ky, 0, m)
    wx = x1 - x0
    wy = y1 - y0
    cells = max(m / 2.0, 1.0)
    h = max(np.sqrt(wx * wy / cells), max(wx, wy) / cells)
    if not h > 0.0:
        h = 1.0
    inv = 1.0 / h
    nx = int(wx * inv) + 1
    ny = int(wy * inv) + 1
    col = np.empty(m, dtype=np.int64)
    start = _int_zeros(nx * ny + 1)
    for j in range(m):
        c = min(int((kx[j] - x0) * inv), nx - 1) * ny + min(int((ky[j] - y0) * inv), ny - 1)
        col[j] = c
        start[c + 1] += 1
    fill = np.empty(nx * ny, dtype=np.int64)
    for c in range(nx * ny):
        start[c + 1] += start[c]
        fill[c] = start[c]
    members = np.empty(m, dtype=np.int64)
    for j in range(m):
        members[fill[col[j]]] = j
        fill[col[j]] += 1
    # slack for the rounding of the cell assignment against the cell borders used in the bounds
    eps = 1e-6 * h + 1e-9 * (abs(x0) + abs(y0) + wx + wy)
    sx, sy, sz = _gather3(kx, ky, kz, members)
    return x0, y0, h, inv, nx, ny, start, members, sx, sy, sz, eps


@numba.njit(cache=True, inline="always")
def _scan_column(c, start, members, sx, sy, sz, ux, uy, uz, b0, b1, b2, i0, i1, i2):
    """Merge column ``c``'s points into the best three, ordered by (squared distance, index)."""
    for t in range(start[c], start[c + 1]):
        j = members[t]
        dx = sx[t] - ux
        dy = sy[t] - uy
        dz = sz[t] - uz
        d = dx * dx + dy * dy + dz * dz
        if d < b2 or (d == b2 and j < i2):
            if d < b1 or (d == b1 and j < i1):
                b2 = b1
                i2 = i1
                if d < b0 or (d == b0 and j < i0):
                    b1 = b0
                    i1 = i0
                    b0 = d
                    i0 = j
                else:
                    b1 = d
                    i1 = j
            else:
                b2 = d
                i2 = j
    return b0, b1, b2, i0, i1, i2


@numba.njit(cache=True)
def _three_nn_one(x0, y0, h, inv, nx, ny, start, members, sx, sy, sz, eps, ux, uy, uz, dist_row, idx_row):
    """The three nearest known points of (ux, uy, uz), ordered by (squared distance, index).

    Rings of columns around the query's column are scanned outwards until everything not yet
    scanned (outside the block of scanned columns) is provably farther than the third best.
    """
    m = members.shape[0]
    qx = min(max(int(np.floor((ux - x0) * inv)), 0), nx - 1)
    qy = min(max(int(np.floor((uy - y0) * inv)), 0), ny - 1)
    b0 = np.inf
    b1 = np.inf
    b2 = np.inf
    i0 = m
    i1 = m
    i2 = m
    r = 0
    while True:
        for ix in range(max(qx - r, 0), min(qx + r, nx - 1) + 1):
            if ix == qx - r or ix == qx + r:
                for iy in range(max(qy - r, 0), min(qy + r, ny - 1) + 1):
                    b0, b1, b2, i0, i1, i2 = _scan_column(ix * ny + iy, start, members, sx, sy, sz,
                                                          ux, uy, uz, b0, b1, b2, i0, i1, i2)
            else:  # inside the ring's x range only its two y ends are new (r > 0 here)
                if qy - r >= 0:
                    b0, b1, b2, i0, i1, i2 = _scan_column(ix * ny + qy - r, start, members, sx, sy, sz,
                                                          ux, uy, uz, b0, b1, b2, i0, i1, i2)
                if qy + r < ny:
                    b0, b1, b2, i0, i1, i2 = _scan_column(ix * ny + qy + r, start, members, sx, sy, sz,
                                                          ux, uy, uz, b0, b1, b2, i0, i1, i2)
        # distance to the nearest column outside the scanned block
        lb = np.inf
        if qx + r + 1 < nx:
            lb = min(lb, x0 + (qx + r + 1) * h - ux)
        if qx - r - 1 >= 0:
            lb = min(lb, ux - (x0 + (qx - r) * h))
        if qy + r + 1 < ny:
            lb = min(lb, y0 + (qy + r + 1) * h - uy)
        if qy - r - 1 >= 0:
            lb = min(lb, uy - (y0 + (qy - r) * h))
        if lb == np.inf:
            break  # every column scanned
        lb -= eps
        if lb > 0.0 and lb * lb > b2:
            break
        r += 1
    dist_row[0] = np.sqrt(b0)
    dist_row[1] = np.sqrt(b1)
    dist_row[2] = np.sqrt(b2)
    idx_row[0] = i0
    idx_row[1] = i1
    idx_row[2] = i2


_NN_BLOCK = 256  # unknown points per parallel task


@numba.njit(cache=True)
def three_nn_frame(ub, kb, i0, i1, dist_b, idx_b):
    kx, ky, kz = _soa(kb)
    x0, y0, h, inv, nx, ny, start, members, sx, sy, sz, eps = _column_grid(kx, ky, kz)
    for i in range(i0, i1):
        _three_nn_one(x0, y0, h, inv, nx, ny, start, members, sx, sy, sz, eps,
                      np.float64(ub[i, 0]), np.float64(ub[i, 1]), np.float64(ub[i, 2]), dist_b[i], idx_b[i])


@numba.njit(cache=True, parallel=True)
def three_nn_frames(unknown, known, dist, idx):
    """Like ``three_nn``, with the frames in parallel."""
    for b in numba.prange(unknown.shape[0]):
        three_nn_frame(unknown[b], known[b], 0, unknown.shape[1], dist[b], idx[b])


@numba.njit(cache=True, parallel=True)
def three_nn(unknown, known, dist, idx):
    """unknown (B, n, 3), known (B, m, 3) float (m >= 3); dist (B, n, 3) float; idx (B, n, 3) int64.

    Frame by frame: the column grid over the known points is built on the calling thread, then
    blocks of unknown points run in parallel.
    """
    nb, n = unknown.shape[0], unknown.shape[1]
    nblk = (n + _NN_BLOCK - 1) // _NN_BLOCK
    for b in range(nb):
        kx, ky, kz = _soa(known[b])
        x0, y0, h, inv, nx, ny, start, members, sx, sy, sz, eps = _column_grid(kx, ky, kz)
        ub = unknown[b]
        for blk in numba.prange(nblk):
            for i in range(blk * _NN_BLOCK, min(n, (blk + 1) * _NN_BLOCK)):
                _three_nn_one(x0, y0, h, inv, nx, ny, start, members, sx, sy, sz, eps,
                              np.float64(ub[i, 0]), np.float64(ub[i, 1]), np.float64(ub[i, 2]),
                              dist[b, i], idx[b, i])


@numba.njit(cache=True, parallel=True)
def three_interpolate(features, idx, weight, out):
    """features (B, C, m); idx (B, n, 3) int64; weight (B, n, 3); out (B, C, n)."""
    nb, nc = features.shape[0], features.shape[1]
    n = idx.shape[1]
    nblk = (n + _ROW_BLOCK - 1) // _ROW_BLOCK
    for t in numba.prange(nb * nc * nblk):
        bc = t // nblk
        blk = t - bc * nblk
        b = bc // nc
        c = bc - b * nc
        f = features[b, c]
        o = out[b, c]
        ib = idx[b]
        wb = weight[b]
        for i in range(blk * _ROW_BLOCK, min(n, (blk + 1) * _ROW_BLOCK)):
            o[i] = wb[i, 0] * f[ib[i, 0]] + wb[i, 1] * f[ib[i, 1]] + wb[i, 2] * f[ib[i, 2]]


@numba.njit(cache=True)
def three_interpolate_serial(features, idx, weight, out):
    """Same result as ``three_interpolate`` on the calling thread, for small calls."""
    nb, nc = features.shape[0], features.shape[1]
    n = idx.shape[1]
    for b in range(nb):
        ib = idx[b]
        wb = weight[b]
        for c in range(nc):
            f = features[b, c]
            o = out[b, c]
            for i in range(n):
                o[i] = wb[i, 0] * f[ib[i, 0]] + wb[i, 1] * f[ib[i, 1]] + wb[i, 2] * f[ib[i, 2]]


@numba.njit(cache=True, parallel=True)
def three_interpolate_grad(grad, idx, weight, out):
    """Backward w.r.t. the features: out (B, C, m) = scatter-add of weight * grad (B, C, n).

    One task per (frame, channel) row: no atomics, deterministic sums.
    """
    nb, nc = grad.shape[0], grad.shape[1]
    n = idx.shape[1]
    for bc in numba.prange(nb * nc):
        b = bc // nc
        c = bc - b * nc
        o = out[b, c]
        o[:] = 0
        g = grad[b, c]
        ib = idx[b]
        wb = weight[b]
        for i in range(n):
            gi = g[i]
            o[ib[i, 0]] += wb[i, 0] * gi
            o[ib[i, 1]] += wb[i, 1] * gi
            o[ib[i, 2]] += wb[i, 2] * gi


@numba.njit(cache=True, parallel=True)
def three_interpolate_grad_weight(grad, features, idx, out):
    """Backward w.r.t. the weights: out[b, i, j] = sum_c grad[b, c, i] * features[b, c, idx[b, i, j]]."""
    nb, nc = grad.shape[0], grad.shape[1]
    n = idx.shape[1]
    nblk = (n + _NN_BLOCK - 1) // _NN_BLOCK
    for t in numba.prange(nb * nblk):
        b = t // nblk
        blk = t - b * nblk
        for i in range(blk * _NN_BLOCK, min(n, (blk + 1) * _NN_BLOCK)):
            for j in range(3):
                col = idx[b, i, j]
                acc = 0.0  # float64 accumulation over the channels
                for c in range(nc):
                    acc += grad[b, c, i] * features[b, c, col]
                out[b, i, j] = acc
