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

__all__ = ["make_trainer", "train", "clear_run", "init_rpn"]


def make_trainer(cfg: AppConfig, out: str | os.PathLike) -> Trainer:
    ensure_synthetic(cfg.data)
    dataset = TrainingFrames(cfg)
    # the initial weights come from torch's generator: seed it before the model is built, so that
    # train.seed alone decides them (the trainer seeds it again for the model's own randomness)
    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg.model)
    if cfg.train.init_rpn_from is not None:
        init_rpn(model, cfg, cfg.train.init_rpn_from)
    if cfg.train.freeze_rpn:
        if not hasattr(model, "freeze_rpn"):
            raise ValueError(f"train.freeze_rpn: expected a two-stage architecture (an RPN and a refiner), "
                             f"got {cfg.model.architecture!r}")
        model.freeze_rpn()
    return Trainer(model, dataset, collate_for_model, model_loss, train=cfg.train, optim=cfg.optim,
                   out_dir=out, architecture=cfg.model.architecture, extra_state={"config": to_dict(cfg)})


def init_rpn(model: torch.nn.Module, cfg: AppConfig, path: str | os.PathLike) -> None:
    """Load the RPN of the apro3d checkpoint ``path`` (its ``rpn.`` weights: a one-stage model's, or a
    two-stage model's without its refiner) into ``model``'s RPN. The checkpoint's RPN config must equal
    ``cfg.model.rpn`` key by key: weights of the same shapes under another voxel size or anchor set
    would load and be silently wrong."""
    from .checkpoint import load_checkpoint
    from .demo_model import config_differences

    data = load_checkpoint(path)
    theirs = (data.get("config") or {}).get("model", {}).get("rpn")
    if theirs is None:
        raise ValueError(f"train.init_rpn_from: {path}: the checkpoint carries no config to check its RPN against")
    diff = config_differences(theirs, to_dict(cfg.model)["rpn"], allowed=frozenset(), names=("checkpoint", "config"))
    if diff:
        raise ValueError(f"train.init_rpn_from: {path}: its RPN config differs from model.rpn: {'; '.join(diff[:5])}"
                         + (f" (and {len(diff) - 5} more)" if len(diff) > 5 else ""))
    state = data["model"]
    if any(k.startswith("rpn.") for k in state):  # the RPN part (of a two-stage model: not the refiner's)
        state = {k[len("rpn."):]: v for k, v in state.items() if k.startswith("rpn.")}
    target = model.rpn if isinstance(getattr(model, "rpn", None), torch.nn.Module) else model
    try:
        target.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"train.init_rpn_from: {path}: its RPN weights do not fit model.rpn "
                         f"({str(exc).splitlines()[0]})") from None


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
