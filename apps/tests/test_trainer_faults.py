"""Training runs that meet faults: SIGKILL then resume, a save cut short, SIGTERM, the umask, a disk
filling with epoch checkpoints. The tiny model of ``_ddp_worker`` keeps each case fast."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
try:
    import _ddp_worker as w
finally:
    sys.path.pop(0)

from apro3d.app.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from apro3d.app.optim import OptimConfig  # noqa: E402
from apro3d.app.trainer import TrainConfig, Trainer  # noqa: E402


def _trainer(out: Path, **train) -> Trainer:
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    cfg = TrainConfig(**{"epochs": 3, "batch_size": 4, "seed": 3, "progress": False, **train})
    return Trainer(model, w.Data(), w.collate, w.loss_fn, train=cfg, optim=OptimConfig(), out_dir=out,
                   architecture="tiny")


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]


def _worker(out: Path, *extra: str) -> list[str]:
    return [sys.executable, str(HERE / "_crash_worker.py"), str(out), *extra]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")])
    return env


@pytest.mark.slow
def test_sigkill_then_resume_logs_each_step_once_with_time_going_forward(tmp_path):
    run, full = tmp_path / "run", tmp_path / "full"
    proc = subprocess.Popen(_worker(run, "0.2"), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    log = run / "train_log.jsonl"
    deadline = time.monotonic() + 180
    try:
        # epoch 1 ends at step 8 with a checkpoint; kill during epoch 2, with steps 9.. logged after it
        while not (log.is_file() and len(log.read_text().splitlines()) >= 11):
            assert proc.poll() is None, proc.stdout.read().decode()[-2000:]
            assert time.monotonic() < deadline, "the worker did not reach step 11"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert load_checkpoint(run / "last.pt")["global_step"] == 8
    assert len(_log(run)) > 8  # the killed process logged steps that its checkpoint does not hold

    subprocess.run(_worker(run, "0", "--resume"), env=_env(), check=True, timeout=240, capture_output=True)
    records = _log(run)
    assert [r["step"] for r in records] == list(range(1, 25))
    times = [r["time"] for r in records]
    assert all(a <= b for a, b in zip(times, times[1:], strict=False)), times
    assert times[8] >= times[7] > 8 * 0.2 * 0.9  # the resumed process goes on from the checkpoint's clock

    # and the weights are those of a run that was never killed
    subprocess.run(_worker(full, "0"), env=_env(), check=True, timeout=240, capture_output=True)
    a, b = torch.load(run / "params.pt", weights_only=True), torch.load(full / "params.pt", weights_only=True)
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_resume_cuts_a_line_the_kill_left_half_written(tmp_path):
    first = _trainer(tmp_path, epochs=1)
    first.fit()
    with open(tmp_path / "train_log.jsonl", "a") as fh:
        fh.write(json.dumps({"step": 9, "loss": 1.0, "time": 99.0}) + "\n" + '{"step": 10, "lo')
    again = _trainer(tmp_path, epochs=1)
    again.resume(tmp_path / "last.pt")
    assert [r["step"] for r in _log(tmp_path)] == list(range(1, 9))


def test_stale_temp_files_of_an_interrupted_save_are_removed_on_start(tmp_path):
    stale = [tmp_path / ".last.pt.ab12cd34.tmp", tmp_path / ".epoch_3.pt.k2xq_9a0.tmp",
             tmp_path / ".train_log.jsonl.0000ffff.tmp"]
    others = [tmp_path / ".notes.txt.ab12cd34.tmp", tmp_path / ".hidden", tmp_path / "last.pt.bak"]
    for p in stale + others:
        p.write_bytes(b"x" * 1000)
    _trainer(tmp_path)
    assert [p.name for p in stale if p.exists()] == []
    assert all(p.exists() for p in others)


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o002, 0o664)])
def test_written_files_honour_the_umask(tmp_path, umask, mode):
    from apro3d.app._io import write_text_atomic
    from apro3d.datasets3d._io import write_text_atomic as dataset_write_text_atomic

    previous = os.umask(umask)
    try:
        save_checkpoint(tmp_path / "last.pt", {"architecture": "tiny", "model": {}})
        write_text_atomic(tmp_path / "config.yaml", "a: 1\n")
        dataset_write_text_atomic(tmp_path / "000001.txt", "Car 0 0 0\n")
    finally:
        os.umask(previous)
    for name in ("last.pt", "config.yaml", "000001.txt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name


def test_a_checkpoint_save_fsyncs_the_file_and_its_folder(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync

    def recording_fsync(fd):
        st = os.fstat(fd)
        synced.append(("dir" if stat.S_ISDIR(st.st_mode) else "file", st.st_ino, st.st_size))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    save_checkpoint(tmp_path / "last.pt", {"architecture": "tiny", "model": {"w": torch.ones(1000)}})
    final = (tmp_path / "last.pt").stat()
    # the file is synced with its whole content (before the rename: same inode), then the folder
    assert ("file", final.st_ino, final.st_size) in synced
    assert synced[-1] == ("dir", tmp_path.stat().st_ino, synced[-1][2])


def test_sigterm_finishes_the_step_checkpoints_and_reports_it(tmp_path):
    trainer = _trainer(tmp_path, epochs=2)

    def loss_then_sigterm(model, batch):
        if trainer.global_step == 4:
            os.kill(os.getpid(), signal.SIGTERM)  # the handler only sets a flag; the step completes
        return w.loss_fn(model, batch)

    trainer.loss_fn = loss_then_sigterm
    summary = trainer.fit()
    assert summary["terminated"] and summary["stopped_early"] and summary["global_step"] == 5
    assert load_checkpoint(tmp_path / "last.pt")["global_step"] == 5
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is handed back


def test_keep_checkpoints_keeps_the_newest_epochs_besides_last(tmp_path):
    assert TrainConfig().keep_checkpoints == 5
    _trainer(tmp_path / "default", epochs=7).fit()
    assert sorted(p.name for p in (tmp_path / "default").glob("*.pt")) == [
        "epoch_3.pt", "epoch_4.pt", "epoch_5.pt", "epoch_6.pt", "epoch_7.pt", "last.pt"]
    _trainer(tmp_path / "three", epochs=7, keep_checkpoints=3).fit()
    assert sorted(p.name for p in (tmp_path / "three").glob("*.pt")) == [
        "epoch_5.pt", "epoch_6.pt", "epoch_7.pt", "last.pt"]
    _trainer(tmp_path / "none", epochs=3, keep_checkpoints=0).fit()
    assert sorted(p.name for p in (tmp_path / "none").glob("*.pt")) == ["last.pt"]
    for bad in (-1, 2.0, "3", True):
        with pytest.raises(ValueError, match="keep_checkpoints"):
            TrainConfig(keep_checkpoints=bad)


def test_old_checkpoints_go_only_after_a_successful_save(tmp_path, monkeypatch):
    import apro3d.app.trainer as trainer_module

    real_save = trainer_module.save_checkpoint

    def disk_full_at_epoch_4(path, payload):
        if Path(path).name == "epoch_4.pt":
            raise OSError(28, "No space left on device")
        real_save(path, payload)

    monkeypatch.setattr(trainer_module, "save_checkpoint", disk_full_at_epoch_4)
    with pytest.raises(OSError, match="No space"):
        _trainer(tmp_path, epochs=6, keep_checkpoints=2).fit()
    assert sorted(p.name for p in tmp_path.glob("*.pt")) == ["epoch_2.pt", "epoch_3.pt", "last.pt"]
    assert load_checkpoint(tmp_path / "last.pt")["epoch"] == 3
