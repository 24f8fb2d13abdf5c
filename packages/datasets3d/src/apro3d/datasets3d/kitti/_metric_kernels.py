"""numba kernels of the KITTI metric (imported on first use by :mod:`.metric`).

Layout shared by all kernels: the objects of all frames are concatenated, frame ``f`` owning rows
``off[f]:off[f + 1]``; the overlaps of frame ``f`` are a dense (detections x GT) block stored
row-major at ``blk[f]``, so detection ``j`` and GT ``i`` of that frame sit at
``blk[f] + j * n_gt + i``. Camera boxes are ``x, y, z, l, h, w, ry`` with ``(x, y, z)`` the bottom
centre (camera y points down) and the ground plane spanned by camera x and z.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import prange

from apro3d.box_ops.numba_threads import start_numba_threads

start_numba_threads()  # before any parallel kernel runs: keeps torch's thread count

# No match yet in the first pass; a detection must score strictly above it to be taken.
_NO_DETECTION = -10000000.0


@numba.njit(cache=True)
def _ground_corners(box, out):
    """The 4 ground-plane corners of a camera box, counter-clockwise, into ``out`` (4, 2).

    The reference rotates the (length, width) rectangle by -ry in the (x, z) plane; a proper
    rotation keeps the local counter-clockwise order.
    """
    c = math.cos(box[6])
    s = math.sin(box[6])
    hl = 0.5 * abs(box[3])
    hw = 0.5 * abs(box[5])
    for k in range(4):
        u = -hl if (k == 0 or k == 3) else hl
        v = -hw if k < 2 else hw
        out[k, 0] = c * u + s * v + box[0]
        out[k, 1] = -s * u + c * v + box[2]


@numba.njit(cache=True)
def _convex_intersection_area(a, b, buf_in, buf_out):
    """Area of the intersection of two counter-clockwise quadrilaterals ``a`` and ``b`` (4, 2),
    by clipping ``a`` against each edge of ``b`` (Sutherland-Hodgman); buffers are (>= 8, 2)."""
    n = 4
    for k in range(4):
        buf_in[k, 0] = a[k, 0]
        buf_in[k, 1] = a[k, 1]
    src = buf_in
    dst = buf_out
    for e in range(4):
        ax = b[e, 0]
        ay = b[e, 1]
        ex = b[(e + 1) % 4, 0] - ax
        ey = b[(e + 1) % 4, 1] - ay
        m = 0
        for k in range(n):
            px = src[k, 0]
            py = src[k, 1]
            qx = src[(k + 1) % n, 0]
            qy = src[(k + 1) % n, 1]
            sp = ex * (py - ay) - ey * (px - ax)
            sq = ex * (qy - ay) - ey * (qx - ax)
            if sp >= 0.0:
                dst[m, 0] = px
                dst[m, 1] = py
                m += 1
                if sq < 0.0:
                    t = sp / (sp - sq)
                    dst[m, 0] = px + t * (qx - px)
                    dst[m, 1] = py + t * (qy - py)
                    m += 1
            elif sq >= 0.0:
                t = sp / (sp - sq)
                dst[m, 0] = px + t * (qx - px)
                dst[m, 1] = py + t * (qy - py)
                m += 1
        n = m
        if n < 3:
            return 0.0
        tmp = src
        src = dst
        dst = tmp
    area = 0.0
    for k in range(n):
        area += src[k, 0] * src[(k + 1) % n, 1] - src[(k + 1) % n, 0] * src[k, 1]
    return max(0.5 * area, 0.0)


@numba.njit(parallel=True, cache=True)
def frame_overlaps(gt_bbox, gt_box, gt_off, dt_bbox, dt_box, dt_off, blk, ov_bbox, ov_bev, ov_3d):
    """2D IoU, BEV IoU and 3D IoU of every (detection, GT) pair of every frame."""
    n_frames = gt_off.shape[0] - 1
    for f in prange(n_frames):
        g0 = gt_off[f]
        ng = gt_off[f + 1] - g0
        d0 = dt_off[f]
        nd = dt_off[f + 1] - d0
        if ng == 0 or nd == 0:
            continue
        ca = np.empty((4, 2))
        cb = np.empty((4, 2))
        buf1 = np.empty((16, 2))
        buf2 = np.empty((16, 2))
        gt_corners = np.empty((ng, 4, 2))
        gt_radius = np.empty(ng)
        for i in range(ng):
            _ground_corners(gt_box[g0 + i], cb)
            gt_corners[i] = cb
            gt_radius[i] = 0.5 * math.hypot(gt_box[g0 + i, 3], gt_box[g0 + i, 5])
        base = blk[f]
        for j in range(nd):
            db = dt_bbox[d0 + j]
            d_area2 = (db[2] - db[0]) * (db[3] - db[1])
            dbox = dt_box[d0 + j]
            _ground_corners(dbox, ca)
            d_radius = 0.5 * math.hypot(dbox[3], dbox[5])
            d_area = abs(dbox[3] * dbox[5])
            d_vol = abs(dbox[3] * dbox[4] * dbox[5])
            for i in range(ng):
                idx = base + j * ng + i
                # 2D: the reference's formula and operation order, so the values are bit-identical
                gb = gt_bbox[g0 + i]
                iw = min(db[2], gb[2]) - max(db[0], gb[0])
                if iw > 0:
                    ih = min(db[3], gb[3]) - max(db[1], gb[1])
                    if ih > 0:
                        ua = d_area2 + (gb[2] - gb[0]) * (gb[3] - gb[1]) - iw * ih
                        ov_bbox[idx] = iw * ih / ua
                gbox = gt_box[g0 + i]
                dx = dbox[0] - gbox[0]
                dz = dbox[2] - gbox[2]
                reach = d_radius + gt_radius[i]
                if dx * dx + dz * dz >= reach * reach:
                    continue
                inter = _convex_intersection_area(ca, gt_corners[i], buf1, buf2)
                if inter <= 0.0:
                    continue
                ov_bev[idx] = inter / (d_area + abs(gbox[3] * gbox[5]) - inter)
                ih3 = min(dbox[1], gbox[1]) - max(dbox[1] - dbox[4], gbox[1] - gbox[4])
                if ih3 > 0:
                    inc = ih3 * inter
                    ov_3d[idx] = inc / (d_vol + abs(gbox[3] * gbox[4] * gbox[5]) - inc)


@numba.njit(cache=True)
def thresholds_from_scores(scores_desc, num_gt, n_sample_pts):
    """Keep the score at each recall step of 1 / (n_sample_pts - 1): a score is kept when its
    recall interval reaches the next step (the last score is always kept). Same float64 operations
    as the reference, so the chosen thresholds are identical."""
    n = scores_desc.shape[0]
    out = np.empty(n)
    m = 0
    current_recall = 0.0
    for i in range(n):
        l_recall = (i + 1) / num_gt
        if i < n - 1:
            r_recall = (i + 2) / num_gt
        else:
            r_recall = l_recall
        if ((r_recall - current_recall) < (current_recall - l_recall)) and (i < n - 1):
            continue
        out[m] = scores_desc[i]
        m += 1
        current_recall += 1 / (n_sample_pts - 1.0)
    return out[:m]


@numba.njit(cache=True)
def _first_pass(ov, blk, gt_off, dt_off, gi, gi_off, di, di_off, ign_gt, ign_dt, scores, min_overlap):
    """Scores of the true positives when each GT (in order) takes the highest-scoring unassigned
    detection that overlaps it by more than ``min_overlap``."""
    n_frames = gt_off.shape[0] - 1
    tp_scores = np.empty(gi.shape[0])
    n_tp = 0
    for f in range(n_frames):
        ng = gt_off[f + 1] - gt_off[f]
        a0 = gi_off[f]
        na = gi_off[f + 1] - a0
        b0 = di_off[f]
        nb = di_off[f + 1] - b0
        assigned = np.zeros(nb, dtype=np.bool_)
        for a in range(na):
            i = gi[a0 + a]
            best = -1
            best_score = _NO_DETECTION
            for b in range(nb):
                if assigned[b]:
                    continue
                j = di[b0 + b]
                s = scores[dt_off[f] + j]
                if ov[blk[f] + j * ng + i] > min_overlap and s > best_score:
                    best = b
                    best_score = s
            if best < 0:
                continue
            assigned[best] = True
            if ign_gt[gt_off[f] + i] == 1 or ign_dt[dt_off[f] + di[b0 + best]] == 1:
                continue
            tp_scores[n_tp] = best_score
            n_tp += 1
    return tp_scores[:n_tp]


@numba.njit(cache=True)
def _second_pass(ov, blk, gt_off, dt_off, gi, gi_off, di, di_off, ign_gt, ign_dt, scores, gt_alpha,
                 dt_alpha, dt_bbox, dc_boxes, dc_off, use_dontcare, with_aos, min_overlap, thresholds,
                 stats):
    """At each score threshold, each GT (in order) takes the unassigned detection above the
    threshold with the largest overlap (more than ``min_overlap``; a counted detection is preferred
    to an ignored one); add ``tp, fp, fn, orientation similarity`` of every frame to ``stats[t]``."""
    n_frames = gt_off.shape[0] - 1
    n_t = thresholds.shape[0]
    frame_stats = np.zeros((n_t, 4))
    for f in range(n_frames):
        ng = gt_off[f + 1] - gt_off[f]
        g0 = gt_off[f]
        d0 = dt_off[f]
        a0 = gi_off[f]
        na = gi_off[f + 1] - a0
        b0 = di_off[f]
        nb = di_off[f + 1] - b0
        if na == 0 and nb == 0:
            continue
        assigned = np.zeros(nb, dtype=np.bool_)
        # Candidates of each GT (overlap above the minimum), in detection order: most pairs of a
        # frame do not overlap at all, and the threshold loop below only needs these.
        cand_off = np.zeros(na + 1, dtype=np.int64)
        cand = np.empty(na * nb, dtype=np.int64)
        m = 0
        for a in range(na):
            i = gi[a0 + a]
            for b in range(nb):
                if ov[blk[f] + di[b0 + b] * ng + i] > min_overlap:
                    cand[m] = b
                    m += 1
            cand_off[a + 1] = m
        prev_above = -1
        for t in range(n_t):
            thresh = thresholds[t]
            above = 0
            for b in range(nb):
                if scores[d0 + di[b0 + b]] >= thresh:
                    above += 1
            # thresholds decrease, so the detections above them form growing nested sets: the same
            # count means the same set and the same statistics
            if above == prev_above:
                for q in range(4):
                    frame_stats[t, q] = frame_stats[t - 1, q]
                continue
            prev_above = above
            assigned[:] = False
            tp = 0
            fn = 0
            similarity = 0.0
            for a in range(na):
                i = gi[a0 + a]
                det = -1
                max_overlap = 0.0
                took_ignored = False
                for c in range(cand_off[a], cand_off[a + 1]):
                    b = cand[c]
                    if assigned[b]:
                        continue
                    j = di[b0 + b]
                    if scores[d0 + j] < thresh:
                        continue
                    o = ov[blk[f] + j * ng + i]
                    flag = ign_dt[d0 + j]
                    if flag == 0 and (o > max_overlap or took_ignored):
                        max_overlap = o
                        det = b
                        took_ignored = False
                    elif det < 0 and flag == 1:
                        det = b
                        took_ignored = True
                if det < 0:
                    if ign_gt[g0 + i] == 0:
                        fn += 1
                    continue
                assigned[det] = True
                j = di[b0 + det]
                if ign_gt[g0 + i] == 1 or ign_dt[d0 + j] == 1:
                    continue
                tp += 1
                if with_aos:
                    similarity += (1.0 + math.cos(gt_alpha[g0 + i] - dt_alpha[d0 + j])) / 2.0
            fp = 0
            for b in range(nb):
                j = di[b0 + b]
                if not assigned[b] and ign_dt[d0 + j] == 0 and scores[d0 + j] >= thresh:
                    fp += 1
            if use_dontcare:
                for k in range(dc_off[f], dc_off[f + 1]):
                    dc = dc_boxes[k]
                    for b in range(nb):
                        j = di[b0 + b]
                        if assigned[b] or ign_dt[d0 + j] != 0 or scores[d0 + j] < thresh:
                            continue
                        db = dt_bbox[d0 + j]
                        iw = min(db[2], dc[2]) - max(db[0], dc[0])
                        if iw > 0:
                            ih = min(db[3], dc[3]) - max(db[1], dc[1])
                            if ih > 0:
                                # DontCare coverage: intersection over the detection's own area
                                if iw * ih / ((db[2] - db[0]) * (db[3] - db[1])) > min_overlap:
                                    assigned[b] = True
                                    fp -= 1
            frame_stats[t, 0] = tp
            frame_stats[t, 1] = fp
            frame_stats[t, 2] = fn
            frame_stats[t, 3] = similarity
        for t in range(n_t):
            for q in range(4):
                stats[t, q] += frame_stats[t, q]


@numba.njit(parallel=True, cache=True)
def all_curves(ovs, blk, gt_off, dt_off, pair_gi, pair_gi_off, pair_di, pair_di_off, pair_gi_base,
               pair_di_base, ign_gt, ign_dt, num_valid, scores, gt_alpha, dt_alpha, dt_bbox, dc_boxes,
               dc_off, curve_pair, curve_metric, curve_min_overlap, curve_aos, n_sample_pts, stats,
               n_thresholds):
    """Every precision curve at once, one curve per thread task (each curve runs its frames in
    order, as the reference does): one parallel launch per evaluation, however many curves.

    A "pair" is a (class, difficulty) with its ignore flags ``ign_gt[p]``, ``ign_dt[p]`` and the
    frame-local indices of its non-excluded GT / detections (``pair_gi[pair_gi_base[p]:]`` with
    per-frame offsets ``pair_gi_off[p]``, likewise for detections). A curve is a pair with a
    metric (0 bbox, 1 bev, 2 3d: the row of ``ovs``) and a minimum overlap; it writes its summed
    ``tp, fp, fn, similarity`` per threshold to ``stats[c, :n_thresholds[c]]``.
    """
    for c in prange(curve_pair.shape[0]):
        p = curve_pair[c]
        metric = curve_metric[c]
        ov = ovs[metric]
        gi = pair_gi[pair_gi_base[p]:pair_gi_base[p + 1]]
        di = pair_di[pair_di_base[p]:pair_di_base[p + 1]]
        gi_off = pair_gi_off[p]
        di_off = pair_di_off[p]
        tp_scores = _first_pass(ov, blk, gt_off, dt_off, gi, gi_off, di, di_off, ign_gt[p], ign_dt[p],
                                scores, curve_min_overlap[c])
        if tp_scores.shape[0] == 0 or num_valid[p] == 0:
            n_thresholds[c] = 0
            continue
        desc = np.sort(tp_scores)[::-1].copy()
        thresholds = thresholds_from_scores(desc, num_valid[p], n_sample_pts)
        n_t = min(thresholds.shape[0], stats.shape[1])
        n_thresholds[c] = thresholds.shape[0]
        _second_pass(ov, blk, gt_off, dt_off, gi, gi_off, di, di_off, ign_gt[p], ign_dt[p], scores,
                     gt_alpha, dt_alpha, dt_bbox, dc_boxes, dc_off, metric == 0, curve_aos[c],
                     curve_min_overlap[c], thresholds[:n_t], stats[c])
