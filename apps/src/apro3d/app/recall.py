"""Recall of a detector's boxes against the ground truth at 3D IoU thresholds (OpenPCDet's
``recall_roi_*`` / ``recall_rcnn_*``): the fraction of ground-truth boxes that some box of the frame
overlaps with 3D IoU >= t, class-agnostic (a box of any class may recall a box of any class).

For a two-stage model two sets are scored from one forward pass in eval mode: the **proposals**
(the RPN's boxes handed to the refiner, ``RPNOutput.proposals``) and the **final** detections (the
refined boxes after the post-processing, as ``predict`` returns them). The proposals' recall bounds
what any refiner can do with them; a small refinement gain at a recall already saturated at 0.7 is
the paper's own explanation for PointRCNN. A one-stage model has its final detections only.
Recall is given overall and per class of the ground truth.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from apro3d.box_ops.iou import iou_3d
from apro3d.box_ops.structures import eval_mode

__all__ = ["RECALL_THRESHOLDS", "recalled", "recall_split"]

#: OpenPCDet's recall thresholds (``RECALL_THRESH_LIST``)
RECALL_THRESHOLDS = (0.3, 0.5, 0.7)


def recalled(gt: np.ndarray, boxes: np.ndarray, thresholds: Sequence[float] = RECALL_THRESHOLDS) -> np.ndarray:
    """(M, T) bool: ground-truth box ``m`` has a box with 3D IoU >= ``thresholds[t]``.
    gt (M, >=7), boxes (K, >=7) LiDAR boxes of one frame."""
    gt, boxes = np.asarray(gt, np.float64), np.asarray(boxes, np.float64)
    for name, a in (("gt", gt), ("boxes", boxes)):
        if a.ndim != 2 or a.shape[1] < 7:
            raise ValueError(f"{name}: expected a (n, >=7) array of boxes, got shape {a.shape}")
    th = np.asarray(thresholds, np.float64)
    if th.ndim != 1 or not np.all((th > 0) & (th <= 1)):
        raise ValueError(f"thresholds: expected IoU thresholds in (0, 1], got {list(thresholds)}")
    if len(gt) == 0 or len(boxes) == 0:
        return np.zeros((len(gt), len(th)), dtype=bool)
    best = np.asarray(iou_3d(gt[:, :7], boxes[:, :7])).max(axis=1)
    return best[:, None] >= th[None, :]


def _rates(hits: list[np.ndarray], classes: list[np.ndarray], names: Sequence[str],
           thresholds: Sequence[float]) -> dict[str, Any]:
    h = np.concatenate(hits) if hits else np.zeros((0, len(thresholds)), bool)
    c = np.concatenate(classes) if classes else np.zeros(0, np.int64)

    def rate(mask: np.ndarray) -> dict[str, float | None]:
        n = int(mask.sum())
        return {f"{t:g}": (float(h[mask, i].mean()) if n else None) for i, t in enumerate(thresholds)}

    return {"all": rate(np.ones(len(c), bool)),
            "per_class": {n: rate(c == k) for k, n in enumerate(names)}}


@torch.no_grad()
def recall_split(detector, split: str, thresholds: Sequence[float] = RECALL_THRESHOLDS, *,
                 batch_size: int = 2) -> dict[str, Any]:
    """Recall of ``detector`` (an ``apro3d.app.detector.Detector``) on ``split``: ``{"thresholds",
    "gt": {class: count}, "final": {"all": {t: r}, "per_class": {...}}, "proposals": ... | None}``
    with rates in [0, 1] (None for a class without ground truth)."""
    from apro3d.datasets3d.batching import collate_frames
    from apro3d.roi_refiners.postprocess import select_detections

    from .experiment import open_split

    cfg = detector.config
    model = detector.model
    two_stage = hasattr(model, "rpn") and hasattr(model, "refiner")
    dataset = open_split(cfg.data, split, cfg.model.rpn.point_cloud_range, box_columns=cfg.model.rpn.box_size)
    device = next(model.parameters()).device
    names = list(detector.class_names)
    hits: dict[str, list[np.ndarray]] = {"final": [], "proposals": []}
    classes: list[np.ndarray] = []
    with eval_mode(model):
        for start in range(0, len(dataset), batch_size):
            frames = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
            batch = collate_frames(frames).to(device)
            points = batch.points_with_batch_index()
            if two_stage:
                out = model(points, batch.batch_size)
                final = select_detections(out.refined, model.post_processing)
                props = out.rpn.proposals
                proposals = [props.boxes[b][props.valid[b]] for b in range(batch.batch_size)]
            else:
                final, proposals = model.predict(points, batch.batch_size), None
            for b in range(batch.batch_size):
                gt = batch.boxes[b][batch.valid[b]].cpu().numpy()
                classes.append(batch.labels[b][batch.valid[b]].cpu().numpy())
                hits["final"].append(recalled(gt, final[b].boxes.cpu().numpy(), thresholds))
                if proposals is not None:
                    hits["proposals"].append(recalled(gt, proposals[b].cpu().numpy(), thresholds))
    counts = np.bincount(np.concatenate(classes) if classes else np.zeros(0, np.int64), minlength=len(names))
    return {"thresholds": [float(t) for t in thresholds], "gt": {n: int(counts[k]) for k, n in enumerate(names)},
            "final": _rates(hits["final"], classes, names, thresholds),
            "proposals": _rates(hits["proposals"], classes, names, thresholds) if two_stage else None}
