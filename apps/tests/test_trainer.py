"""Training engine: DDP equivalence (gloo, 2 processes), exact resume, checkpoints."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

WORKER = Path(__file__).with_name("_ddp_worker.py")


def _run(args, **kw):
    out = subprocess.run(args, capture_output=True, text=True, timeout=240, **kw)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


@pytest.mark.slow
def test_ddp_two_processes_equal_single_process_with_same_total_batch(tmp_path):
    ddp, single = tmp_path / "ddp", tmp_path / "single"
    ddp.mkdir()
    single.mkdir()
    _run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
          str(WORKER), str(ddp), "8", "2"])
    _run([sys.executable, str(WORKER), str(single), "8", "2"])
    r0 = torch.load(ddp / "params_rank0.pt", weights_only=True)
    r1 = torch.load(ddp / "params_rank1.pt", weights_only=True)
    one = torch.load(single / "params_rank0.pt", weights_only=True)
    for key in r0:
        torch.testing.assert_close(r0[key], r1[key], rtol=0, atol=0)  # ranks stay identical
        torch.testing.assert_close(r0[key], one[key], rtol=1e-6, atol=1e-7)  # = one process, batch 8
    torch.manual_seed(0)
    init = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    assert not torch.equal(init.state_dict()["0.weight"], one["0.weight"]), "training did not move weights"
    # rank 0 alone wrote checkpoints and the log
    assert (ddp / "last.pt").is_file()
    lines = (ddp / "train_log.jsonl").read_text().splitlines()
    assert len(lines) == 2


def test_resume_continues_the_schedule_exactly(tmp_path):
    sys.path.insert(0, str(WORKER.parent))
    try:
        import _ddp_worker as w
    finally:
        sys.path.pop(0)
    from apro3d.app.optim import OptimConfig
    from apro3d.app.trainer import TrainConfig, Trainer

    def make(out, max_minutes=None):
        torch.manual_seed(0)
        model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
        return Trainer(model, w.Data(), w.collate, w.loss_fn,
                       train=TrainConfig(epochs=3, batch_size=4, seed=3, progress=False),
                       optim=OptimConfig(), out_dir=out, architecture="tiny")

    full = make(tmp_path / "full")
    full.fit()
    assert full.global_step == 3 * 8

    part = make(tmp_path / "part")
    part.total_steps = full.total_steps
    # interrupt during the 11th step (mid-epoch), as a SIGTERM would

    def loss_and_maybe_stop(model, batch):
        if part.global_step == 10:
            part._on_sigterm(None, None)
        return w.loss_fn(model, batch)

    part.loss_fn = loss_and_maybe_stop
    summary = part.fit()
    assert summary["stopped_early"] and part.global_step == 11 and part.step_in_epoch == 3

    again = make(tmp_path / "part")
    again.resume(tmp_path / "part" / "last.pt")
    assert (again.epoch, again.step_in_epoch, again.global_step) == (1, 3, 11)
    again.fit()
    assert again.global_step == full.global_step
    for key, value in full.module.state_dict().items():
        torch.testing.assert_close(again.module.state_dict()[key], value, rtol=0, atol=0)
    assert (tmp_path / "full" / "epoch_3.pt").is_file()


def test_resume_refuses_another_architecture(tmp_path):
    from apro3d.app.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

    save_checkpoint(tmp_path / "a.pt", {"architecture": "second", "model": {}})
    with pytest.raises(CheckpointError, match="architecture 'second', expected 'apro3d'"):
        load_checkpoint(tmp_path / "a.pt", architecture="apro3d")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")


def test_tensorboard_without_the_package_is_a_clear_error(tmp_path, monkeypatch):
    sys.path.insert(0, str(WORKER.parent))
    try:
        import _ddp_worker as w
    finally:
        sys.path.pop(0)
    import apro3d.app.trainer as trainer_module
    from apro3d.app.optim import OptimConfig
    from apro3d.app.trainer import TrainConfig, Trainer

    real_import = trainer_module.importlib.import_module

    def no_tensorboard(name, *args, **kwargs):
        if name.startswith(("torch.utils.tensorboard", "tensorboard")):
            raise ImportError("no tensorboard here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(trainer_module.importlib, "import_module", no_tensorboard)
    with pytest.raises(ValueError, match="train.tensorboard"):
        Trainer(torch.nn.Linear(4, 1), w.Data(), w.collate, w.loss_fn,
                train=TrainConfig(tensorboard=True, progress=False), optim=OptimConfig(),
                out_dir=tmp_path, architecture="tiny")
