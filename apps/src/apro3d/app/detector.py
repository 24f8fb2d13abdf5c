"""The user-facing Python API: ``Detector.from_checkpoint(path).predict(points)``."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from apro3d.box_ops.structures import Detections

from .checkpoint import load_checkpoint
from .config import build, to_dict
from .experiment import AppConfig, build_model, load_config

__all__ = ["FrameDetections", "Detector"]


@dataclass(frozen=True)
class FrameDetections:
    """Detections of one frame, numpy, with class names.

    boxes (n, 7) LiDAR ``[x, y, z, dx, dy, dz, heading]``; scores (n,); labels (n,) 0-based; names (n,).
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    names: np.ndarray

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def to_json(self) -> list[dict]:
        return [{"name": str(n), "score": float(s), "box_lidar": [float(v) for v in b[:7]]}
                for b, s, n in zip(self.boxes, self.scores, self.names, strict=True)]


class Detector:
    """A built model with its configuration; knows how to turn raw points into named detections."""

    def __init__(self, config: AppConfig, model: nn.Module | None = None) -> None:
        self.config = config
        self.model = model if model is not None else build_model(config.model)
        self.model.eval()
        self.class_names = tuple(config.data.classes)

    @property
    def architecture(self) -> str:
        return self.config.model.architecture

    @classmethod
    def from_config(cls, config: AppConfig | str | os.PathLike, overrides: Sequence[str] = ()) -> Detector:
        """An untrained detector from a loaded ``AppConfig`` or a YAML config path (its ``_base_``
        chain resolved, ``key=value`` ``overrides`` applied, as ``apro3d train`` reads it)."""
        if isinstance(config, AppConfig):
            if overrides:
                raise ValueError("overrides: expected none with a loaded AppConfig (apply them with "
                                 f"dataclasses.replace), got {list(overrides)}")
            return cls(config)
        if isinstance(config, (str, os.PathLike)):
            return cls(load_config(config, overrides))
        raise ValueError(f"config: expected an AppConfig or a YAML path, got {type(config).__name__}")

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, architecture: str | None = None) -> Detector:
        data = load_checkpoint(path, architecture=architecture)
        if "config" not in data:
            raise ValueError(f"{path}: checkpoint carries no config; it was not written by `apro3d train`")
        config = build(AppConfig, data["config"])
        detector = cls(config)
        try:
            detector.model.load_state_dict(data["model"])
        except RuntimeError as exc:
            raise ValueError(f"{Path(path)}: weights do not fit the {config.model.architecture!r} model of "
                             f"its config ({str(exc).splitlines()[0]})") from None
        return detector

    def state(self) -> dict:
        return {"architecture": self.architecture, "config": to_dict(self.config),
                "model": self.model.state_dict()}

    def _to_frame_detections(self, det: Detections) -> FrameDetections:
        labels = det.labels.detach().cpu().numpy().astype(np.int64)
        names = np.array([self.class_names[i] for i in labels], dtype=object).astype(str)
        return FrameDetections(det.boxes[:, :7].detach().cpu().numpy().astype(np.float32),
                               det.scores.detach().cpu().numpy().astype(np.float32), labels,
                               names.reshape(-1))

    @torch.no_grad()
    def predict_points(self, points: torch.Tensor, batch_size: int) -> list[FrameDetections]:
        """``points`` (N, 1 + F) with the frame index in column 0 -> detections per frame."""
        self.model.eval()
        return [self._to_frame_detections(d) for d in self.model.predict(points, batch_size)]

    @torch.no_grad()
    def predict_first_stage(self, points: torch.Tensor, batch_size: int) -> list[FrameDetections]:
        """The RPN alone with its own one-stage post-processing, for the "RPN alone" rows of a table."""
        self.model.eval()
        return [self._to_frame_detections(d) for d in self.model.rpn.predict(points, batch_size)]

    def predict(self, points: np.ndarray) -> FrameDetections:
        """One frame's points ``(N, F)`` (F = the model's point features, e.g. x, y, z, intensity)."""
        pts = np.asarray(points)
        nf = self.config.model.rpn.num_point_features
        if pts.ndim != 2 or pts.shape[1] != nf:
            raise ValueError(f"points: expected shape (N, {nf}) (x, y, z and {nf - 3} features), "
                             f"got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError("points: expected finite values, got NaN or inf")
        pcr = np.asarray(self.config.model.rpn.point_cloud_range)
        keep = np.all((pts[:, :3] >= pcr[:3]) & (pts[:, :3] < pcr[3:]), axis=1)
        pts = pts[keep].astype(np.float32)
        if len(pts) == 0:
            return FrameDetections(np.zeros((0, 7), np.float32), np.zeros(0, np.float32),
                                   np.zeros(0, np.int64), np.zeros(0, dtype=str))
        device = next(self.model.parameters()).device
        batch = torch.from_numpy(np.concatenate([np.zeros((len(pts), 1), np.float32), pts], 1)).to(device)
        return self.predict_points(batch, 1)[0]
