"""``apro3d ablate``: the RPN-swap ablation and the paper's ROI Feature Encoder ablations as grids of
configs, each trained with the same budget over several seeds and scored with the KITTI metric.

An experiment is a table of methods; method ``m`` of experiment ``e`` on dataset ``d`` is the config
``configs/ablation/<d>/<e>/<m>.yaml``, which inherits the dataset's base recipe
(``configs/ablation/<d>/recipes/<architecture>.yaml``) through ``_base_`` and sets only its axis.

Every run writes under ``OUT/<experiment>/<method>/seed<k>/``:

- ``config.yaml``: the resolved config it was trained with (budget and ``train.seed`` included);
- ``train_log.jsonl``, ``last.pt`` (the trainer's; BatchNorm re-estimated before evaluation, so
  ``apro3d eval --checkpoint last.pt`` reproduces the metrics; the per-epoch checkpoints are
  removed once the run is scored);
- ``eval/<stage>/``: KITTI result files; ``metrics.json``: the val-split metrics of the full model
  (``final``) and, for two-stage models, of its RPN alone (``first_stage``);
- or ``error.json`` when the run failed (the exception and its traceback): the others go on.

``--resume`` skips runs with ``metrics.json``, continues interrupted ones from ``last.pt`` with the
config they started with, and retries failed ones from scratch. Under ``torchrun`` every run trains
with DistributedDataParallel like ``apro3d train``; rank 0 alone decides what to run, evaluates and
writes files, the other ranks wait for it at a barrier between runs.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ._io import write_text_atomic

__all__ = [
    "Method", "Gain", "Experiment", "EXPERIMENTS", "DATASETS", "config_path", "grid",
    "RunPlan", "plan_runs", "run_action", "run_experiment", "budget_overrides",
]

DATASETS = ("synthetic", "kitti")


@dataclass(frozen=True)
class Method:
    """One row of an experiment: ``key`` names its config file and run folder, ``label`` the row."""

    key: str
    label: str


@dataclass(frozen=True)
class Gain:
    """A gain row: ``minuend`` - ``subtrahend`` per seed (paired), or, with ``subtrahend`` None, the
    minuend's full model minus its own first stage (the RPN alone, from the same run)."""

    label: str
    minuend: str
    subtrahend: str | None = None


@dataclass(frozen=True)
class Experiment:
    """``axes``: the dotted config keys on which the methods differ (everything else is equal)."""

    name: str
    title: str
    axes: tuple[str, ...]
    methods: tuple[Method, ...]
    gains: tuple[Gain, ...]

    def method(self, key: str) -> Method:
        for m in self.methods:
            if m.key == key:
                return m
        raise ValueError(f"method: expected one of {[m.key for m in self.methods]}, got {key!r}")


def _rpn_alone_gains(methods: Sequence[Method]) -> tuple[Gain, ...]:
    return tuple(Gain(f"{m.label} vs its RPN alone", m.key) for m in methods)


_PE = (Method("none", "none"), Method("center", "center"),
       Method("center_and_vertices", "center_and_vertices (paper)"), Method("vertices", "vertices (ours)"))
_ATT = (Method("vector", "vector attention (paper)"), Method("multihead", "multi-head attention"))
_POOL = (Method("all_at_once", "all at once"), Method("sequential_once", "sequential, no repetition"),
         Method("sequential_repeated", "sequential, with repetition (paper)"))

#: experiment name -> its grid (the order of ``methods`` is the order of the table's rows)
EXPERIMENTS: dict[str, Experiment] = {
    "rpn-swap": Experiment(
        "rpn-swap", "The same ROI Feature Encoder on three RPNs, each against its own refinement",
        ("model",),
        (Method("second", "SECOND"), Method("apro3d", "SECOND + RFE"),
         Method("parta2", "PartA2 (own head)"), Method("parta2_rfe", "PartA2 + RFE"),
         Method("pointrcnn", "PointRCNN (own head)"), Method("pointrcnn_rfe", "PointRCNN + RFE")),
        (Gain("+ RFE vs SECOND", "apro3d", "second"),
         Gain("+ RFE vs PartA2's own head", "parta2_rfe", "parta2"),
         Gain("+ RFE vs PointRCNN's own head", "pointrcnn_rfe", "pointrcnn"),
         Gain("SECOND + RFE vs its RPN alone", "apro3d"),
         Gain("PartA2 (own head) vs its RPN alone", "parta2"),
         Gain("PartA2 + RFE vs its RPN alone", "parta2_rfe"),
         Gain("PointRCNN (own head) vs its RPN alone", "pointrcnn"),
         Gain("PointRCNN + RFE vs its RPN alone", "pointrcnn_rfe")),
    ),
    "attention": Experiment(
        "attention", "Attention type of the ROI Feature Encoder", ("model.refiner.attention",), _ATT,
        (Gain("vector vs multi-head", "vector", "multihead"), *_rpn_alone_gains(_ATT)),
    ),
    "position-encoding": Experiment(
        "position-encoding", "Position encoding of the pooled points", ("model.refiner.position_encoding",), _PE,
        (Gain("vertices (ours) vs center_and_vertices (paper)", "vertices", "center_and_vertices"),
         Gain("center_and_vertices (paper) vs none", "center_and_vertices", "none"),
         *_rpn_alone_gains(_PE)),
    ),
    "pooling": Experiment(
        "pooling", "Pooling scheme over the feature maps", ("model.refiner.scheme", "model.refiner.repetitions"),
        _POOL,
        (Gain("with vs without repetition", "sequential_repeated", "sequential_once"),
         Gain("sequential (repeated) vs all at once", "sequential_repeated", "all_at_once"),
         *_rpn_alone_gains(_POOL)),
    ),
}


