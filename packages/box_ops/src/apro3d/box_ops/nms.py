"""Greedy non-maximum suppression of rotated boxes in bird's-eye view.

Semantics (as OpenPCDet's ``nms_gpu``): candidates are visited in descending score; a candidate is
kept unless an already kept box overlaps it with BEV IoU strictly greater than ``iou_threshold``.
Ties in score are broken by the lower index first (a stable sort), so the result is deterministic.
The IoU is the exact one of :func:`apro3d.box_ops.iou_bev` (float64 internally).

numpy in → numpy int64 out; torch in → torch int64 out on the same device. On the CPU the kernel
never builds the N x N overlap matrix (a grid of kept boxes plus a cheap area bound prune the
pairs); on CUDA an OpenPCDet-style overlap bitmask is built and reduced on the device.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._arrays import check_array, check_boxes, check_same_kind, describe, is_cuda, is_torch


def _check_size(value: Any, name: str) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name}: expected None or a non-negative int, got {value!r}")


def _check_threshold(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a float in [0, 1], got {value!r}")
    value = float(value)
    if not 0.0 <= value <= 1.0:  # also rejects NaN
        raise ValueError(f"{name}: expected a float in [0, 1], got {value!r}")
    return value


def _descending_order(scores: Any) -> Any:
    """Indices by descending score, equal scores by ascending index."""
    if is_torch(scores):
        import torch

        return torch.sort(scores, descending=True, stable=True).indices
    # A stable ascending sort of the negated scores keeps equal scores in index order.
    return np.argsort(-scores, kind="stable")


def _nms_sorted(sorted_boxes: Any, iou_threshold: float, max_keep: int) -> Any:
    """Kept positions (int64) into ``sorted_boxes``, which are in descending score order."""
    n = sorted_boxes.shape[0]
    if is_cuda(sorted_boxes):
        import torch

        from . import _iou_cuda
        from .cuda_launch import launch_torch

        if n == 0 or max_keep == 0:
            return torch.zeros((0,), dtype=torch.int64, device=sorted_boxes.device)
        words = _iou_cuda.nms_mask_words(n)
        dev = sorted_boxes.device
        mask = torch.empty((n, words), dtype=torch.uint64, device=dev)
        removed = torch.zeros((words,), dtype=torch.uint64, device=dev)
        keep = torch.empty((min(n, max_keep),), dtype=torch.int64, device=dev)
        count = torch.zeros((1,), dtype=torch.int64, device=dev)
        launch_torch(_iou_cuda.nms_mask, sorted_boxes, iou_threshold, mask)
        launch_torch(_iou_cuda.nms_reduce, mask, max_keep, removed, keep, count)
        return keep[: int(count.item())]
    from . import _iou_cpu

    np_boxes = sorted_boxes.detach().numpy() if is_torch(sorted_boxes) else sorted_boxes
    # float64 (exact widening of float32): the kernel computes in float64 anyway, and one
    # compiled signature keeps the first call cheap.
    keep = _iou_cpu.nms_sorted(np.ascontiguousarray(np_boxes, dtype=np.float64), iou_threshold, max_keep)
    if is_torch(sorted_boxes):
        import torch

        return torch.from_numpy(keep)
    return keep


def nms_bev(
    boxes: Any,
    scores: Any,
    iou_threshold: float,
    pre_max_size: int | None = None,
    post_max_size: int | None = None,
) -> Any:
    """Greedy BEV NMS.

    boxes: (N, >=7) float ``[x, y, z, dx, dy, dz, heading, ...]``; scores: (N,) float, same kind and
    device; iou_threshold in [0, 1] (suppress when IoU > threshold); pre_max_size: only the
    ``pre_max_size`` best-scored boxes are candidates; post_max_size: stop after this many kept.
    Returns (K,) int64 indices into ``boxes``, in descending score order.
    """
    check_boxes(boxes, "boxes")
    check_array(scores, "scores", (boxes.shape[0],))
    check_same_kind(boxes=boxes, scores=scores)
    thr = _check_threshold(iou_threshold, "iou_threshold")
    _check_size(pre_max_size, "pre_max_size")
    _check_size(post_max_size, "post_max_size")
    order = _descending_order(scores)
    if pre_max_size is not None:
        order = order[:pre_max_size]
    max_keep = order.shape[0] if post_max_size is None else min(int(post_max_size), order.shape[0])
    kept = _nms_sorted(boxes[order], thr, max_keep)
    return order[kept]


def multiclass_nms(
    boxes: Any,
    scores: Any,
    labels: Any,
    iou_threshold: float | Sequence[float],
    pre_max_size: int | None = None,
    post_max_size: int | None = None,
    score_threshold: float | None = None,
) -> Any:
    """Per-class greedy BEV NMS (OpenPCDet's ``multi_classes_nms``): boxes of different classes never
    suppress each other.

    boxes: (N, >=7) float; scores: (N,) float; labels: (N,) integer, 0-based class ids; all the
    same kind and device.
    iou_threshold: one float in [0, 1] for every class, or a sequence indexed by label (then every
    label must be < its length).
    score_threshold: if given, only boxes with ``score >= score_threshold`` are candidates.
    pre_max_size / post_max_size: applied per class, as in :func:`nms_bev`.

    Returns (K,) int64 indices into ``boxes`` of the kept boxes of all classes, in descending score
    order (ties by lower index first).
    """
    check_boxes(boxes, "boxes")
    n = boxes.shape[0]
    check_array(scores, "scores", (n,))
    check_array(labels, "labels", (n,), floating=False)
    check_same_kind(boxes=boxes, scores=scores, labels=labels)
    torch_in = is_torch(labels)
    if torch_in:
        import torch

        integer = labels.dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)
    else:
        integer = np.issubdtype(labels.dtype, np.integer)
    if not integer:
        raise ValueError(f"labels: expected an integer dtype, got {describe(labels)}")
    labels_np = labels.detach().cpu().numpy() if torch_in else np.asarray(labels)
    if n and labels_np.min() < 0:
        raise ValueError(f"labels: expected non-negative class ids, got {int(labels_np.min())}")
    if isinstance(iou_threshold, (bool, int, float, np.integer, np.floating)):
        per_class = None
        thr_all = _check_threshold(iou_threshold, "iou_threshold")
    else:
        try:
            per_class = [
                _check_threshold(t, f"iou_threshold[{k}]") for k, t in enumerate(iou_threshold)
            ]
        except TypeError:
            raise ValueError(
                f"iou_threshold: expected a float or a sequence of floats, got {iou_threshold!r}"
            ) from None
        if n and labels_np.max() >= len(per_class):
            raise ValueError(f"labels: expected class ids < {len(per_class)} (the length of iou_threshold), "
                             f"got {int(labels_np.max())}")
    if score_threshold is not None:
        score_threshold = float(_check_score_threshold(score_threshold))
    _check_size(pre_max_size, "pre_max_size")
    _check_size(post_max_size, "post_max_size")

    candidate = np.ones(n, dtype=bool)
    if score_threshold is not None:
        candidate = (scores.detach().cpu().numpy() if torch_in else scores) >= score_threshold
    pieces = []
    for cls in np.unique(labels_np):
        idx = np.nonzero((labels_np == cls) & candidate)[0]
        if idx.size == 0:
            continue
        thr = thr_all if per_class is None else per_class[int(cls)]
        if torch_in:
            idx_t = torch.from_numpy(idx).to(boxes.device)
            kept = nms_bev(boxes[idx_t], scores[idx_t], thr, pre_max_size, post_max_size)
            pieces.append(idx_t[kept])
        else:
            kept = nms_bev(boxes[idx], scores[idx], thr, pre_max_size, post_max_size)
            pieces.append(idx[kept])
    if torch_in:
        if not pieces:
            return torch.zeros((0,), dtype=torch.int64, device=boxes.device)
        keep = torch.cat(pieces)
        # Stable sort on position-ordered indices: equal scores stay in ascending index order.
        keep = torch.sort(keep).values
        return keep[torch.sort(scores[keep], descending=True, stable=True).indices]
    if not pieces:
        return np.zeros((0,), dtype=np.int64)
    keep = np.sort(np.concatenate(pieces))
    return keep[np.argsort(-scores[keep], kind="stable")].astype(np.int64, copy=False)


def _check_score_threshold(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"score_threshold: expected None or a finite float, got {value!r}")
    if not np.isfinite(float(value)):
        raise ValueError(f"score_threshold: expected None or a finite float, got {value!r}")
    return float(value)


# ------------------------------------------------------------------------------------------------
# detections from scored boxes: the one post-processing of every stage
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PostProcessConfig:
    """How scored boxes become detections (``select_detections``). Defaults: the official APRO3D-Net
    ``swh_kitti.yaml`` POST_PROCESSING."""

    score_threshold: float = 0.1
    nms_iou: float = 0.1
    max_before_nms: int = 4096
    max_detections: int = 500

    def __post_init__(self) -> None:
        if not 0.0 <= self.score_threshold <= 1.0:
            raise ValueError(f"score_threshold: expected a value in [0, 1], got {self.score_threshold}")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ValueError(f"nms_iou: expected a value in (0, 1], got {self.nms_iou}")
        if self.max_before_nms < 1 or self.max_detections < 1:
            raise ValueError(
                f"max_before_nms, max_detections: expected >= 1, got "
                f"{self.max_before_nms}, {self.max_detections}"
            )


def select_detections(boxes: Any, scores: Any, labels: Any, valid: Any = None,
                      config: PostProcessConfig | None = None) -> list:
    """One ``structures.Detections`` per frame from torch tensors ``boxes`` (B, N, 7+), ``scores``
    (B, N), ``labels`` (B, N) and optionally ``valid`` (B, N) bool: the (valid) boxes scoring at least
    ``score_threshold``, the top ``max_before_nms`` by score, class-agnostic ``nms_bev`` at ``nms_iou``,
    at most ``max_detections`` kept, by decreasing score (ties: lower index first)."""
    from .structures import Detections

    cfg = config or PostProcessConfig()
    result = []
    for b in range(boxes.shape[0]):
        keep = scores[b] >= cfg.score_threshold
        if valid is not None:
            keep = valid[b] & keep
        bx, sc, lb = boxes[b][keep], scores[b][keep], labels[b][keep]
        if bx.shape[0]:
            kept = nms_bev(bx.detach(), sc.detach(), cfg.nms_iou, pre_max_size=cfg.max_before_nms,
                           post_max_size=cfg.max_detections)
            bx, sc, lb = bx[kept], sc[kept], lb[kept]
        result.append(Detections(boxes=bx, scores=sc, labels=lb))
    return result
