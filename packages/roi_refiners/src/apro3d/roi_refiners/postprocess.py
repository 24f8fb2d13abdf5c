"""From refined ROIs to per-frame detections: ``apro3d.box_ops.select_detections`` (score threshold,
then class-agnostic BEV NMS) on a ``RefinerOutput``, with the one ``PostProcessConfig`` of
``apro3d.box_ops.nms``."""

from __future__ import annotations

from apro3d.box_ops.nms import PostProcessConfig
from apro3d.box_ops.nms import select_detections as _select
from apro3d.box_ops.structures import Detections, RefinerOutput

__all__ = ["PostProcessConfig", "select_detections"]


def select_detections(output: RefinerOutput, config: PostProcessConfig | None = None) -> list[Detections]:
    """One ``Detections`` per frame: valid boxes with score >= threshold, the top ``max_before_nms``
    by score, class-agnostic ``nms_bev`` at ``nms_iou``, at most ``max_detections`` kept, by
    decreasing score."""
    return _select(output.boxes, output.scores, output.labels, output.valid, config)
