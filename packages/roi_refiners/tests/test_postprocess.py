"""Score threshold + class-agnostic NMS from refined ROIs to per-frame detections."""

from __future__ import annotations

import pytest
import torch

from apro3d.box_ops.structures import RefinerOutput
from apro3d.roi_refiners.postprocess import PostProcessConfig, select_detections


def test_threshold_nms_and_validity():
    boxes = torch.tensor(
        [
            [
                [0.0, 0, 0, 4, 2, 1.5, 0],
                [0.2, 0, 0, 4, 2, 1.5, 0],
                [10, 0, 0, 4, 2, 1.5, 0],
                [20, 0, 0, 4, 2, 1.5, 0],
                [30, 0, 0, 4, 2, 1.5, 0],
            ]
        ]
    )
    scores = torch.tensor([[0.5, 0.9, 0.3, 0.05, 0.8]])
    labels = torch.tensor([[0, 1, 2, 0, 1]])
    valid = torch.tensor([[True, True, True, True, False]])
    dets = select_detections(RefinerOutput(boxes, scores, labels, valid), PostProcessConfig())
    d = dets[0]
    # box 1 (0.9) suppresses box 0 across classes; box 3 is under 0.1; box 4 is padding
    assert d.scores.tolist() == pytest.approx([0.9, 0.3])
    assert d.labels.tolist() == [1, 2]
    assert torch.equal(d.boxes, boxes[0, [1, 2]])
    few = select_detections(RefinerOutput(boxes, scores, labels, valid), PostProcessConfig(max_detections=1))
    assert len(few[0]) == 1


def test_empty_frame_and_config_errors():
    out = RefinerOutput(
        torch.zeros(2, 0, 7),
        torch.zeros(2, 0),
        torch.zeros(2, 0, dtype=torch.int64),
        torch.zeros(2, 0, dtype=torch.bool),
    )
    assert [len(d) for d in select_detections(out)] == [0, 0]
    with pytest.raises(ValueError, match="nms_iou"):
        PostProcessConfig(nms_iou=0.0)
