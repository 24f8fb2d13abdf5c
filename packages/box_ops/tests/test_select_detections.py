"""``select_detections``: the one post-processing (threshold, top-k, class-agnostic NMS, cap) of every
stage, against a brute-force reference built on ``reference_nms``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apro3d.box_ops import PostProcessConfig, select_detections
from apro3d.box_ops.testing import reference_nms


def _reference(boxes, scores, labels, valid, cfg):
    out = []
    for b in range(boxes.shape[0]):
        idx = [i for i in range(boxes.shape[1])
               if (valid is None or valid[b, i]) and scores[b, i] >= cfg.score_threshold]
        idx = sorted(idx, key=lambda i: (-float(scores[b, i]), i))[: cfg.max_before_nms]
        kept = reference_nms(boxes[b, idx].numpy(), scores[b, idx].numpy(), cfg.nms_iou) if idx else []
        kept = [idx[k] for k in list(kept)[: cfg.max_detections]]
        out.append(kept)
    return out


@pytest.mark.parametrize("with_valid", [False, True])
@pytest.mark.parametrize("cfg", [PostProcessConfig(), PostProcessConfig(0.3, 0.2, 12, 5)])
def test_matches_the_brute_force_reference(with_valid, cfg):
    g = torch.Generator().manual_seed(3)
    b, n = 2, 40
    centre = torch.rand(b, n, 3, generator=g) * torch.tensor([12.0, 12.0, 1.0])
    size = 1.0 + 3.0 * torch.rand(b, n, 3, generator=g)
    boxes = torch.cat([centre, size, 6.0 * torch.rand(b, n, 1, generator=g) - 3.0], dim=-1).double()
    scores = torch.rand(b, n, generator=g).double()
    labels = torch.randint(0, 3, (b, n), generator=g)
    valid = torch.rand(b, n, generator=g) > 0.2 if with_valid else None
    dets = select_detections(boxes, scores, labels, valid, cfg)
    ref = _reference(boxes, scores, labels, valid, cfg)
    assert len(dets) == b
    for f, (d, keep) in enumerate(zip(dets, ref, strict=True)):
        assert torch.equal(d.boxes, boxes[f, keep])
        np.testing.assert_array_equal(d.scores.numpy(), scores[f, keep].numpy())
        assert torch.equal(d.labels, labels[f, keep])
    assert sum(len(k) for k in ref) > 4 and any(len(k) < n // 2 for k in ref)  # NMS and thresholds bite


def test_empty_frames_and_bad_settings():
    boxes = torch.zeros(2, 0, 7)
    dets = select_detections(boxes, torch.zeros(2, 0), torch.zeros(2, 0, dtype=torch.int64))
    assert [tuple(d.boxes.shape) for d in dets] == [(0, 7), (0, 7)]
    with pytest.raises(ValueError, match="nms_iou: expected a value in \\(0, 1\\], got 0.0"):
        PostProcessConfig(nms_iou=0.0)
    with pytest.raises(ValueError, match="score_threshold"):
        PostProcessConfig(score_threshold=1.5)
