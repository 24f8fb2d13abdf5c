"""Training runs as a user meets them, on the real SECOND + RFE synthetic config: a seed that makes runs
repeatable bit for bit, an output folder that is never silently reused, and a SIGTERM that checkpoints
and says so in the exit status."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from apro3d.app.cli import main

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "synthetic" / "apro3d.yaml"


def _sets(root: Path, *extra: str) -> list[str]:
    sets = [f"data.root={root}", "train.batch_size=1", "train.progress=false",
            "model.refiner.targets.rois_per_frame=16", *extra]
    return [x for s in sets for x in ("--set", s)]


def _log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]


# --------------------------------------------------------------------------------------------------
# train.seed


def _seeded_run(root: Path, out: Path, seed: int, caller_seed: int) -> dict:
    from apro3d.app.experiment import load_config
    from apro3d.app.training import make_trainer

    cfg = load_config(CONFIG, [f"data.root={root}", "train.batch_size=1", "train.epochs=2", "train.max_steps=3",
                               "train.progress=false", f"train.seed={seed}",
                               "model.refiner.targets.rois_per_frame=16"])
    torch.manual_seed(caller_seed)  # whatever state the caller left torch in must not matter
    trainer = make_trainer(cfg, out)
    initial = {k: v.clone() for k, v in trainer.module.state_dict().items()}
    samples = []
    get = trainer.dataset.get

    def recording_get(index, rng):
        frame = get(index, rng)
        samples.append((index, hashlib.sha256(frame.points.tobytes() + frame.boxes.tobytes()).hexdigest()))
        return frame

    trainer.dataset.get = recording_get
    trainer.fit()
    log = [{k: v for k, v in r.items() if k != "time"} for r in _log(out)]
    return {"initial": initial, "final": trainer.module.state_dict(), "samples": samples, "log": log}


def _equal_states(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_the_same_seed_repeats_a_run_bit_for_bit_and_another_seed_does_not(tiny_world, tmp_path):
    a = _seeded_run(tiny_world, tmp_path / "a", seed=0, caller_seed=11)
    b = _seeded_run(tiny_world, tmp_path / "b", seed=0, caller_seed=12)
    c = _seeded_run(tiny_world, tmp_path / "c", seed=1, caller_seed=11)
    assert _equal_states(a["initial"], b["initial"]), "same train.seed, different initial weights"
    assert a["samples"] == b["samples"] and len(a["samples"]) == 3  # order and augmentation of each sample
    assert a["log"] == b["log"] and len(a["log"]) == 3  # every loss term, grad norm and lr, exactly
    assert _equal_states(a["final"], b["final"])

    assert not _equal_states(a["initial"], c["initial"])
    assert a["samples"] != c["samples"]
    assert [r["loss"] for r in a["log"]] != [r["loss"] for r in c["log"]]


# --------------------------------------------------------------------------------------------------
# one run per output folder


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("apro3d: error: "), err
    return err[-1]


def test_a_refused_resume_leaves_the_runs_config_alone(tiny_world, tmp_path, capsys):
    from apro3d.app.checkpoint import save_checkpoint

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("# the config last.pt was trained with\n")
    # no checkpoint to resume from
    assert main(["train", str(CONFIG), "--out", str(run), "--resume", *_sets(tiny_world)]) == 2
    assert "no checkpoint" in _error_line(capsys)
    assert (run / "config.yaml").read_text() == "# the config last.pt was trained with\n"
    # a checkpoint of another architecture
    save_checkpoint(run / "last.pt", {"architecture": "second", "model": {}})
    assert main(["train", str(CONFIG), "--out", str(run), "--resume", *_sets(tiny_world)]) == 2
    assert "architecture 'second'" in _error_line(capsys)
    assert (run / "config.yaml").read_text() == "# the config last.pt was trained with\n"


@pytest.mark.slow
def test_a_fresh_train_into_a_used_folder_is_refused_unless_overwrite(tiny_world, tmp_path, capsys):
    from apro3d.app.checkpoint import save_checkpoint

    run = tmp_path / "run"
    run.mkdir()
    save_checkpoint(run / "last.pt", {"architecture": "apro3d", "model": {}})
    save_checkpoint(run / "epoch_9.pt", {"architecture": "apro3d", "model": {}})
    (run / "train_log.jsonl").write_text('{"step": 1, "loss": 3.0}\n')
    (run / "config.yaml").write_text("# old\n")
    (run / "notes.txt").write_text("mine\n")
    before = {p.name: p.read_bytes() for p in run.iterdir()}

    assert main(["train", str(CONFIG), "--out", str(run), *_sets(tiny_world, "train.max_steps=1")]) == 2
    line = _error_line(capsys)
    assert "previous run" in line and "--resume" in line and "--overwrite" in line, line
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before

    with pytest.raises(SystemExit):  # argparse: the two are exclusive
        main(["train", str(CONFIG), "--out", str(run), "--resume", "--overwrite", *_sets(tiny_world)])
    capsys.readouterr()

    assert main(["train", str(CONFIG), "--out", str(run), "--overwrite", *_sets(tiny_world, "train.max_steps=1")]) == 0
    assert [r["step"] for r in _log(run)] == [1]  # the old run's log is gone, not appended to
    # epoch_9.pt went with the old run (1 step of a 2-step epoch writes no epoch checkpoint)
    assert sorted(p.name for p in run.iterdir()) == ["config.yaml", "last.pt", "notes.txt", "train_log.jsonl"]
    assert (run / "notes.txt").read_text() == "mine\n"
    assert "architecture: apro3d" in (run / "config.yaml").read_text()


# --------------------------------------------------------------------------------------------------
# SIGTERM


@pytest.mark.slow
def test_sigterm_checkpoints_and_exits_with_143(tiny_world, tmp_path):
    from apro3d.app.checkpoint import load_checkpoint

    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "apro3d.app", "train", str(CONFIG), "--out", str(run),
                             *_sets(tiny_world, "train.epochs=100")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = run / "train_log.jsonl"
    deadline = time.monotonic() + 400
    try:
        while not (log.is_file() and log.read_text().strip()):
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "no training step logged in time"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert "terminated (SIGTERM)" in err and "--resume" in err
    ckpt = load_checkpoint(run / "last.pt", architecture="apro3d")
    assert ckpt["global_step"] == len(_log(run)) >= 1
    assert os.access(run / "last.pt", os.R_OK)
