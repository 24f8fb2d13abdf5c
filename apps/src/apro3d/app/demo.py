"""``apro3d demo``: the embedded default, end to end on a CPU.

1. generate the synthetic KITTI-format world under ``OUT/synthetic`` (once);
2. train SECOND + RFE (``configs/synthetic/apro3d.yaml``) for a fixed, seeded number of steps
   (``DEMO_STEPS`` unless ``--steps`` says otherwise), so the same command gives the same model on
   every machine and only the duration differs; a couple of timed steps on a throwaway copy of the
   model give the time estimate printed up front. ``--minutes`` instead fits the one-cycle
   schedule to a wall-clock budget (the result then depends on the machine's speed);
3. evaluate on the synthetic val split with the official KITTI metric — the refined detections and
   the RPN's own (SECOND alone, its standard post-processing) from the same run;
4. draw bird's-eye views of a few val frames (GT green, detections red);
5. evaluate and draw the committed model of the same config (``demo_model``: trained far longer
   than a demo can), when the checkout holds it.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from ._io import write_text_atomic
from .config import save_yaml, to_dict
from .detector import Detector
from .evaluation import evaluate_split
from .experiment import (
    TrainingFrames,
    build_model,
    collate_for_model,
    ensure_synthetic,
    load_config,
    model_loss,
)
from .optim import build_optimizer
from .precise_bn import recalibrate_batchnorm
from .render import render_bev
from .trainer import Trainer

__all__ = ["run_demo", "find_config", "DEMO_STEPS", "demo_schedule"]

#: The demo's training length, sized so that the whole demo (data, training, evaluation, pictures)
#: takes at most 12 minutes on a quiet 2-core CPU: about 0.53 s per step there (issue 16: 902 steps
#: in 8 minutes) is 8.0 minutes of training; everything else took 172 s of CPU time (data 65 s,
#: calibration and BatchNorm re-estimation 52 s, evaluation and pictures 55 s) in a 40-step run on
#: one thread at load average 12-16, an upper bound for a quiet machine. Estimate: <= 10.9 minutes.
DEMO_STEPS = 900


def find_config(relative: str) -> Path:
    """A shipped config (``configs/...``) from the source tree this package runs from, or the cwd."""
    here = Path(__file__).resolve()
    for base in [Path.cwd(), *here.parents]:
        candidate = base / "configs" / relative
        if candidate.is_file():
            return candidate
    raise ValueError(f"config configs/{relative} not found (run from the apro3d repository)")


def _seconds_per_step(cfg, dataset, steps: int = 3) -> float:
    """Median wall time of a training step of the configured model (on a throwaway copy)."""
    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg.model)
    model.train()
    opt = build_optimizer(model.parameters(), cfg.optim, steps)[0]  # the training run's step
    times = []
    for k in range(steps):
        idx = [(2 * k + j) % len(dataset) for j in range(cfg.train.batch_size)]
        t0 = time.monotonic()
        batch = collate_for_model([dataset.get(i, np.random.default_rng(i)) for i in idx], torch.device("cpu"))
        loss = sum(model_loss(model, batch).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.monotonic() - t0)
    return float(np.median(times[1:] if len(times) > 1 else times))


def _ap_row(res: dict, cls: str) -> str:
    ap3 = res[cls]["3d"]["R40"]
    bev = res[cls]["bev"]["R40"]
    return (f"{ap3['easy']:6.2f} {ap3['moderate']:6.2f} {ap3['hard']:6.2f}   "
            f"{bev['easy']:6.2f} {bev['moderate']:6.2f} {bev['hard']:6.2f}")


def format_demo_table(results: dict[str, dict]) -> str:
    names = {"first_stage": "SECOND alone (RPN)", "final": "SECOND + RFE"}
    lines = ["AP (R40) on the synthetic val split          3D: easy    mod   hard    BEV: easy  mod   hard"]
    classes = list(next(iter(results.values())))
    for cls in classes:
        for stage in ("first_stage", "final"):
            lines.append(f"  {cls:<11} {names[stage]:<22}       {_ap_row(results[stage], cls)}")
    return "\n".join(lines)


def recalibrate_demo_batchnorm(model, dataset, cfg, batches: int) -> int:
    """Precise BN over ``batches`` training batches (see ``precise_bn``): a short schedule leaves the
    momentum-0.01 running statistics far from the trained model's."""
    bs = cfg.train.batch_size
    n = min(batches, len(dataset) // bs)

    def gen():
        for k in range(n):
            samples = [dataset.get(k * bs + j, np.random.default_rng([cfg.train.seed, 10**6, k * bs + j]))
                       for j in range(bs)]
            yield collate_for_model(samples, torch.device("cpu"))

    return recalibrate_batchnorm(model, gen(), model_loss)


def demo_schedule(cfg, dataset_size: int, *, steps: int | None, minutes: float | None, step_s: float):
    """The training config of the demo: ``steps`` optimiser steps (a whole one-cycle schedule of that
    length, no wall-clock stop), or, with ``minutes``, as many steps as ``step_s`` seconds each fit in
    90 % of the budget, with the budget as a hard stop."""
    if minutes is not None:
        steps = max(4, int(0.9 * minutes * 60.0 / step_s))  # margin: steady steps run a little slower
    steps_per_epoch = max(1, dataset_size // cfg.train.batch_size)
    epochs = -(-steps // steps_per_epoch)
    return dataclasses.replace(cfg.train, epochs=epochs, max_steps=steps, max_minutes=minutes, log_every=1)


def draw_val_frames(detector, val, cfg, folder: Path, render_frames: int, label: str) -> list:
    """BEV pictures of the first ``render_frames`` val frames: GT green, ``label``'s detections red."""
    pcr = cfg.model.rpn.point_cloud_range
    pictures = []
    for i in range(min(render_frames, len(val))):
        frame = val[i]
        det = detector.predict(frame.points)
        pictures.append(render_bev(folder / f"{frame.frame_id}_bev.png", frame.points,
                                   gt_boxes=frame.boxes, pred_boxes=det.boxes, pred_scores=det.scores,
                                   extent=(pcr[0], pcr[1], pcr[3], pcr[4]),
                                   title=f"{frame.frame_id}: GT green, {label} red"))
    return pictures


def evaluate_committed_model(cfg, val, out: Path, render_frames: int) -> dict | None:
    """The committed long-trained model of the same config (``demo_model``), evaluated on the demo's val
    split and drawn like the demo's own; None (with a line saying why) when there is none to use."""
    from .demo_model import find_demo_model, read_provenance

    model_dir = find_demo_model()
    if model_dir is None:
        print("      (no committed model in this checkout: apps/models/synthetic_apro3d; `make demo-model` makes one)")
        return None
    detector = Detector.from_checkpoint(model_dir / "model.pt")
    if detector.config.model != cfg.model:
        print(f"      (the committed model {model_dir} is of another model config than this demo's: not shown)")
        return None
    detector.config = dataclasses.replace(detector.config, data=cfg.data)
    prov = read_provenance(model_dir)
    print(f"[+] the committed model of the same config: {prov['steps']} steps (seed {prov['seed']}, commit "
          f"{str(prov['commit'])[:12]}), evaluated on the same val split")
    results = evaluate_split(detector, cfg.data.val_split, out / "committed" / "results",
                             stages=("first_stage", "final"))
    print(format_demo_table(results))
    write_text_atomic(out / "committed" / "metrics.json", json.dumps(results, indent=2))
    pictures = draw_val_frames(detector, val, cfg, out / "committed" / "pictures", render_frames,
                               f"committed SECOND + RFE ({prov['steps']} steps)")
    return {"model_dir": str(model_dir), "provenance": prov, "results": results, "pictures": pictures}


def run_demo(out: Path, steps: int | None = None, *, minutes: float | None = None,
             config: str = "synthetic/apro3d.yaml", render_frames: int = 4, overrides: tuple[str, ...] = (),
             bn_batches: int = 24, committed_model: bool = True) -> dict:
    if steps is not None and minutes is not None:
        raise ValueError(f"--steps and --minutes: give one of them, got steps={steps} and minutes={minutes}")
    if minutes is not None and not minutes > 0:
        raise ValueError(f"--minutes: expected a positive budget, got {minutes}")
    if minutes is None:
        steps = DEMO_STEPS if steps is None else steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"--steps: expected a positive number of training steps, got {steps!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started, cpu_started = time.monotonic(), time.process_time()
    cfg = load_config(find_config(config), [f"data.root={out / 'synthetic'}", *overrides])
    print(f"[1/4] data: {cfg.data.root}")
    ensure_synthetic(cfg.data)
    dataset = TrainingFrames(cfg)
    data_s, data_cpu = time.monotonic() - started, time.process_time() - cpu_started

    length = f"{minutes:g} min" if minutes is not None else f"{steps} steps"
    print(f"[2/4] training {cfg.model.architecture} for {length} on {torch.get_num_threads()} threads "
          f"({len(dataset)} training frames, batch {cfg.train.batch_size}, seed {cfg.train.seed})")
    step_s = _seconds_per_step(cfg, dataset)
    train_cfg = demo_schedule(cfg, len(dataset), steps=steps, minutes=minutes, step_s=step_s)
    cfg = dataclasses.replace(cfg, train=train_cfg)
    estimate = train_cfg.max_steps * step_s / 60
    print(f"      {step_s:.2f} s per step (2 timed steps) -> a one-cycle schedule of {train_cfg.max_steps} steps "
          f"({train_cfg.epochs} epochs); training should take about {estimate:.0f} min on this machine as "
          f"busy as it is now")
    run_dir = out / "run"
    save_yaml(cfg, run_dir / "config.yaml")
    torch.manual_seed(cfg.train.seed)
    trainer = Trainer(build_model(cfg.model), dataset, collate_for_model, model_loss, train=cfg.train,
                      optim=cfg.optim, out_dir=run_dir, architecture=cfg.model.architecture,
                      extra_state={"config": to_dict(cfg)})
    cpu = time.process_time()
    summary = trainer.fit()
    if summary.get("terminated"):
        # a job stopped by SIGTERM ends there (exit 143 through the CLI), not in the evaluation
        from .trainer import TrainingTerminated

        raise TrainingTerminated(f"the demo's training after step {summary['global_step']}")
    train_s, train_cpu = summary["seconds"], time.process_time() - cpu
    print(f"      {summary['global_step']} steps in {train_s / 60:.1f} min")
    n_bn = recalibrate_demo_batchnorm(trainer.module, dataset, cfg, bn_batches)
    trainer.save()
    print(f"      BatchNorm statistics re-estimated on {n_bn} training batches")

    eval_started, eval_cpu = time.monotonic(), time.process_time()
    print("[3/4] evaluating on the val split (official KITTI metric, R40)")
    detector = Detector(cfg, copy.deepcopy(trainer.module))
    results = evaluate_split(detector, cfg.data.val_split, out / "results", stages=("first_stage", "final"))
    table = format_demo_table(results)
    print(table)
    write_text_atomic(out / "metrics.json", json.dumps(results, indent=2))

    print("[4/4] drawing bird's-eye views")
    from .experiment import open_split

    val = open_split(cfg.data, cfg.data.val_split, cfg.model.rpn.point_cloud_range)
    pictures = draw_val_frames(detector, val, cfg, out / "pictures", render_frames, "SECOND + RFE")
    committed = evaluate_committed_model(cfg, val, out, render_frames) if committed_model else None
    total = (time.monotonic() - started) / 60
    eval_s, eval_cpu = time.monotonic() - eval_started, time.process_time() - eval_cpu
    other_s = total * 60 - data_s - train_s - eval_s  # the timed steps, BatchNorm re-estimation
    print(f"done in {total:.1f} min. Everything is under {out}:")
    print(f"  checkpoint      {run_dir / 'last.pt'}  (apro3d eval --checkpoint ... / apro3d predict ...)")
    print(f"  training log    {run_dir / 'train_log.jsonl'}")
    print(f"  metrics         {out / 'metrics.json'}  (result files in {out / 'results'})")
    print(f"  pictures        {out / 'pictures'}  ({len(pictures)} BEV PNGs)")
    if committed is not None:
        print(f"  committed model {committed['model_dir']}  (its metrics: {out / 'committed' / 'metrics.json'})")
    return {"results": results, "summary": summary, "pictures": pictures, "minutes": total, "committed": committed,
            "seconds_per_step_estimate": step_s,
            "phase_seconds": {"data": data_s, "train": train_s, "eval_and_pictures": eval_s, "other": other_s},
            "phase_cpu_seconds": {"data": data_cpu, "train": train_cpu, "eval_and_pictures": eval_cpu,
                                  "total": time.process_time() - cpu_started}}
