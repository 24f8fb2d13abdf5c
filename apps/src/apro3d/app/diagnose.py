"""``apro3d diagnose``: where a refiner's gain or loss comes from — its boxes or its scores.

A two-stage model's refiner changes two things about each proposal: the box (the regression head)
and the score (the confidence head). This scores, with the KITTI metric on a split, the four
combinations of {the RPN's proposals, the refined boxes} x {the RPN's scores, the refined scores},
all through the refiner's own post-processing (score threshold, class-agnostic NMS), from one
eval-mode forward per batch:

``refined``            refined boxes, refined scores (what the model outputs);
``refined_boxes``      refined boxes, the RPN's scores: the regression alone;
``refined_scores``     the RPN's boxes, refined scores: the confidence alone;
``proposals``          the RPN's boxes and scores: the baseline under the same post-processing.

Its ``localisation`` part compares, per class, the 3D IoU with their ground truth of the proposals
that overlap one (IoU >= 0.3) before and after refinement, and how well each score ranks those
proposals by their IoU (Spearman's rho): the questions one asks before calling a small or negative
refinement gain a bug.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from apro3d.box_ops.iou import iou_3d
from apro3d.box_ops.structures import RefinerOutput, eval_mode

__all__ = ["VARIANTS", "diagnose_refiner", "format_diagnosis"]

VARIANTS = ("refined", "refined_boxes", "refined_scores", "proposals")
_MATCH_IOU = 0.3


def _spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    from scipy.stats import spearmanr

    return float(spearmanr(a, b)[0])


@torch.no_grad()
def diagnose_refiner(detector, split: str, out_dir: str | os.PathLike, *, batch_size: int = 2) -> dict[str, Any]:
    """``{"metrics": {variant: KITTI metric dict}, "localisation": {class: {...}}}`` for the two-stage
    ``detector`` (an ``apro3d.app.detector.Detector``) on ``split``; result files under
    ``out_dir/<variant>/``."""
    from apro3d.datasets3d.batching import collate_frames
    from apro3d.datasets3d.kitti.metric import evaluate
    from apro3d.datasets3d.kitti.writer import write_results
    from apro3d.roi_refiners.postprocess import select_detections

    from .experiment import open_split

    model = detector.model
    if not (hasattr(model, "rpn") and hasattr(model, "refiner")):
        raise ValueError(f"checkpoint: expected a two-stage model (an RPN and a refiner), got architecture "
                         f"{detector.architecture!r}")
    cfg = detector.config
    if cfg.data.kind == "nuscenes":
        raise ValueError("data.kind: diagnose scores with the KITTI metric; nuScenes is not supported")
    out_dir = Path(out_dir)
    dataset = open_split(cfg.data, split, cfg.model.rpn.point_cloud_range)
    device = next(model.parameters()).device
    names = list(detector.class_names)
    matched: list[tuple[int, float, float, float, float]] = []  # class, IoU before, after, rpn score, refined
    ids = []
    with eval_mode(model):
        for start in range(0, len(dataset), batch_size):
            frames = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
            batch = collate_frames(frames).to(device)
            out = model(batch.points_with_batch_index(), batch.batch_size)
            props, ref = out.rpn.proposals, out.refined
            if not torch.equal(props.valid, ref.valid):
                raise ValueError("model: its refined boxes are not in the proposals' layout (RefinerOutput.valid "
                                 "differs from Proposals.valid); diagnose needs one refined box per proposal")
            combos = {
                "refined": ref,
                "refined_boxes": RefinerOutput(ref.boxes, props.scores, ref.labels, ref.valid),
                "refined_scores": RefinerOutput(props.boxes, ref.scores, ref.labels, ref.valid),
                "proposals": RefinerOutput(props.boxes, props.scores, props.labels, props.valid),
            }
            for name, combo in combos.items():
                for frame, d in zip(frames, select_detections(combo, model.post_processing), strict=True):
                    fd = detector._to_frame_detections(d)
                    write_results(out_dir / name, frame.frame_id, fd.boxes, fd.scores, fd.names, frame.calib,
                                  frame.image_shape)
            for b in range(batch.batch_size):
                gt = batch.boxes[b][batch.valid[b]].cpu().numpy().astype(np.float64)
                labels = batch.labels[b][batch.valid[b]].cpu().numpy()
                v = props.valid[b]
                pb = props.boxes[b][v].cpu().numpy().astype(np.float64)
                if len(gt) == 0 or len(pb) == 0:
                    continue
                rb = ref.boxes[b][v].cpu().numpy().astype(np.float64)
                before = np.asarray(iou_3d(pb[:, :7], gt[:, :7]))
                after = np.asarray(iou_3d(rb[:, :7], gt[:, :7]))
                own = before.argmax(1)  # each proposal's ground truth: its best match before refinement
                ps, rs = props.scores[b][v].cpu().numpy(), ref.scores[b][v].cpu().numpy()
                for u in np.nonzero(before[np.arange(len(pb)), own] >= _MATCH_IOU)[0]:
                    matched.append((int(labels[own[u]]), float(before[u, own[u]]), float(after[u, own[u]]),
                                    float(ps[u]), float(rs[u])))
            ids.extend(f.frame_id for f in frames)
    label_dir = Path(cfg.data.root).expanduser() / "training" / "label_2"
    classes = [c for c in names if c in ("Car", "Pedestrian", "Cyclist")]
    metrics = {v: evaluate(label_dir, out_dir / v, ids, classes=classes) for v in VARIANTS}
    rows = np.array(matched, dtype=np.float64).reshape(-1, 5)
    localisation = {}
    for k, name in enumerate(names):
        s = rows[rows[:, 0] == k]
        if len(s) == 0:
            localisation[name] = {"proposals": 0}
            continue
        localisation[name] = {
            "proposals": int(len(s)), "iou_before": float(s[:, 1].mean()), "iou_after": float(s[:, 2].mean()),
            "improved": float(np.mean(s[:, 2] > s[:, 1])),
            "at_0.7_before": float(np.mean(s[:, 1] >= 0.7)), "at_0.7_after": float(np.mean(s[:, 2] >= 0.7)),
            "rank_rpn_score": _spearman(s[:, 3], s[:, 1]), "rank_refined_score": _spearman(s[:, 4], s[:, 2]),
        }
    return {"split": split, "metrics": metrics, "localisation": localisation}


def format_diagnosis(result: dict[str, Any]) -> str:
    """Two Markdown tables: AP R40 3D moderate per variant and class; the localisation per class."""
    classes = list(next(iter(result["metrics"].values())))
    lines = [f"AP R40, 3D, moderate ({result['split']} split), the refiner's post-processing for every row:", "",
             "| boxes | scores | " + " | ".join(classes) + " |", "|---|---|" + "---:|" * len(classes)]
    what = {"refined": ("refined", "refined"), "refined_boxes": ("refined", "RPN"),
            "refined_scores": ("RPN", "refined"), "proposals": ("RPN", "RPN")}
    for v, per in result["metrics"].items():
        box, score = what[v]
        cells = [f"{per[c]['3d']['R40']['moderate']:.2f}" for c in classes]
        lines.append(f"| {box} | {score} | " + " | ".join(cells) + " |")

    def f(x, fmt="{:.3f}"):
        return "–" if x is None else fmt.format(x)

    lines += ["", f"Proposals with a ground truth at 3D IoU >= {_MATCH_IOU}: their mean IoU before and after "
              "refinement, the share the refiner improved, the share at IoU >= 0.7, and Spearman's rho of each "
              "score against the IoU of its own box:", "",
              "| class | proposals | IoU before | after | improved | >= 0.7 before | after | rho RPN score "
              "| rho refined score |", "|---|" + "---:|" * 8]
    for name, s in result["localisation"].items():
        if not s["proposals"]:
            lines.append(f"| {name} | 0 |" + " – |" * 7)
            continue
        lines.append(f"| {name} | {s['proposals']} | {f(s['iou_before'])} | {f(s['iou_after'])} | "
                     f"{f(s['improved'], '{:.0%}')} | {f(s['at_0.7_before'], '{:.0%}')} | "
                     f"{f(s['at_0.7_after'], '{:.0%}')} | {f(s['rank_rpn_score'], '{:.2f}')} | "
                     f"{f(s['rank_refined_score'], '{:.2f}')} |")
    return "\n".join(lines) + "\n"
