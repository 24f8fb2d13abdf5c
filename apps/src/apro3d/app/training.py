"""``apro3d train``: a config in, checkpoints and a log out.

An output folder holds one run. A fresh ``train`` refuses a folder that already holds one (``last.pt``
or ``train_log.jsonl``) unless told ``resume`` (continue it) or ``overwrite`` (delete its files first);
``config.yaml`` is written only once the run is known to go ahead, so a refused resume leaves the
folder as it was.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import torch

from .config import save_yaml, to_dict
from .experiment import (
    AppConfig,
    TrainingFrames,
    build_model,
    collate_for_model,
    ensure_synthetic,
    model_loss,
)
from .trainer import Trainer, distributed_context, finish_distributed, is_run_file

__all__ = ["make_trainer", "train", "clear_run"]


def make_trainer(cfg: AppConfig, out: str | os.PathLike) -> Trainer:
    ensure_synthetic(cfg.data)
    dataset = TrainingFrames(cfg)
    # the initial weights come from torch's generator: seed it before the model is built, so that
    # train.seed alone decides them (the trainer seeds it again for the model's own randomness)
    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg.model)
    return Trainer(model, dataset, collate_for_model, model_loss, train=cfg.train, optim=cfg.optim,
                   out_dir=out, architecture=cfg.model.architecture, extra_state={"config": to_dict(cfg)})


def clear_run(out: str | os.PathLike) -> list[Path]:
    """Delete what a training run wrote into ``out`` (checkpoints, log, config, tensorboard events);
    other files stay. Returns what was removed."""
    out = Path(out)
    removed = []
    if not out.is_dir():
        return removed
    for entry in sorted(out.iterdir()):
        if entry.is_file() and is_run_file(entry.name):
            entry.unlink()
            removed.append(entry)
        elif entry.name == "tensorboard" and entry.is_dir():
            shutil.rmtree(entry)
            removed.append(entry)
    return removed


def _previous_run(out: Path) -> list[str]:
    return [name for name in ("last.pt", "train_log.jsonl") if (out / name).exists()]


def train(cfg: AppConfig, out: str | os.PathLike, *, resume: bool = False, overwrite: bool = False) -> dict:
    """Train ``cfg`` into ``out``: fresh (``out`` must hold no run), ``resume`` (continue ``out/last.pt``)
    or ``overwrite`` (delete the run in ``out`` first). Returns the trainer's summary."""
    out = Path(out)
    try:
        if resume and overwrite:
            raise ValueError("--resume and --overwrite: expected one of them, got both (resume continues the "
                             "run in --out, overwrite deletes it)")
        ctx = distributed_context()
        previous = _previous_run(out)
        if previous and not (resume or overwrite):
            raise ValueError(f"--out {out}: holds a previous run ({', '.join(previous)}); add --resume to "
                             f"continue it or --overwrite to delete it and start afresh")
        last = out / "last.pt"
        if resume and not last.is_file():
            raise ValueError(f"--resume: no checkpoint {last} to resume from")
        if overwrite and ctx.is_main:
            clear_run(out)
        trainer = make_trainer(cfg, out)
        if resume:
            trainer.resume(last)
        if ctx.is_main:
            save_yaml(cfg, out / "config.yaml")
        return trainer.fit()
    finally:
        finish_distributed()
