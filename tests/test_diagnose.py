"""``apro3d diagnose``: the four box/score combinations and the localisation table against stand-in
two-stage models on a real (tiny) val split whose proposals and refined boxes are the ground truth
moved by known amounts: exact boxes score AP 100, boxes at 3D IoU 0.4 score 0 (every class's
threshold is >= 0.5), and the IoU before / after refinement is known to the digit."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from apro3d.app.diagnose import VARIANTS, diagnose_refiner, format_diagnosis

REPO = Path(__file__).resolve().parents[1]


def _lifted(gt: np.ndarray, q: float) -> np.ndarray:
    """The boxes moved up to 3D IoU q with themselves: (h - s) / (h + s) = q."""
    b = gt.copy()
    b[:, 2] += b[:, 5] * (1.0 - q) / (1.0 + q)
    return b


class _TwoStage(nn.Module):
    """Proposals = the ground truth lifted to IoU ``q_props``, refined = lifted to ``q_refined``
    (1.0: exact), the same distinct scores for both; frames taken in the val split's order."""

    def __init__(self, gts, q_props: float, q_refined: float):
        super().__init__()
        from apro3d.roi_refiners.postprocess import PostProcessConfig

        self.dummy = nn.Parameter(torch.zeros(1))
        self.rpn, self.refiner = nn.Identity(), nn.Identity()
        self.post_processing = PostProcessConfig(score_threshold=0.1, nms_iou=0.1)
        self.gts, self.q, self.next = gts, (q_props, q_refined), 0

    def forward(self, points, batch_size):
        from apro3d.box_ops.structures import Proposals, RefinerOutput

        gts = self.gts[self.next:self.next + batch_size]
        self.next += batch_size
        k = max(len(g) for g, _ in gts)
        shape = (len(gts), k)
        valid = torch.zeros(shape, dtype=torch.bool)
        labels = torch.zeros(shape, dtype=torch.int64)
        sets = [torch.zeros(*shape, 7), torch.zeros(*shape, 7)]
        for i, (g, lab) in enumerate(gts):
            valid[i, :len(g)] = True
            labels[i, :len(g)] = torch.from_numpy(lab)
            for s, q in zip(sets, self.q, strict=True):
                s[i, :len(g)] = torch.from_numpy(_lifted(g, q)[:, :7]).float()
        # distinct scores (the KITTI metric's thresholds need them), the same for both stages
        scores = 0.9 - 0.001 * (torch.arange(len(gts) * k, dtype=torch.float32).view(shape) + 100 * self.next)
        return SimpleNamespace(rpn=SimpleNamespace(proposals=Proposals(sets[0], scores, labels, valid)),
                               refined=RefinerOutput(sets[1], scores, labels, valid))


def _detector(tiny_world, q_props, q_refined):
    from apro3d.app.detector import Detector
    from apro3d.app.experiment import load_config, open_split

    cfg = load_config(REPO / "configs/synthetic/apro3d.yaml", [f"data.root={tiny_world}"])
    val = open_split(cfg.data, cfg.data.val_split, cfg.model.rpn.point_cloud_range)
    names = list(cfg.data.classes)
    gts = []
    for i in range(len(val)):
        f = val[i]
        keep = np.isin(f.names, names)
        gts.append((f.boxes[keep].astype(np.float64), np.array([names.index(n) for n in f.names[keep]])))
    return Detector(cfg, _TwoStage(gts, q_props, q_refined)), cfg


def _moderate(metrics, cls):
    return metrics[cls]["3d"]["R40"]["moderate"]


def _exact_gt_metrics(det, cfg, tiny_world, out: Path) -> dict:
    """The oracle: the ground-truth boxes themselves written as detections and scored.
    (The official metric's R40 AP of perfect detections is min(n, 40) / 40 with n ground-truth boxes
    of the difficulty: 25.0 for this world's 10 moderate cars.)"""
    from apro3d.app.experiment import open_split
    from apro3d.datasets3d.kitti.metric import evaluate
    from apro3d.datasets3d.kitti.writer import write_results

    val = open_split(cfg.data, cfg.data.val_split, cfg.model.rpn.point_cloud_range)
    ids = []
    for i, (g, lab) in enumerate(det.model.gts):
        f = val[i]
        scores = 0.9 - 0.01 * np.arange(len(g)) - 0.001 * i  # distinct: every box a true positive anyway
        write_results(out, f.frame_id, g[:, :7], scores, np.array(cfg.data.classes)[lab], f.calib, f.image_shape)
        ids.append(f.frame_id)
    return evaluate(Path(tiny_world) / "training" / "label_2", out, ids, classes=list(cfg.data.classes))


def test_exact_refined_boxes_against_lifted_proposals(tiny_world, tmp_path):
    det, cfg = _detector(tiny_world, q_props=0.4, q_refined=1.0)
    res = diagnose_refiner(det, cfg.data.val_split, tmp_path / "diag")
    assert sorted(res["metrics"]) == sorted(VARIANTS)
    oracle = _exact_gt_metrics(det, cfg, tiny_world, tmp_path / "oracle")
    assert _moderate(oracle, "Car") == pytest.approx(25.0)
    for c in cfg.data.classes:  # exact boxes score what the ground truth scores; boxes at IoU 0.4 nothing
        assert _moderate(res["metrics"]["refined"], c) == pytest.approx(_moderate(oracle, c))
        assert _moderate(res["metrics"]["refined_boxes"], c) == pytest.approx(_moderate(oracle, c))
        assert _moderate(res["metrics"]["refined_scores"], c) == 0.0
        assert _moderate(res["metrics"]["proposals"], c) == 0.0
    car = res["localisation"]["Car"]
    assert car["iou_before"] == pytest.approx(0.4, abs=1e-4) and car["iou_after"] == pytest.approx(1.0, abs=1e-4)
    assert car["improved"] == 1.0 and car["at_0.7_before"] == 0.0 and car["at_0.7_after"] == 1.0
    text = format_diagnosis(res)
    assert "| refined | RPN | 25.00 |" in text and "| RPN | RPN | 0.00 |" in text
    assert len(list((tmp_path / "diag" / "proposals").iterdir())) == 2


def test_identical_stages_give_identical_rows(tiny_world, tmp_path):
    det, cfg = _detector(tiny_world, q_props=0.8, q_refined=0.8)
    res = diagnose_refiner(det, cfg.data.val_split, tmp_path)
    rows = [json.dumps(res["metrics"][v], sort_keys=True) for v in VARIANTS]
    assert len(set(rows)) == 1
    assert res["localisation"]["Car"]["improved"] == 0.0


def test_a_one_stage_checkpoint_is_refused_by_name(tiny_world, tmp_path):
    from apro3d.app.detector import Detector
    from apro3d.app.experiment import load_config

    det = Detector(load_config(REPO / "configs/synthetic/second.yaml", [f"data.root={tiny_world}"]))
    with pytest.raises(ValueError, match="expected a two-stage model .* got architecture 'second'"):
        diagnose_refiner(det, "val", tmp_path)
