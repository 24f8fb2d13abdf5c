"""`apro3d ablate` end to end on a tiny synthetic world: every experiment trains and scores each of
its rows for a couple of iterations; an interrupted run continues exactly; a wall-clock budget sizes
the schedule; two gloo processes under torchrun compose (rank 0 alone evaluates and writes)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from apro3d.app import ablation
from apro3d.app.ablation import EXPERIMENTS, run_experiment
from apro3d.app.cli import main
from apro3d.app.config import build
from apro3d.app.experiment import AppConfig

ROOT = Path(__file__).resolve().parents[1]
# a small learning rate: a few steps at the recipes' 3e-3 can leave degenerate (zero-size) proposals
# whose refined boxes overflow, which the NMS rightly refuses; the machinery is under test here
TINY = ["train.batch_size=1", "train.progress=false", "optim.lr=0.0001"]


def _log_steps(run: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()]


def _assert_all_rows_scored(report: dict, experiment: str, out: Path, world: Path, seed: int = 0) -> None:
    """Every row scored, and each cell is the official metric of the KITTI result files its run wrote
    (result files -> metrics.json -> report, none of them read from something else)."""
    from apro3d.datasets3d.kitti.metric import evaluate

    failed = {r["key"]: r["failed"][0]["error"] for r in report["rows"] if r["failed"]}
    assert not failed, f"{experiment}: rows failed: {failed}"
    assert [r["key"] for r in report["rows"]] == [m.key for m in EXPERIMENTS[experiment].methods]
    columns = report["columns"]
    classes = sorted({c["class"] for c in columns})
    for row in report["rows"]:
        assert row["n"] == 1
        run = out / experiment / row["key"] / f"seed{seed}"
        saved = json.loads((run / "metrics.json").read_text())["final"]
        rescored = evaluate(world / "training" / "label_2", run / "eval" / "final", ["000002", "000003"],
                            classes=classes)
        for col in columns:
            want = rescored[col["class"]]["3d"]["R40"][col["difficulty"]]
            assert saved[col["class"]]["3d"]["R40"][col["difficulty"]] == pytest.approx(want), (row["key"], col)
            assert row["values"][col["key"]]["mean"] == pytest.approx(want), (row["key"], col)
    for gain in report["gains"]:
        assert gain["n"] == 1, gain["label"]


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["rpn-swap", "position-encoding", "pooling"])
def test_each_experiment_end_to_end_on_a_tiny_budget(experiment, tiny_world, tmp_path):
    """Every row must train and score (rpn-swap's Part-A2 and PointRCNN rows included)."""
    report = run_experiment(experiment, root=str(tiny_world), epochs=1, seeds=[0], out=tmp_path,
                            overrides=[*TINY, "train.max_steps=2"], bn_batches=1, log=lambda *_: None)
    _assert_all_rows_scored(report, experiment, tmp_path, tiny_world)
    for m in EXPERIMENTS[experiment].methods:
        run = tmp_path / experiment / m.key / "seed0"
        assert _log_steps(run) == [1, 2]
        saved = (run / "config.yaml").read_text()
        assert f"root: {tiny_world}" in saved and "seed: 0" in saved
        assert (run / "last.pt").is_file() and not list(run.glob("epoch_*.pt"))
        metrics = json.loads((run / "metrics.json").read_text())
        assert metrics["steps"] == 2 and metrics["final"]["Car"]["3d"]["R40"]["moderate"] >= 0.0
        assert sorted(p.name for p in (run / "eval" / "final").iterdir()) == ["000002.txt", "000003.txt"]
        two_stage = m.key != "second"
        assert (metrics["first_stage"] is not None) == two_stage, m.key
        # recall scored on the real model: proposals for two-stage rows only, rates in [0, 1]
        assert metrics["recall_error"] is None and (metrics["recall"]["proposals"] is not None) == two_stage
        rates = [v for which in ("final", "proposals") if metrics["recall"][which]
                 for v in metrics["recall"][which]["all"].values()]
        assert rates and all(0.0 <= v <= 1.0 for v in rates), (m.key, rates)
        assert sum(metrics["recall"]["gt"].values()) > 0
    md = (tmp_path / experiment / "report.md").read_text()
    assert all(f"| {m.label} | 1 |" in md for m in EXPERIMENTS[experiment].methods)


@pytest.mark.slow
def test_interrupted_run_continues_exactly_and_finished_runs_are_skipped(tiny_world, tmp_path, monkeypatch):
    """`attention` with 2 epochs of 2 steps: the multi-head run is interrupted (Ctrl-C) after its first
    epoch; --resume skips the finished vector run and continues multi-head at step 3."""
    from apro3d.app.trainer import Trainer

    original = Trainer.save

    def interrupt_after_first_epoch(self, name="last.pt"):
        path = original(self, name)
        if name == "epoch_1.pt" and "multihead" in str(self.out_dir):
            raise KeyboardInterrupt
        return path

    monkeypatch.setattr(Trainer, "save", interrupt_after_first_epoch)
    kw = dict(root=str(tiny_world), epochs=2, seeds=[0], out=tmp_path, overrides=TINY, bn_batches=1,
              log=lambda *_: None)
    with pytest.raises(KeyboardInterrupt):
        run_experiment("attention", **kw)
    monkeypatch.setattr(Trainer, "save", original)
    vector, multihead = (tmp_path / "attention" / k / "seed0" for k in ("vector", "multihead"))
    assert (vector / "metrics.json").is_file() and not (multihead / "metrics.json").is_file()
    assert _log_steps(multihead) == [1, 2] and (multihead / "last.pt").is_file()
    finished = (vector / "metrics.json").stat().st_mtime_ns

    # without --resume the folder is refused (never mixed silently)
    assert main(["ablate", "attention", "--root", str(tiny_world), "--epochs", "2", "--seeds", "0",
                 "--out", str(tmp_path), *[x for s in TINY for x in ("--set", s)]]) == 2
    messages = []
    report = run_experiment("attention", resume=True, **{**kw, "log": messages.append})
    assert any("finished before, skipped" in m for m in messages)
    assert (vector / "metrics.json").stat().st_mtime_ns == finished
    assert _log_steps(multihead) == [1, 2, 3, 4]  # continued from last.pt, not restarted
    assert json.loads((multihead / "metrics.json").read_text())["steps"] == 4
    _assert_all_rows_scored(report, "attention", tmp_path, tiny_world)


@pytest.mark.slow
def test_wall_clock_budget_sizes_the_schedule_from_the_cli(tiny_world, tmp_path, capsys):
    code = main(["ablate", "attention", "--root", str(tiny_world), "--budget-minutes", "0.05", "--seeds", "3",
                 "--out", str(tmp_path), "--bn-batches", "1", *[x for s in TINY for x in ("--set", s)]])
    assert code == 0
    printed = capsys.readouterr().out
    assert "| vector attention (paper) | 1 |" in printed and "report:" in printed
    for key in ("vector", "multihead"):
        run = tmp_path / "attention" / key / "seed3"
        cfg = build(AppConfig, yaml.safe_load((run / "config.yaml").read_text()))
        assert cfg.train.max_minutes == 0.05 and cfg.train.seed == 3
        assert cfg.train.max_steps >= 2 and cfg.train.epochs == -(-cfg.train.max_steps // 2)
        steps = json.loads((run / "metrics.json").read_text())["steps"]
        assert 1 <= steps <= cfg.train.max_steps


@pytest.mark.slow
def test_torchrun_two_gloo_processes(tiny_world, tmp_path):
    """Each run trains with DDP over 2 processes (1 frame each, total batch 2); rank 0 alone logs,
    evaluates and writes the report."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29547",
         "-m", "apro3d.app", "ablate", "attention", "--root", str(tiny_world), "--epochs", "1", "--seeds", "0",
         "--out", str(tmp_path), "--bn-batches", "1", "--set", "train.batch_size=2",
         *[x for s in TINY[1:] for x in ("--set", s)]],
        capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    report = json.loads((tmp_path / "attention" / "report.json").read_text())
    _assert_all_rows_scored(report, "attention", tmp_path, tiny_world)
    for key in ("vector", "multihead"):
        run = tmp_path / "attention" / key / "seed0"
        assert _log_steps(run) == [1]  # 2 frames / (2 processes x 1) = 1 step, logged once (rank 0)
    assert out.stdout.count("# Ablation `attention`") == 1  # one table, from rank 0
    assert out.stdout.count("[1/2] vector attention (paper)") == 1


def test_experiment_names_match_the_cli():
    from apro3d.app.cli import build_parser

    choices = next(a for a in build_parser()._subparsers._group_actions[0].choices["ablate"]._actions
                   if a.dest == "experiment").choices
    assert list(choices) == list(EXPERIMENTS) == ["rpn-swap", "attention", "position-encoding", "pooling"]
    assert ablation.DATASETS == ("synthetic", "kitti")
