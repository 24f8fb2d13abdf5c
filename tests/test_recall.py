"""Recall at 3D IoU thresholds: ``recalled`` against hand-computed IoUs, and ``recall_split`` over a
real (tiny) val split with stand-in models whose boxes are the ground truth moved by known amounts, so
every rate is known in advance."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from apro3d.app.recall import recall_split, recalled

REPO = Path(__file__).resolve().parents[1]
CUBE = [0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]


def test_recalled_against_hand_ious():
    gt = np.array([CUBE])
    # shifted 1 along x: intersection 1 x 2 x 2 = 4, union 8 + 8 - 4 = 12, IoU 1/3
    assert recalled(gt, np.array([[1.0, 0, 0, 2, 2, 2, 0]])).tolist() == [[True, False, False]]
    # shifted 0.5: 6 / 10 = 0.6
    assert recalled(gt, np.array([[0.5, 0, 0, 2, 2, 2, 0]])).tolist() == [[True, True, False]]
    # the best of several boxes counts; a quarter turn of a cube is the same cube
    assert recalled(gt, np.array([[9.0, 9, 0, 2, 2, 2, 0], [0, 0, 0, 2, 2, 2, np.pi / 2]])).tolist() == [[True] * 3]
    assert recalled(gt, np.zeros((0, 7))).tolist() == [[False] * 3]
    assert recalled(np.zeros((0, 7)), gt).shape == (0, 3)
    assert recalled(gt, np.array([[0.5, 0, 0, 2, 2, 2, 0]]), [0.6 - 1e-9, 0.6 + 1e-9]).tolist() == [[True, False]]


@pytest.mark.parametrize("gt, boxes, th, match", [
    (np.zeros((1, 6)), np.zeros((1, 7)), (0.5,), r"gt: expected a \(n, >=7\) array of boxes, got shape \(1, 6\)"),
    (np.zeros((1, 7)), np.zeros(7), (0.5,), r"boxes: expected a \(n, >=7\) array"),
    (np.zeros((1, 7)), np.zeros((1, 7)), (0.0,), r"thresholds: expected IoU thresholds in \(0, 1\], got \[0.0\]"),
])
def test_recalled_names_bad_input(gt, boxes, th, match):
    with pytest.raises(ValueError, match=match):
        recalled(gt, boxes, th)


def _z_shift_for_iou(h: np.ndarray, q: float) -> np.ndarray:
    """Moving a box up by s keeps its BEV footprint: IoU = (h - s) / (h + s) = q for s = h (1 - q) / (1 + q)."""
    return h * (1.0 - q) / (1.0 + q)


class _StandIn(nn.Module):
    """Returns, frame by frame of the val split in order, the ground truth moved up: the even-indexed
    boxes to IoU 0.6, the odd ones to IoU 0.4; its proposals are the exact ground truth without each
    frame's last box."""

    def __init__(self, gts: list[np.ndarray], two_stage: bool):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(1))
        self.gts, self.next = gts, 0
        if two_stage:
            from apro3d.roi_refiners.postprocess import PostProcessConfig

            self.rpn, self.refiner = nn.Identity(), nn.Identity()
            self.post_processing = PostProcessConfig(score_threshold=0.0)

    def _frames(self, batch_size):
        out = self.gts[self.next:self.next + batch_size]
        self.next += batch_size
        return out

    @staticmethod
    def _moved(gt):
        b = gt.copy()
        q = np.where(np.arange(len(b)) % 2 == 0, 0.6, 0.4)
        b[:, 2] += _z_shift_for_iou(b[:, 5], q)
        return torch.from_numpy(b[:, :7]).float()

    @staticmethod
    def _padded(boxes: list[torch.Tensor]):
        k = max(1, max(len(b) for b in boxes))
        out = torch.zeros(len(boxes), k, 7)
        valid = torch.zeros(len(boxes), k, dtype=torch.bool)
        for i, b in enumerate(boxes):
            out[i, :len(b)], valid[i, :len(b)] = b, True
        return out, valid

    def forward(self, points, batch_size):
        from apro3d.box_ops.structures import Proposals, RefinerOutput

        gts = self._frames(batch_size)
        fb, fv = self._padded([self._moved(g) for g in gts])
        pb, pv = self._padded([torch.from_numpy(g[:-1, :7]).float() for g in gts])
        ones = torch.ones(fv.shape)
        refined = RefinerOutput(fb, ones, torch.zeros(fv.shape, dtype=torch.int64), fv)
        props = Proposals(pb, torch.ones(pv.shape), torch.zeros(pv.shape, dtype=torch.int64), pv)
        return SimpleNamespace(refined=refined, rpn=SimpleNamespace(proposals=props))

    def predict(self, points, batch_size):
        from apro3d.box_ops.structures import Detections

        return [Detections(b, torch.ones(len(b)), torch.zeros(len(b), dtype=torch.int64))
                for b in (self._moved(g) for g in self._frames(batch_size))]


@pytest.mark.parametrize("two_stage", [True, False])
def test_recall_split_over_a_val_split_with_known_overlaps(tiny_world, two_stage):
    from apro3d.app.detector import Detector
    from apro3d.app.experiment import load_config, open_split

    cfg = load_config(REPO / "configs/synthetic/apro3d.yaml", [f"data.root={tiny_world}"])
    val = open_split(cfg.data, cfg.data.val_split, cfg.model.rpn.point_cloud_range)
    frames = [val[i] for i in range(len(val))]
    names = list(cfg.data.classes)
    gts = [f.boxes[np.isin(f.names, names)] for f in frames]
    labels = np.concatenate([[names.index(n) for n in f.names if n in names] for f in frames]).astype(int)
    n = sum(len(g) for g in gts)
    assert n >= 4 and all(len(g) for g in gts), "the tiny world's val frames must hold boxes"
    even = np.concatenate([np.arange(len(g)) % 2 == 0 for g in gts])

    rec = recall_split(Detector(cfg, _StandIn(gts, two_stage)), cfg.data.val_split, batch_size=2)
    assert rec["gt"] == {c: int((labels == k).sum()) for k, c in enumerate(names)}
    assert rec["final"]["all"] == pytest.approx({"0.3": 1.0, "0.5": even.mean(), "0.7": 0.0})
    for k, c in enumerate(names):
        mine = labels == k
        want = None if not mine.any() else pytest.approx(even[mine].mean())
        assert rec["final"]["per_class"][c]["0.5"] == want
    if two_stage:  # every box but each frame's last, exactly
        assert rec["proposals"]["all"] == pytest.approx({t: (n - len(gts)) / n for t in ("0.3", "0.5", "0.7")})
    else:
        assert rec["proposals"] is None