def _configs_dir() -> Path:
    here = Path(__file__).resolve()
    for base in [Path.cwd(), *here.parents]:
        candidate = base / "configs" / "ablation"
        if candidate.is_dir():
            return candidate
    raise ValueError("configs/ablation not found (run from the apro3d repository)")


def config_path(experiment: str, method: str, dataset: str = "synthetic") -> Path:
    """``configs/ablation/<dataset>/<experiment>/<method>.yaml``."""
    exp = _experiment(experiment)
    exp.method(method)
    if dataset not in DATASETS:
        raise ValueError(f"dataset: expected one of {list(DATASETS)}, got {dataset!r}")
    return _configs_dir() / dataset / exp.name / f"{method}.yaml"


def grid(experiment: str, dataset: str = "synthetic") -> dict[str, Path]:
    """Method key -> config file of every row of ``experiment``."""
    exp = _experiment(experiment)
    return {m.key: config_path(exp.name, m.key, dataset) for m in exp.methods}


def _experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise ValueError(f"experiment: expected one of {list(EXPERIMENTS)}, got {name!r}")
    return EXPERIMENTS[name]


def budget_overrides(budget_minutes: float | None = None, epochs: int | None = None) -> list[str]:
    """``--set`` items for a per-run budget: ``epochs`` (the one-cycle schedule spans them) or
    wall-clock minutes (``train.max_minutes``; the schedule is then sized by a timed calibration)."""
    if budget_minutes is not None and epochs is not None:
        raise ValueError("budget: give either --budget-minutes or --epochs, not both")
    if epochs is not None:
        if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1:
            raise ValueError(f"--epochs: expected an integer >= 1, got {epochs!r}")
        return [f"train.epochs={epochs}", "train.max_steps=null", "train.max_minutes=null"]
    if budget_minutes is not None:
        if not budget_minutes > 0 or not math.isfinite(budget_minutes):
            raise ValueError(f"--budget-minutes: expected a positive number, got {budget_minutes!r}")
        return [f"train.max_minutes={float(budget_minutes)!r}"]
    return []


# --------------------------------------------------------------------------------------------------
# planning


@dataclass(frozen=True)
class RunPlan:
    """What to do with one (method, seed): ``action`` is ``skip`` (finished), ``continue``
    (interrupted: resume from its files), ``retry`` (failed before: start afresh) or ``start``."""

    method: str
    seed: int
    run_dir: Path
    action: str


def run_dir(out: str | os.PathLike, experiment: str, method: str, seed: int) -> Path:
    return Path(out) / experiment / method / f"seed{seed}"


def plan_runs(experiment: str, out: str | os.PathLike, seeds: Sequence[int], *, resume: bool) -> list[RunPlan]:
    """The runs of ``experiment``, seed by seed, each seed's in table order. Without ``resume`` any
    earlier file of these runs is an error: results are never mixed or overwritten silently."""
    exp = _experiment(experiment)
    if not seeds:
        raise ValueError("seeds: expected at least one seed, got none")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds: expected distinct seeds, got {list(seeds)}")
    plans = []
    # seed-major: a complete one-seed table comes first, the next seed's runs refine it
    for seed in seeds:
        for m in exp.methods:
            d = run_dir(out, exp.name, m.key, int(seed))
            plans.append(RunPlan(m.key, int(seed), d, run_action(d, resume=resume)))
    return plans


