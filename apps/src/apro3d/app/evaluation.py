"""Run a detector over a split, write KITTI result files, score them with the official metric."""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from apro3d.datasets3d.batching import collate_frames
from apro3d.datasets3d.kitti.metric import evaluate
from apro3d.datasets3d.kitti.writer import write_results

from .detector import Detector, FrameDetections
from .experiment import open_split

__all__ = ["predict_split", "evaluate_split", "format_table", "STAGES"]

#: which detections to score: the full model, or its first stage alone
STAGES: dict[str, Callable[[Detector, torch.Tensor, int], list[FrameDetections]]] = {
    "final": Detector.predict_points,
    "first_stage": Detector.predict_first_stage,
}


def predict_split(detector: Detector, split: str, out_dirs: dict[str, Path], *, batch_size: int = 2,
                  progress: Callable[[int, int], None] | None = None) -> list[str]:
    """Write one KITTI result file per frame of ``split`` for each stage named in ``out_dirs``."""
    cfg = detector.config
    dataset = open_split(cfg.data, split, cfg.model.rpn.point_cloud_range)
    for stage, folder in out_dirs.items():
        if stage not in STAGES:
            raise ValueError(f"out_dirs: unknown stage {stage!r}, expected one of {sorted(STAGES)}")
        Path(folder).mkdir(parents=True, exist_ok=True)
    device = next(detector.model.parameters()).device
    ids = []
    for start in range(0, len(dataset), batch_size):
        frames = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        batch = collate_frames(frames).to(device)
        points = batch.points_with_batch_index()
        for stage, folder in out_dirs.items():
            dets = STAGES[stage](detector, points, batch.batch_size)
            for frame, det in zip(frames, dets, strict=True):
                write_results(folder, frame.frame_id, det.boxes, det.scores, det.names, frame.calib,
                              frame.image_shape)
        ids.extend(f.frame_id for f in frames)
        if progress is not None:
            progress(len(ids), len(dataset))
    unknown = getattr(dataset, "unknown_classes", None)
    if unknown:
        names = ", ".join(f"{n!r}: {c}" for n, c in sorted(unknown.items()))
        warnings.warn(f"split {split!r}: {sum(unknown.values())} labelled objects of unknown classes ({names}) "
                      "were not scored", stacklevel=2)
    return ids


def evaluate_split(detector: Detector, split: str, out_dir: str | os.PathLike,
                   stages: Sequence[str] = ("final",), *, batch_size: int = 2) -> dict[str, dict]:
    """Metrics per stage (``{stage: metric dict}``); result files under ``out_dir/<stage>``.

    KITTI-format data: KITTI result files and the official KITTI metric; nuScenes: a submission JSON
    (global frame) and the nuScenes detection metric (``mean_ap``, ``nd_score``, ...).
    """
    out_dir = Path(out_dir)
    if detector.config.data.kind == "nuscenes":
        return _evaluate_nuscenes(detector, split, out_dir, stages, batch_size)
    dirs = {s: out_dir / s for s in stages}
    ids = predict_split(detector, split, dirs, batch_size=batch_size)
    label_dir = Path(detector.config.data.root).expanduser() / "training" / "label_2"
    classes = [c for c in detector.class_names if c in ("Car", "Pedestrian", "Cyclist")]
    return {s: evaluate(label_dir, d, ids, classes=classes) for s, d in dirs.items()}


def _evaluate_nuscenes(detector: Detector, split: str, out_dir: Path, stages: Sequence[str],
                       batch_size: int) -> dict[str, dict]:
    from apro3d.datasets3d.nuscenes.metric import evaluate_split as nuscenes_evaluate_split
    from apro3d.datasets3d.nuscenes.writer import detections_to_global, write_submission

    cfg = detector.config
    dataset = open_split(cfg.data, split, cfg.model.rpn.point_cloud_range,
                         box_columns=cfg.model.rpn.box_size)
    device = next(detector.model.parameters()).device
    results: dict[str, dict[str, list]] = {s: {} for s in stages}
    for start in range(0, len(dataset), batch_size):
        frames = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        batch = collate_frames(frames).to(device)
        points = batch.points_with_batch_index()
        for stage in stages:
            for frame, det in zip(frames, STAGES[stage](detector, points, batch.batch_size), strict=True):
                token = frame.meta["sample_token"]
                results[stage][token] = detections_to_global(token, det.boxes, det.scores, list(det.names),
                                                              frame.meta["lidar_to_ego"], frame.meta["ego_to_global"])
    metrics = {}
    meta = {"use_lidar": True, "use_camera": False, "use_radar": False, "use_map": False, "use_external": False}
    for stage in stages:
        (out_dir / stage).mkdir(parents=True, exist_ok=True)
        write_submission(out_dir / stage / "results_nusc.json", results[stage], meta)
        metrics[stage] = nuscenes_evaluate_split(cfg.data.root, cfg.data.nuscenes.version, split, results[stage])
    return metrics


def format_table(results: dict[str, dict], metric: str = "3d", recall: str = "R40") -> str:
    """A Markdown table: one row per (stage, class), Easy / Moderate / Hard AP (KITTI), or mAP / NDS and
    per-class AP (nuScenes)."""
    if all("mean_ap" in r for r in results.values()):
        lines = ["| model | mAP | NDS |", "|---|---|---|"]
        lines += [f"| {stage} | {100 * r['mean_ap']:.2f} | {100 * r['nd_score']:.2f} |" for stage, r in results.items()]
        return "\n".join(lines)
    lines = [f"| model | class | {metric} AP {recall} easy | moderate | hard |", "|---|---|---|---|---|"]
    for stage, res in results.items():
        for cls, per in res.items():
            ap = per[metric][recall]
            lines.append(f"| {stage} | {cls} | {ap['easy']:.2f} | {ap['moderate']:.2f} | {ap['hard']:.2f} |")
    return "\n".join(lines)
