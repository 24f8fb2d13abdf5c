"""Single-stage SECOND detections: score threshold, then class-agnostic BEV NMS (OpenPCDet's settings)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from apro3d.box_ops.structures import Detections

from .proposal_layer import NMSConfig

__all__ = ["PostProcessConfig", "DetectionPostProcessor"]


@dataclass(frozen=True)
class PostProcessConfig:
    """``score_threshold`` on the best class probability; NMS (SECOND uses IoU 0.01 at 4096 -> 500; the
    APRO3D-Net configs 0.1)."""

    score_threshold: float = 0.1
    nms: NMSConfig = field(default_factory=lambda: NMSConfig(4096, 500, 0.01))

    def __post_init__(self) -> None:
        if not (0.0 <= float(self.score_threshold) < 1.0):
            raise ValueError(f"score_threshold: expected a number in [0, 1), got {self.score_threshold!r}")


class DetectionPostProcessor:
    """``boxes`` (B, N, 7+) and ``cls_logits`` (B, N, C) -> one ``Detections`` per frame, best first."""

    def __init__(self, config: PostProcessConfig) -> None:
        self.config = config

    @torch.no_grad()
    def __call__(self, boxes: Tensor, cls_logits: Tensor) -> list[Detections]:
        from apro3d.box_ops import nms_bev

        c = self.config
        out = []
        scores_all, labels_all = torch.sigmoid(cls_logits).max(dim=-1)
        for i in range(boxes.shape[0]):
            keep_mask = scores_all[i] >= c.score_threshold
            idx = torch.nonzero(keep_mask).squeeze(1)
            cand_boxes = boxes[i, idx].detach()
            cand_scores = scores_all[i, idx]
            keep = nms_bev(cand_boxes, cand_scores, c.nms.iou_threshold, pre_max_size=c.nms.pre_max_size,
                           post_max_size=c.nms.post_max_size)
            out.append(Detections(boxes=cand_boxes[keep], scores=cand_scores[keep],
                                  labels=labels_all[i, idx[keep]]))
        return out