def run_action(d: Path, *, resume: bool) -> str:
    """What to do with the run folder ``d``: ``skip`` (it has ``metrics.json``), ``retry`` (it failed:
    ``error.json``), ``continue`` (it holds files of an interrupted run) or ``start``. Anything but
    ``start`` needs ``resume``: results are never mixed or overwritten silently."""
    if (d / "metrics.json").is_file():
        action = "skip"
    elif (d / "error.json").is_file():
        action = "retry"
    elif d.is_dir() and any(d.iterdir()):
        action = "continue"
    else:
        action = "start"
    if action != "start" and not resume:
        raise ValueError(f"--out: {d} already holds a run; pass --resume to skip finished runs and "
                         f"continue the others, or choose another --out")
    return action


# --------------------------------------------------------------------------------------------------
# running


# torch is imported inside functions: the CLI's parser reads this module's tables and stays cheap


def _group():
    """torch.distributed when a process group is up (under torchrun), else None."""
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


def _is_main() -> bool:
    dist = _group()
    return dist is None or dist.get_rank() == 0


def _write_json(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def _resolve(config: Path, *, root: str | None, budget: Sequence[str], overrides: Sequence[str], seed: int):
    from .experiment import load_config

    sets = [*([f"data.root={root}"] if root is not None else []), *budget, *overrides, f"train.seed={seed}"]
    return load_config(config, sets)


def _seconds_per_step(cfg, dataset, device, steps: int = 3) -> float:
    """Median wall time of a training step of the configured model on a throwaway copy (the first
    step, which pays for allocations and caches, is left out)."""
    import torch

    from .experiment import build_model, collate_for_model, model_loss
    from .optim import build_optimizer

    rng_state = torch.get_rng_state()
    try:
        model = build_model(cfg.model).to(device)
        model.train()
        opt = build_optimizer(model.parameters(), cfg.optim, steps)[0]  # the training run's step
        times = []
        for k in range(steps):
            idx = [(cfg.train.batch_size * k + j) % len(dataset) for j in range(cfg.train.batch_size)]
            tick = time.monotonic()
            batch = collate_for_model([dataset.get(i, np.random.default_rng(i)) for i in idx], device)
            loss = sum(model_loss(model, batch).values())
            opt.zero_grad()
            loss.backward()
            opt.step()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            times.append(time.monotonic() - tick)
    finally:
        torch.set_rng_state(rng_state)
    return float(np.median(times[1:]))


def _calibrate_schedule(cfg, log: Callable[[str], None]):
    """A wall-clock budget: time a few steps on a throwaway model and size the one-cycle schedule so
    that it completes within ``train.max_minutes`` (10 % margin; the budget also stops it hard)."""
    from .experiment import TrainingFrames
    from .trainer import distributed_context

    dataset = TrainingFrames(cfg)
    step_s = _seconds_per_step(cfg, dataset, distributed_context().device)
    steps = max(2, int(0.9 * cfg.train.max_minutes * 60.0 / step_s))
    steps_per_epoch = max(1, len(dataset) // cfg.train.batch_size)
    train = dataclasses.replace(cfg.train, max_steps=steps, epochs=-(-steps // steps_per_epoch))
    log(f"    {step_s:.2f} s per step -> a schedule of {steps} steps ({train.epochs} epochs) in "
        f"{cfg.train.max_minutes:g} min")
    return dataclasses.replace(cfg, train=train)


def _span_steps(cfg):
    """A budget in steps (``train.max_steps``): enough epochs for the whole schedule to run (the trainer
    stops at whichever of epochs and steps comes first)."""
    from .experiment import open_split

    # the trainer's dataset has one sample per training frame: count them without building it (its GT
    # database reads every frame)
    frames = len(open_split(cfg.data, cfg.data.train_split, None, box_columns=cfg.model.rpn.box_size,
                            training=True))
    steps_per_epoch = max(1, frames // cfg.train.batch_size)
    epochs = max(cfg.train.epochs, -(-cfg.train.max_steps // steps_per_epoch))
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=epochs))


def _stages(cfg) -> tuple[str, ...]:
    from .architectures import get_architecture

    return ("final", "first_stage") if get_architecture(cfg.model.architecture).two_stage else ("final",)


def _evaluate(cfg, model, run_path: Path) -> dict[str, Any]:
    from .detector import Detector
    from .evaluation import evaluate_split

    detector = Detector(cfg, model)
    out: dict[str, Any] = {"final": evaluate_split(detector, cfg.data.val_split, run_path / "eval")["final"],
                           "first_stage": None, "first_stage_error": None}
    if "first_stage" in _stages(cfg):
        try:
            out["first_stage"] = evaluate_split(detector, cfg.data.val_split, run_path / "eval",
                                                stages=("first_stage",))["first_stage"]
        except Exception as exc:  # noqa: BLE001 - the full model's numbers stand without it
            out["first_stage_error"] = f"{type(exc).__name__}: {exc}"
    from .recall import recall_split

    try:  # the proposals' and the final boxes' recall at 3D IoU 0.3 / 0.5 / 0.7
        out["recall"], out["recall_error"] = recall_split(detector, cfg.data.val_split), None
    except Exception as exc:  # noqa: BLE001 - as for the first stage
        out["recall"], out["recall_error"] = None, f"{type(exc).__name__}: {exc}"
    return out


def _on_main(fn: Callable[[], Any]) -> Any:
    """``fn()`` on rank 0 alone; its result reaches every rank, and so does its failure (rank 0
    re-raises it, the others raise a RuntimeError naming it), so that no rank waits for a peer that
    has left the run."""
    dist = _group()
    if dist is None:
        return fn()
    box: list[Any] = [None]
    error: BaseException | None = None
    if dist.get_rank() == 0:
        try:
            box = [("ok", fn())]
        except Exception as exc:  # noqa: BLE001 - re-raised below, after the peers have heard of it
            error = exc
            box = [("error", f"{type(exc).__name__}: {exc}")]
    dist.broadcast_object_list(box, src=0)
    status, value = box[0]
    if error is not None:
        raise error
    if status == "error":
        raise RuntimeError(f"rank 0 failed: {value}")
    return value


def _prepare(plan: RunPlan, config: Path, *, root: str | None, budget: Sequence[str], overrides: Sequence[str],
             log: Callable[[str], None]):
    """Rank 0: the run's config (resolved, or the saved one of an interrupted run), its data and
    ``config.yaml``."""
    from .config import build, save_yaml
    from .experiment import AppConfig, ensure_synthetic

    path = plan.run_dir
    saved = path / "config.yaml"
    if plan.action == "continue" and saved.is_file():
        log(f"    continuing from {path}")
        if not (path / "last.pt").is_file():  # killed before its first checkpoint: start it again
            for name in ("train_log.jsonl", "eval"):
                target = path / name
                shutil.rmtree(target) if target.is_dir() else target.unlink(missing_ok=True)
        return build(AppConfig, yaml.safe_load(saved.read_text()))  # the config the run started with
    cfg = _resolve(config, root=root, budget=budget, overrides=overrides, seed=plan.seed)
    ensure_synthetic(cfg.data, log=log)
    if cfg.train.max_minutes is not None and cfg.train.max_steps is None:
        cfg = _calibrate_schedule(cfg, log)
    elif cfg.train.max_steps is not None:
        cfg = _span_steps(cfg)
    save_yaml(cfg, saved)
    return cfg


def _score(plan: RunPlan, config: Path, cfg, trainer, summary: dict[str, Any], train_seconds: float, *,
           experiment: str, bn_batches: int) -> dict[str, Any]:
    """Rank 0: re-estimate BatchNorm, evaluate on val, write ``metrics.json``."""
    import torch

    from .demo import recalibrate_demo_batchnorm

    path = plan.run_dir
    bn = 0
    if bn_batches > 0:
        bn = recalibrate_demo_batchnorm(trainer.module, trainer.dataset, cfg, bn_batches)
        trainer.save()  # last.pt carries the re-estimated statistics the metrics were computed with
    tick = time.monotonic()
    metrics = _evaluate(cfg, trainer.module, path)
    record = {
        "status": "ok", "experiment": experiment, "method": plan.method, "seed": plan.seed,
        "config": str(config), "architecture": cfg.model.architecture,
        "steps": summary["global_step"], "epochs": summary["epoch"], "stopped_early": summary["stopped_early"],
        "train_seconds": train_seconds, "eval_seconds": time.monotonic() - tick, "bn_batches": bn,
        # the trainer's time over every process of the run (a resumed run's included), and the torch
        # threads of this one: their product is the run's CPU time (an upper bound)
        "train_elapsed_seconds": summary.get("elapsed_seconds"), "threads": torch.get_num_threads(),
        "train_frames": len(trainer.dataset), **metrics,
    }
    _write_json(path / "metrics.json", record)
    for stale in path.glob("epoch_*.pt"):  # last.pt holds the scored weights; 35 MB+ each otherwise
        stale.unlink()
    return record


def _run_one(plan: RunPlan, config: Path, *, experiment: str, root: str | None, budget: Sequence[str],
             overrides: Sequence[str], bn_batches: int, log: Callable[[str], None]) -> dict[str, Any]:
    """Train (every rank, DDP under torchrun) and score (rank 0) one run; the record on rank 0, {}
    on the others."""
    from .trainer import TrainingTerminated
    from .training import make_trainer

    path = plan.run_dir
    cfg = _on_main(lambda: _prepare(plan, config, root=root, budget=budget, overrides=overrides, log=log))
    started = time.monotonic()
    trainer = make_trainer(cfg, path)
    if (path / "last.pt").is_file():
        trainer.resume(path / "last.pt")  # cuts the log back to the checkpoint's step too
    summary = trainer.fit()
    train_seconds = time.monotonic() - started
    if summary["terminated"]:
        # SIGTERM: the trainer checkpointed and returned; stop the whole experiment (--resume continues)
        raise TrainingTerminated(f"during {path}")
    record = _on_main(lambda: _score(plan, config, cfg, trainer, summary, train_seconds,
                                     experiment=experiment, bn_batches=bn_batches))
    return record if _is_main() else {}


def _quiet(*_: Any) -> None:
    pass


def _clear_run(path: Path) -> None:
    """Remove a failed run's files before it starts afresh (only the run's own folder)."""
    if path.is_dir():
        shutil.rmtree(path)


def run_experiment(
    experiment: str,
    *,
    dataset: str = "synthetic",
    root: str | None = None,
    budget_minutes: float | None = None,
    epochs: int | None = None,
    seeds: Sequence[int] = (0, 1, 2),
    out: str | os.PathLike = "out/ablation",
    resume: bool = False,
    overrides: Sequence[str] = (),
    bn_batches: int = 16,
    log: Callable[[str], None] = print,
) -> dict[str, Any] | None:
    """Train and evaluate every (method, seed) of ``experiment``; return the report (rank 0) or None
    (other ranks). The report (``report.md``, ``report.json``, ``report.png``) is rewritten after every
    run, so a long experiment shows its table as it goes."""
    from .ablation_report import build_report, write_report
    from .trainer import distributed_context, finish_distributed

    exp = _experiment(experiment)
    configs = grid(exp.name, dataset)
    budget = budget_overrides(budget_minutes, epochs)
    if bn_batches < 0:
        raise ValueError(f"bn_batches: expected >= 0, got {bn_batches}")
    seeds = [int(s) for s in seeds]
    out = Path(out)
    distributed_context()  # joins the process group under torchrun; every run shares it
    if not _is_main():
        log = _quiet
    try:
        plans = _on_main(lambda: plan_runs(exp.name, out, seeds, resume=resume))
        budget_text = ("the recipe's train section" if not budget else
                       f"{epochs} epoch{'s' if epochs != 1 else ''}" if epochs is not None else
                       f"{budget_minutes:g} min wall clock")
        meta = {"dataset": dataset, "seeds": seeds, "budget": budget_text, "overrides": list(overrides),
                "bn_batches": bn_batches}
        for i, plan in enumerate(plans, 1):
            label = exp.method(plan.method).label
            if plan.action == "skip":
                log(f"[{i}/{len(plans)}] {label}, seed {plan.seed}: finished before, skipped")
                continue
            log(f"[{i}/{len(plans)}] {label}, seed {plan.seed}: {configs[plan.method]}")
            try:
                if plan.action == "retry":
                    _on_main(functools.partial(_clear_run, plan.run_dir))
                record = _run_one(plan, configs[plan.method], experiment=exp.name, root=root, budget=budget,
                                  overrides=overrides, bn_batches=bn_batches, log=log)
                if record:
                    car = record["final"].get("Car", {}).get("3d", {}).get("R40", {}).get("moderate")
                    log(f"    done: {record['steps']} steps in {record['train_seconds']:.0f} s"
                        + (f", Car moderate AP {car:.2f}" if car is not None else ""))
            except Exception as exc:  # noqa: BLE001 - a failed run is recorded; the others go on
                if _is_main():
                    _write_json(plan.run_dir / "error.json", {
                        "status": "failed", "experiment": exp.name, "method": plan.method, "seed": plan.seed,
                        "config": str(configs[plan.method]), "error": f"{type(exc).__name__}: {exc}",
                        "traceback": traceback.format_exc()})
                log(f"    FAILED: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            _on_main(lambda: write_report(out / exp.name, build_report(exp, out / exp.name, seeds, meta)))
        if not _is_main():
            return None
        report = build_report(exp, out / exp.name, seeds, meta)
        write_report(out / exp.name, report)
        return report
    finally:
        finish_distributed()
