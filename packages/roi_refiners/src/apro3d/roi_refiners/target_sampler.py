"""ROI target sampling (OpenPCDet's ``ProposalTargetLayer`` semantics, per frame).

Candidates are the frame's valid proposals (and, with ``add_gt_to_candidates``, its valid
ground-truth boxes: off by default, as in the official ``sample_rois_for_rcnn``). Each candidate
is matched to the ground-truth box of the *same class* with the highest 3D IoU (``box_ops.iou_3d``);
candidates of a class without ground truth get IoU 0. Sampling of ``rois_per_frame`` ROIs:

* foreground: IoU >= ``fg_iou`` — at most ``round(fg_ratio * S)``, without replacement;
* background: hard ``[bg_iou_lo, bg_iou)`` and easy ``[0, bg_iou_lo)``; ``hard_bg_ratio`` of the
  background quota from the hard ones (when both kinds exist), drawn with replacement. The official
  sampler's hard band is ``[CLS_BG_THRESH_LO, REG_FG_THRESH)``, so ``bg_iou`` equals ``reg_fg_iou``
  there and no IoU falls between background and foreground; a lower ``bg_iou`` leaves a gap that is
  never sampled;
* without any background, the S slots are filled with foreground drawn with replacement; without
  foreground, all S are background; with neither (no candidate, or all in the gap between
  ``bg_iou`` and ``fg_iou``), the frame gets no ROI (all slots invalid).

Classification target (``cls_score_type``): ``"roi_iou"``, the normalised IoU (Eq. 7): 1 above
``cls_fg_iou``, 0 below ``cls_bg_iou``, linear in between; ``"cls"`` (OpenPCDet's PointRCNN): 1 above
``cls_fg_iou``, 0 at or below ``cls_bg_iou``, and the ROIs strictly in between are left out of the
classification loss (``RoiTargets.cls_valid``). Regression mask: IoU > ``reg_fg_iou``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from apro3d.box_ops import iou_3d
from apro3d.box_ops.structures import GroundTruth, Proposals

__all__ = ["RoiTargetConfig", "RoiTargets", "RoiTargetSampler", "normalised_iou", "prepare_rois"]


@dataclass(frozen=True)
class RoiTargetConfig:
    """Defaults: the official ``swh_kitti.yaml`` TARGET_CONFIG read through the official sampler
    (OpenPCDet's ``ProposalTargetLayer.subsample_rois``, which APRO3D-Net's head inherits): foreground
    at IoU >= min(REG_FG_THRESH, CLS_FG_THRESH) = 0.55, hard background in [CLS_BG_THRESH_LO,
    REG_FG_THRESH) = [0.1, 0.55), and the ground-truth boxes are not candidates.

    Options beyond the official sampler: ``bg_iou`` below ``fg_iou`` (e.g. 0.25) leaves the IoUs in
    between unsampled; ``add_gt_to_candidates=True`` adds each frame's ground truth to the candidates
    (a sure foreground ROI while the RPN's proposals are still poor)."""

    rois_per_frame: int = 128
    fg_ratio: float = 0.5
    fg_iou: float = 0.55
    bg_iou: float = 0.55
    bg_iou_lo: float = 0.1
    hard_bg_ratio: float = 0.8
    cls_fg_iou: float = 0.75
    cls_bg_iou: float = 0.25
    reg_fg_iou: float = 0.55
    add_gt_to_candidates: bool = False
    cls_score_type: Literal["roi_iou", "cls"] = "roi_iou"

    def __post_init__(self) -> None:
        if self.cls_score_type not in ("roi_iou", "cls"):
            raise ValueError(f"cls_score_type: expected 'roi_iou' or 'cls', got {self.cls_score_type!r}")
        if self.rois_per_frame < 1:
            raise ValueError(f"rois_per_frame: expected >= 1, got {self.rois_per_frame}")
        for name in ("fg_ratio", "hard_bg_ratio"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}: expected a ratio in [0, 1], got {v}")
        if not 0.0 <= self.bg_iou_lo <= self.bg_iou <= self.fg_iou <= 1.0:
            raise ValueError(
                f"IoU thresholds: expected 0 <= bg_iou_lo <= bg_iou <= fg_iou <= 1, got "
                f"{self.bg_iou_lo}, {self.bg_iou}, {self.fg_iou}"
            )
        if not 0.0 <= self.cls_bg_iou < self.cls_fg_iou <= 1.0:
            raise ValueError(
                f"cls_bg_iou, cls_fg_iou: expected 0 <= bg < fg <= 1, got "
                f"{self.cls_bg_iou}, {self.cls_fg_iou}"
            )


@dataclass(frozen=True)
class RoiTargets:
    """Per ROI slot (B, S): the ROI, its label, validity, IoU with its matched GT, the matched GT
    box (LiDAR frame), the classification target, the regression mask and, for ``cls_score_type
    "cls"``, the slots the classification loss counts (None: all valid slots)."""

    rois: Tensor  # (B, S, 7)
    labels: Tensor  # (B, S) int64
    valid: Tensor  # (B, S) bool
    scores: Tensor  # (B, S) the RPN's scores (1 for added GT boxes)
    iou: Tensor  # (B, S)
    gt_boxes: Tensor  # (B, S, 7)
    cls_target: Tensor  # (B, S)
    reg_mask: Tensor  # (B, S) bool
    cls_valid: Tensor | None = None  # (B, S) bool


def normalised_iou(iou: Tensor, lo: float, hi: float) -> Tensor:
    """Eq. 7: 0 below ``lo``, 1 above ``hi``, ``(iou - lo) / (hi - lo)`` in between."""
    return ((iou - lo) / (hi - lo)).clamp(0.0, 1.0)


def _match_same_class(boxes: Tensor, labels: Tensor, gt: Tensor, gt_labels: Tensor) -> tuple[Tensor, Tensor]:
    """Max 3D IoU of each box with a GT box of its class, and that GT's index (0 when none)."""
    n = boxes.shape[0]
    best = boxes.new_zeros(n)
    arg = torch.zeros(n, dtype=torch.int64, device=boxes.device)
    if n == 0 or gt.shape[0] == 0:
        return best, arg
    iou = iou_3d(boxes, gt).to(boxes.dtype)  # (n, m)
    same = labels[:, None] == gt_labels[None, :]
    iou = torch.where(same, iou, torch.full_like(iou, -1.0))
    best, arg = iou.max(dim=1)
    return best.clamp_min(0.0), arg


class RoiTargetSampler:
    """Stateless; randomness from torch's global generator (seed it for reproducibility)."""

    def __init__(self, config: RoiTargetConfig | None = None):
        self.config = config or RoiTargetConfig()

    # -- helpers ---------------------------------------------------------------------------------
    def _subsample(self, iou: Tensor) -> Tensor:
        """Indices (S,) of sampled candidates, or an empty tensor."""
        cfg = self.config
        s = cfg.rois_per_frame
        dev = iou.device
        fg = (iou >= cfg.fg_iou).nonzero().view(-1)
        easy = (iou < cfg.bg_iou_lo).nonzero().view(-1)
        hard = ((iou >= cfg.bg_iou_lo) & (iou < cfg.bg_iou)).nonzero().view(-1)
        n_bg = easy.numel() + hard.numel()

        def draw(pool: Tensor, k: int) -> Tensor:
            return pool[torch.randint(0, pool.numel(), (k,), device=dev)]

        if fg.numel() and n_bg:
            n_fg = min(int(round(cfg.fg_ratio * s)), fg.numel())
            fg_pick = fg[torch.randperm(fg.numel(), device=dev)[:n_fg]]
            return torch.cat([fg_pick, self._background(hard, easy, s - n_fg, draw)])
        if fg.numel():
            return draw(fg, s)
        if n_bg:
            return self._background(hard, easy, s, draw)
        return torch.zeros(0, dtype=torch.int64, device=dev)

    def _background(self, hard: Tensor, easy: Tensor, k: int, draw) -> Tensor:
        if hard.numel() and easy.numel():
            n_hard = min(int(k * self.config.hard_bg_ratio), hard.numel())
            return torch.cat([draw(hard, n_hard), draw(easy, k - n_hard)])
        return draw(hard if hard.numel() else easy, k)

    def _frame_candidates(self, rois, labels, valid, scores, gt: GroundTruth, b: int, add_gt: bool):
        keep = valid[b]
        boxes, lab, sc = rois[b][keep], labels[b][keep], scores[b][keep]
        g_keep = gt.valid[b]
        g_boxes, g_labels = gt.boxes[b][g_keep][:, :7].to(rois.dtype), gt.labels[b][g_keep]
        if add_gt and g_boxes.shape[0]:
            boxes = torch.cat([boxes, g_boxes])
            lab = torch.cat([lab, g_labels])
            sc = torch.cat([sc, sc.new_ones(g_boxes.shape[0])])
        iou, arg = _match_same_class(boxes, lab, g_boxes, g_labels)
        matched = g_boxes[arg] if g_boxes.shape[0] else torch.zeros_like(boxes)
        return boxes, lab, sc, iou, matched

    def _finish(self, rois, labels, valid, scores, iou, gt_boxes) -> RoiTargets:
        cfg = self.config
        cls_valid = None
        if cfg.cls_score_type == "cls":
            cls_t = (iou > cfg.cls_fg_iou).to(iou.dtype) * valid.to(iou.dtype)
            cls_valid = valid & ~((iou > cfg.cls_bg_iou) & (iou < cfg.cls_fg_iou))
        else:
            cls_t = normalised_iou(iou, cfg.cls_bg_iou, cfg.cls_fg_iou) * valid.to(iou.dtype)
        return RoiTargets(
            rois=rois,
            labels=labels,
            valid=valid,
            scores=scores,
            iou=iou,
            gt_boxes=gt_boxes,
            cls_target=cls_t,
            reg_mask=(iou > cfg.reg_fg_iou) & valid,
            cls_valid=cls_valid,
        )

    # -- public ----------------------------------------------------------------------------------
    def sample(
        self, rois: Tensor, labels: Tensor, valid: Tensor, scores: Tensor, gt: GroundTruth
    ) -> RoiTargets:
        """Training: (B, S) ROIs sampled per frame from proposals (B, K, 7) (+ GT boxes)."""
        b_size = rois.shape[0]
        s = self.config.rois_per_frame
        out_rois = rois.new_zeros((b_size, s, 7))
        out_gt = rois.new_zeros((b_size, s, 7))
        out_lab = torch.zeros((b_size, s), dtype=torch.int64, device=rois.device)
        out_valid = torch.zeros((b_size, s), dtype=torch.bool, device=rois.device)
        out_iou = rois.new_zeros((b_size, s))
        out_sc = rois.new_zeros((b_size, s))
        for b in range(b_size):
            boxes, lab, sc, iou, matched = self._frame_candidates(
                rois, labels, valid, scores, gt, b, self.config.add_gt_to_candidates
            )
            pick = self._subsample(iou)
            n = pick.numel()
            out_rois[b, :n] = boxes[pick]
            out_gt[b, :n] = matched[pick]
            out_lab[b, :n] = lab[pick]
            out_valid[b, :n] = True
            out_iou[b, :n] = iou[pick]
            out_sc[b, :n] = sc[pick]
        return self._finish(out_rois, out_lab, out_valid, out_sc, out_iou, out_gt)

    def assign(
        self, rois: Tensor, labels: Tensor, valid: Tensor, scores: Tensor, gt: GroundTruth
    ) -> RoiTargets:
        """Evaluation: targets for every valid proposal, in the proposals' (B, K) layout."""
        iou = rois.new_zeros(valid.shape)
        gt_boxes = torch.zeros_like(rois[..., :7])
        for b in range(rois.shape[0]):
            _, _, _, i, matched = self._frame_candidates(rois, labels, valid, scores, gt, b, False)
            iou[b][valid[b]] = i
            gt_boxes[b][valid[b]] = matched
        return self._finish(rois[..., :7], labels, valid, scores, iou, gt_boxes)


def prepare_rois(proposals: Proposals, gt: GroundTruth | None, num_classes: int, sampler: RoiTargetSampler,
                 training: bool) -> tuple[Tensor, Tensor, Tensor, RoiTargets | None]:
    """The refiners' common first step: ``rois (B, K, 7)``, ``labels``, ``valid`` and, with ground
    truth, the targets (sampled in training, assigned to every proposal in eval).

    Padded slots carry no meaning: a harmless unit box replaces them before any kernel, coder or
    check sees their values. Labels of valid proposals must lie in ``[0, num_classes)``.
    """
    b = proposals.batch_size
    if gt is not None and gt.boxes.shape[0] != b:
        raise ValueError(f"gt: expected {b} frames like the proposals, got {gt.boxes.shape[0]}")
    valid = proposals.valid
    unit = proposals.boxes.new_tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0])
    rois = torch.where(valid.unsqueeze(-1), proposals.boxes[..., :7].detach(), unit)
    labels = torch.where(valid, proposals.labels, 0)
    if valid.any() and (int(labels[valid].min()) < 0 or int(labels[valid].max()) >= num_classes):
        raise ValueError(f"proposals.labels: expected 0-based labels in [0, {num_classes}) for valid "
                         f"proposals, got range [{int(labels[valid].min())}, {int(labels[valid].max())}]")
    if gt is None:
        return rois, labels, valid, None
    scores = torch.where(valid, proposals.scores.detach(), 0.0)
    sample = sampler.sample if training else sampler.assign
    targets = sample(rois, labels, valid, scores, gt)
    return torch.where(targets.valid.unsqueeze(-1), targets.rois, unit), targets.labels, targets.valid, targets
