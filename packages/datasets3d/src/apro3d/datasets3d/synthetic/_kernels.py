"""numba kernel of the ray caster (imported on first use: compiling is not free)."""

import numba
import numpy as np

from apro3d.box_ops.numba_threads import start_numba_threads

start_numba_threads()  # before any parallel kernel runs: keeps torch's thread count


@numba.njit(parallel=True, cache=True, fastmath=False)
def cast_first_hits(origin, dirs, v0, e1, e2, starts, lo, hi, ground, max_range,
                    out_t, out_id, out_cos, crossing, first):
    n_beams, n_az = dirs.shape[0], dirs.shape[1]
    n_obj = lo.shape[0]
    ox, oy, oz = origin[0], origin[1], origin[2]
    ga, gb, gc = ground[0], ground[1], ground[2]
    gnx, gny, gnz = -ga, -gb, 1.0
    gn = np.sqrt(gnx * gnx + gny * gny + gnz * gnz)
    for b in numba.prange(n_beams):
        for a in range(n_az):
            dx, dy, dz = dirs[b, a, 0], dirs[b, a, 1], dirs[b, a, 2]
            best = max_range
            best_id = -2
            best_cos = 0.0
            # ground: oz + t dz = ga (ox + t dx) + gb (oy + t dy) + gc
            den = dz - ga * dx - gb * dy
            if den < -1e-12:
                t = (ga * ox + gb * oy + gc - oz) / den
                if 0.0 < t < best:
                    best = t
                    best_id = -1
                    best_cos = abs(gnx * dx + gny * dy + gnz * dz) / gn
            ix = 1.0 / dx if abs(dx) > 1e-12 else 1e12
            iy = 1.0 / dy if abs(dy) > 1e-12 else 1e12
            iz = 1.0 / dz if abs(dz) > 1e-12 else 1e12
            for o in range(n_obj):
                t1 = (lo[o, 0] - ox) * ix
                t2 = (hi[o, 0] - ox) * ix
                tmin, tmax = min(t1, t2), max(t1, t2)
                t1 = (lo[o, 1] - oy) * iy
                t2 = (hi[o, 1] - oy) * iy
                tmin, tmax = max(tmin, min(t1, t2)), min(tmax, max(t1, t2))
                t1 = (lo[o, 2] - oz) * iz
                t2 = (hi[o, 2] - oz) * iz
                tmin, tmax = max(tmin, min(t1, t2)), min(tmax, max(t1, t2))
                if tmax < max(tmin, 0.0) or tmin > max_range:
                    continue
                obj_t = max_range
                obj_cos = 0.0
                for k in range(starts[o], starts[o + 1]):
                    ax, ay, az = e1[k, 0], e1[k, 1], e1[k, 2]
                    bx, by, bz = e2[k, 0], e2[k, 1], e2[k, 2]
                    px, py, pz = dy * bz - dz * by, dz * bx - dx * bz, dx * by - dy * bx
                    det = ax * px + ay * py + az * pz
                    if abs(det) < 1e-12:
                        continue
                    inv = 1.0 / det
                    sx, sy, sz = ox - v0[k, 0], oy - v0[k, 1], oz - v0[k, 2]
                    u = (sx * px + sy * py + sz * pz) * inv
                    if u < 0.0 or u > 1.0:
                        continue
                    qx, qy, qz = sy * az - sz * ay, sz * ax - sx * az, sx * ay - sy * ax
                    v = (dx * qx + dy * qy + dz * qz) * inv
                    if v < 0.0 or u + v > 1.0:
                        continue
                    t = (bx * qx + by * qy + bz * qz) * inv
                    if 1e-9 < t < obj_t:
                        obj_t = t
                        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
                        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
                        obj_cos = abs(nx * dx + ny * dy + nz * dz) / nn
                if obj_t < max_range:
                    crossing[b, o] += 1
                    if obj_t < best:
                        best = obj_t
                        best_id = o
                        best_cos = obj_cos
            if best_id == -2:
                out_t[b, a] = np.inf
            else:
                out_t[b, a] = best
            out_id[b, a] = best_id
            out_cos[b, a] = best_cos
            if best_id >= 0:
                first[b, best_id] += 1
