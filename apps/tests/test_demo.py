"""The demo's schedule is a number of steps (the same on every machine), not a wall-clock budget;
the trainer's progress line shows the whole schedule and its ETA."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
import torch

from apro3d.app.cli import build_parser
from apro3d.app.demo import DEMO_STEPS, demo_schedule, find_config, run_demo
from apro3d.app.experiment import load_config

WORKER = Path(__file__).with_name("_ddp_worker.py")


@pytest.fixture(scope="module")
def cfg():
    return load_config(find_config("synthetic/apro3d.yaml"))


def test_steps_give_the_same_schedule_on_a_fast_and_a_slow_machine(cfg):
    fast = demo_schedule(cfg, 96, steps=900, minutes=None, step_s=0.2)
    slow = demo_schedule(cfg, 96, steps=900, minutes=None, step_s=5.0)
    assert fast == slow
    assert fast.max_steps == 900 and fast.max_minutes is None
    assert fast.epochs == -(-900 // (96 // cfg.train.batch_size))  # whole epochs covering the steps


def test_minutes_fit_the_schedule_to_the_machine(cfg):
    fast = demo_schedule(cfg, 96, steps=None, minutes=8.0, step_s=0.5)
    slow = demo_schedule(cfg, 96, steps=None, minutes=8.0, step_s=1.0)
    assert (fast.max_steps, slow.max_steps) == (864, 432)  # 90 % of 480 s
    assert fast.max_minutes == 8.0  # the budget stays a hard stop


def test_demo_arguments_are_checked(tmp_path):
    with pytest.raises(ValueError, match="--steps and --minutes"):
        run_demo(tmp_path, 10, minutes=1.0)
    with pytest.raises(ValueError, match="--steps"):
        run_demo(tmp_path, 0)
    with pytest.raises(ValueError, match="--minutes"):
        run_demo(tmp_path, minutes=-1.0)
    args = build_parser().parse_args(["demo"])
    assert (args.steps, args.minutes) == (None, None) and DEMO_STEPS >= 1  # None: DEMO_STEPS
    assert build_parser().parse_args(["demo", "--steps", "40"]).steps == 40
    assert build_parser().parse_args(["demo", "--minutes", "3"]).minutes == 3.0
    with pytest.raises(SystemExit):
        build_parser().parse_args(["demo", "--steps", "40", "--minutes", "3"])


def test_progress_line_covers_the_schedule_with_an_eta(tmp_path, capsys):
    sys.path.insert(0, str(WORKER.parent))
    try:
        import _ddp_worker as w
    finally:
        sys.path.pop(0)
    from apro3d.app.optim import OptimConfig
    from apro3d.app.trainer import TrainConfig, Trainer

    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    trainer = Trainer(model, w.Data(), w.collate, w.loss_fn,
                      train=TrainConfig(epochs=2, batch_size=4, seed=3, progress=True),
                      optim=OptimConfig(), out_dir=tmp_path, architecture="tiny")
    trainer.fit()
    lines = [x for x in capsys.readouterr().err.split("\r") if x.strip()]
    total = trainer.total_steps
    assert len(lines) == total
    for k, line in enumerate(lines, start=1):
        m = re.search(r"\[([#-]{24})\] step (\d+)/(\d+) .* ETA (\d+):(\d\d)", line)
        assert m, line
        assert (int(m.group(2)), int(m.group(3))) == (k, total)
        assert m.group(1).count("#") == int(24 * k / total)  # the bar is the whole schedule, not an epoch
    assert lines[-1].rstrip().endswith("ETA 0:00")


def test_sigterm_during_training_ends_the_demo_with_143_before_evaluation(tmp_path, monkeypatch):
    """Before: the trainer checkpointed on SIGTERM and the demo went on to evaluate and draw."""
    import apro3d.app.demo as demo
    from apro3d.app.cli import main
    from apro3d.app.trainer import TERMINATED_EXIT_CODE

    class StoppedTrainer:
        def __init__(self, *args, **kwargs):
            pass

        def fit(self):
            return {"terminated": True, "global_step": 7, "seconds": 1.0}

    after_training = []
    monkeypatch.setattr(demo, "ensure_synthetic", lambda data: None)
    monkeypatch.setattr(demo, "TrainingFrames", lambda cfg: list(range(8)))
    monkeypatch.setattr(demo, "_seconds_per_step", lambda cfg, dataset: 0.1)
    monkeypatch.setattr(demo, "build_model", lambda model: torch.nn.Linear(1, 1))
    monkeypatch.setattr(demo, "Trainer", StoppedTrainer)
    monkeypatch.setattr(demo, "recalibrate_demo_batchnorm", lambda *a, **k: after_training.append(a))
    assert main(["demo", "--out", str(tmp_path), "--steps", "10"]) == TERMINATED_EXIT_CODE == 143
    assert after_training == []
