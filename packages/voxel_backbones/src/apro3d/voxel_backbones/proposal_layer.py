"""Dense predictions -> a fixed number of class-agnostic proposals per frame (top-k, then BEV NMS)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from apro3d.box_ops.structures import Proposals

__all__ = ["NMSConfig", "ProposalConfig", "ProposalLayer"]


@dataclass(frozen=True)
class NMSConfig:
    """Keep the ``pre_max_size`` best boxes, suppress at BEV IoU > ``iou_threshold``, keep ``post_max_size``."""

    pre_max_size: int
    post_max_size: int
    iou_threshold: float

    def __post_init__(self) -> None:
        for name in ("pre_max_size", "post_max_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        if not (0.0 <= float(self.iou_threshold) <= 1.0):
            raise ValueError(f"iou_threshold: expected a number in [0, 1], got {self.iou_threshold!r}")


@dataclass(frozen=True)
class ProposalConfig:
    """NMS settings while training (feeding the refiner's target sampling) and at test time."""

    train: NMSConfig = field(default_factory=lambda: NMSConfig(9000, 512, 0.8))
    test: NMSConfig = field(default_factory=lambda: NMSConfig(1024, 100, 0.7))


class ProposalLayer(nn.Module):
    """Per frame: score = best class probability, label = that class; NMS over all classes together.

    Output is padded to ``post_max_size`` slots (``valid`` marks the filled ones); it carries no
    gradient (proposals are a selection, as in OpenPCDet's ``proposal_layer``).
    """

    def __init__(self, config: ProposalConfig) -> None:
        super().__init__()
        self.config = config

    @torch.no_grad()
    def forward(self, boxes: Tensor, cls_logits: Tensor) -> Proposals:
        """``boxes`` (B, N, 7+), ``cls_logits`` (B, N, C)."""
        from apro3d.box_ops import nms_bev

        nms = self.config.train if self.training else self.config.test
        b, _, d = boxes.shape
        k = nms.post_max_size
        out_boxes = boxes.new_zeros(b, k, d)
        out_scores = boxes.new_zeros(b, k)
        out_labels = torch.zeros(b, k, dtype=torch.int64, device=boxes.device)
        valid = torch.zeros(b, k, dtype=torch.bool, device=boxes.device)
        scores_all, labels_all = torch.sigmoid(cls_logits).max(dim=-1)
        for i in range(b):
            keep = nms_bev(boxes[i].detach(), scores_all[i], nms.iou_threshold,
                           pre_max_size=nms.pre_max_size, post_max_size=k)
            n = keep.shape[0]
            out_boxes[i, :n] = boxes[i, keep]
            out_scores[i, :n] = scores_all[i, keep]
            out_labels[i, :n] = labels_all[i, keep]
            valid[i, :n] = True
        return Proposals(boxes=out_boxes, scores=out_scores, labels=out_labels, valid=valid)
