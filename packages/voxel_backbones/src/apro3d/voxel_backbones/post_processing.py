"""An RPN's own detections (the RPN alone as a detector): score threshold, then class-agnostic BEV NMS.

``PostProcessConfig`` keeps the RPN configs' YAML form (``nms: {pre_max_size, post_max_size,
iou_threshold}``, OpenPCDet's); ``.selection`` is the same settings as the one selection config,
``apro3d.box_ops.nms.PostProcessConfig``, which ``DetectionPostProcessor`` runs through
``apro3d.box_ops.select_detections`` like the refiners' post-processing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from apro3d.box_ops.nms import PostProcessConfig as SelectionConfig
from apro3d.box_ops.structures import Detections, PointBatch, eval_mode

from .proposal_layer import NMSConfig

__all__ = ["PostProcessConfig", "DetectionPostProcessor", "PredictAlone"]


@dataclass(frozen=True)
class PostProcessConfig:
    """``score_threshold`` on the best class probability; NMS (SECOND uses IoU 0.01 at 4096 -> 500; the
    APRO3D-Net configs 0.1)."""

    score_threshold: float = 0.1
    nms: NMSConfig = field(default_factory=lambda: NMSConfig(4096, 500, 0.01))

    def __post_init__(self) -> None:
        if not (0.0 <= float(self.score_threshold) < 1.0):
            raise ValueError(f"score_threshold: expected a number in [0, 1), got {self.score_threshold!r}")
        self.selection  # noqa: B018 - the same checks as every stage's selection

    @property
    def selection(self) -> SelectionConfig:
        """The same settings as the one ``apro3d.box_ops.nms.PostProcessConfig`` all stages select with."""
        return SelectionConfig(score_threshold=float(self.score_threshold), nms_iou=float(self.nms.iou_threshold),
                               max_before_nms=int(self.nms.pre_max_size), max_detections=int(self.nms.post_max_size))


class DetectionPostProcessor:
    """``boxes`` (B, N, 7+) and ``cls_logits`` (B, N, C) -> one ``Detections`` per frame, best first:
    the best class's probability and label of each box through ``apro3d.box_ops.select_detections``."""

    def __init__(self, config: PostProcessConfig) -> None:
        self.config = config

    @torch.no_grad()
    def __call__(self, boxes: Tensor, cls_logits: Tensor) -> list[Detections]:
        from apro3d.box_ops.nms import select_detections

        scores, labels = torch.sigmoid(cls_logits).max(dim=-1)
        return select_detections(boxes.detach(), scores, labels, None, self.config.selection)


class PredictAlone:
    """The RPNs' ``predict``, written once: the RPN alone as a detector — ``run`` in eval mode (every
    submodule's mode restored afterwards), no gradient, then the RPN's own ``detections(out)``
    (its dense boxes through ``config.post_processing``)."""

    @torch.no_grad()
    def predict(self, points: Tensor | PointBatch, batch_size: int | None = None) -> list[Detections]:
        with eval_mode(self):
            out = self.run(points, batch_size)
        return self.detections(out)
