"""``apro3d train``: a config in, checkpoints and a log out."""

from __future__ import annotations

import os
from pathlib import Path

from .config import to_dict
from .experiment import (
    AppConfig,
    TrainingFrames,
    build_model,
    collate_for_model,
    ensure_synthetic,
    model_loss,
)
from .trainer import Trainer, finish_distributed

__all__ = ["make_trainer", "train"]


def make_trainer(cfg: AppConfig, out: str | os.PathLike) -> Trainer:
    ensure_synthetic(cfg.data)
    dataset = TrainingFrames(cfg)
    model = build_model(cfg.model)
    return Trainer(model, dataset, collate_for_model, model_loss, train=cfg.train, optim=cfg.optim,
                   out_dir=out, architecture=cfg.model.architecture, extra_state={"config": to_dict(cfg)})


def train(cfg: AppConfig, out: str | os.PathLike, *, resume: bool = False) -> dict:
    trainer = make_trainer(cfg, out)
    try:
        if resume:
            last = Path(out) / "last.pt"
            if not last.is_file():
                raise ValueError(f"--resume: no checkpoint {last} to resume from")
            trainer.resume(last)
        return trainer.fit()
    finally:
        finish_distributed()
