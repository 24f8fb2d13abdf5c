"""Anchor target assignment by BEV IoU with per-class thresholds (OpenPCDet's ``AxisAlignedTargetAssigner``
rules, with the exact rotated BEV IoU of ``apro3d.box_ops.iou_bev``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from apro3d.box_ops.structures import GroundTruth

from .anchor_generator import AnchorClassConfig

__all__ = ["AnchorTargets", "AnchorTargetAssigner"]


@dataclass(frozen=True)
class AnchorTargets:
    """Targets of ``A`` flat anchors in ``B`` frames.

    ``positive`` / ``negative``: (B, A) bool (neither: ignored); ``labels``: (B, A) int64 0-based class
    of the matched box (meaningful where positive); ``gt_index``: (B, A) int64 index of the matched
    ground-truth slot (meaningful where positive); ``box_targets``: (B, A, code_size) residuals
    (zero where not positive).
    """

    positive: Tensor
    negative: Tensor
    labels: Tensor
    gt_index: Tensor
    box_targets: Tensor


class AnchorTargetAssigner:
    """For each class separately, match that class's anchors to that class's ground-truth boxes.

    Rules (OpenPCDet's, kept exactly because trained checkpoints depend on them):
    an anchor whose best IoU is >= ``matched_threshold`` is positive for its best box; every box's
    best anchors (all anchors tying its maximum IoU, if that maximum is > 0) are positive as well,
    labelled with *their own* best box; anchors whose best IoU is < ``unmatched_threshold`` and that
    are not positive are negative; the rest are ignored. With no box of a class in a frame, all that
    class's anchors are negative.

    OpenPCDet computes the IoU on boxes rotated to the nearest axis ("nearest BEV"); here the exact
    rotated BEV IoU is used, so rotated boxes get slightly different (more accurate) matches.
    """

    def __init__(self, classes: tuple[AnchorClassConfig, ...], box_coder) -> None:
        self.classes = tuple(classes)
        self.box_coder = box_coder

    def assign(self, anchors: Tensor, anchor_class: Tensor, gt: GroundTruth) -> AnchorTargets:
        """``anchors``: (A, 7) float; ``anchor_class``: (A,) int64 0-based; ``gt``: boxes (B, M, >=7)."""
        from apro3d.box_ops import iou_bev

        if anchors.ndim != 2 or anchors.shape[1] < 7:
            raise ValueError(f"anchors: expected shape (A, >=7), got {tuple(anchors.shape)}")
        if tuple(anchor_class.shape) != (anchors.shape[0],):
            raise ValueError(f"anchor_class: expected shape ({anchors.shape[0]},), got {tuple(anchor_class.shape)}")
        num_classes = len(self.classes)
        bad = gt.valid & ((gt.labels < 0) | (gt.labels >= num_classes))
        if bool(bad.any()):
            raise ValueError(f"gt.labels: expected 0-based class ids in [0, {num_classes}) for valid boxes, "
                             f"got {sorted(set(gt.labels[bad].tolist()))}")
        if gt.boxes.shape[-1] != self.box_coder.box_size:
            raise ValueError(f"gt.boxes: expected {self.box_coder.box_size} columns (the head's box size), "
                             f"got {gt.boxes.shape[-1]}")
        b = gt.boxes.shape[0]
        a = anchors.shape[0]
        dev = anchors.device
        positive = torch.zeros(b, a, dtype=torch.bool, device=dev)
        negative = torch.zeros(b, a, dtype=torch.bool, device=dev)
        labels = torch.zeros(b, a, dtype=torch.int64, device=dev)
        gt_index = torch.zeros(b, a, dtype=torch.int64, device=dev)
        box_targets = anchors.new_zeros(b, a, self.box_coder.code_size)
        for frame in range(b):
            for c, cfg in enumerate(self.classes):
                anchor_ids = torch.nonzero(anchor_class == c).squeeze(1)
                gt_ids = torch.nonzero(gt.valid[frame] & (gt.labels[frame] == c)).squeeze(1)
                if anchor_ids.numel() == 0:
                    continue
                if gt_ids.numel() == 0:
                    negative[frame, anchor_ids] = True
                    continue
                pos, neg, match = _match(iou_bev(anchors[anchor_ids, :7], gt.boxes[frame, gt_ids, :7]),
                                         cfg.matched_threshold, cfg.unmatched_threshold)
                pos_ids = anchor_ids[pos]
                positive[frame, pos_ids] = True
                negative[frame, anchor_ids[neg]] = True
                labels[frame, pos_ids] = c
                matched = gt_ids[match[pos]]
                gt_index[frame, pos_ids] = matched
                if pos_ids.numel():
                    box_targets[frame, pos_ids] = self.box_coder.encode(
                        gt.boxes[frame, matched].to(anchors.dtype), anchors[pos_ids])
        return AnchorTargets(positive=positive, negative=negative, labels=labels, gt_index=gt_index,
                             box_targets=box_targets)


def _match(iou: Tensor, matched_threshold: float, unmatched_threshold: float) -> tuple[Tensor, Tensor, Tensor]:
    """``iou`` (A, M), M >= 1 -> (positive (A,), negative (A,), best box per anchor (A,))."""
    best_iou, best_box = iou.max(dim=1)
    box_best = iou.max(dim=0).values  # (M,)
    # a box that overlaps no anchor at all forces nothing (OpenPCDet sets its maximum to -1)
    box_best = torch.where(box_best > 0, box_best, torch.full_like(box_best, -1.0))
    forced = (iou == box_best.unsqueeze(0)).any(dim=1)
    positive = (best_iou >= matched_threshold) | forced
    negative = (best_iou < unmatched_threshold) & ~positive
    return positive, negative, best_box
