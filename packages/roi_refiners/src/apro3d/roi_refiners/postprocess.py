"""From refined ROIs to per-frame detections: score threshold, then class-agnostic BEV NMS."""

from __future__ import annotations

from dataclasses import dataclass

from apro3d.box_ops import nms_bev
from apro3d.box_ops.structures import Detections, RefinerOutput

__all__ = ["PostProcessConfig", "select_detections"]


@dataclass(frozen=True)
class PostProcessConfig:
    """Defaults: the official ``swh_kitti.yaml`` POST_PROCESSING."""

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


def select_detections(output: RefinerOutput, config: PostProcessConfig | None = None) -> list[Detections]:
    """One ``Detections`` per frame: valid boxes with score >= threshold, the top ``max_before_nms``
    by score, class-agnostic ``nms_bev`` at ``nms_iou``, at most ``max_detections`` kept, by
    decreasing score."""
    cfg = config or PostProcessConfig()
    result = []
    for b in range(output.boxes.shape[0]):
        keep = output.valid[b] & (output.scores[b] >= cfg.score_threshold)
        boxes, scores, labels = output.boxes[b][keep], output.scores[b][keep], output.labels[b][keep]
        if boxes.shape[0]:
            kept = nms_bev(
                boxes.detach(),
                scores.detach(),
                cfg.nms_iou,
                pre_max_size=cfg.max_before_nms,
                post_max_size=cfg.max_detections,
            )
            boxes, scores, labels = boxes[kept], scores[kept], labels[kept]
        result.append(Detections(boxes=boxes, scores=scores, labels=labels))
    return result
