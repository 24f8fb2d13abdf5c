"""A checkpoint is data, never code: every way into a ``.pt`` refuses a pickle that would run a command,
and what the project itself writes loads with ``torch.load(weights_only=True)``."""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from apro3d.app.checkpoint import FORMAT, CheckpointError, load_checkpoint, save_checkpoint
from apro3d.app.cli import main

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "synthetic" / "apro3d.yaml"


class RunsACommand:
    """Unpickling this runs ``touch MARKER`` (what a hostile checkpoint would do with a real command)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


def _evil_checkpoint(path: Path, marker: Path) -> Path:
    """Shaped like an apro3d checkpoint, so that only the unpickling stands between it and a load."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": FORMAT, "architecture": "apro3d", "model": RunsACommand(marker), "config": {}}, path)
    return path


@pytest.fixture
def evil(tmp_path):
    marker = tmp_path / "PWNED"
    return _evil_checkpoint(tmp_path / "evil" / "last.pt", marker), marker


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("apro3d: error: "), err
    return err[0]


REFUSED = re.compile(r"weights-only|refus", re.IGNORECASE)


def test_the_marker_runs_under_a_full_unpickle(evil):
    # the oracle of the tests below: this file really does run its command when fully unpickled
    path, marker = evil
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_python_api_refuses_a_pickle_that_runs_code(evil):
    from apro3d.app.detector import Detector

    path, marker = evil
    with pytest.raises(CheckpointError, match=REFUSED):
        Detector.from_checkpoint(path)
    with pytest.raises(CheckpointError, match=REFUSED):
        load_checkpoint(path, architecture="apro3d")
    assert not marker.exists()


@pytest.mark.parametrize("command", ["predict", "eval", "visualize"])
def test_cli_readers_refuse_a_pickle_that_runs_code(evil, tmp_path, capsys, command):
    path, marker = evil
    points = tmp_path / "scan.bin"
    np.zeros((10, 4), np.float32).tofile(points)
    argv = {
        "predict": ["predict", "--checkpoint", str(path), str(points), "--out", str(tmp_path / "p")],
        "eval": ["eval", "--checkpoint", str(path), "--out", str(tmp_path / "e")],
        "visualize": ["visualize", "attention", "--checkpoint", str(path), "--frame", "000000",
                      "--out", str(tmp_path / "v")],
    }[command]
    assert main(argv) == 2
    assert REFUSED.search(_error_line(capsys))
    assert not marker.exists()


def test_train_resume_refuses_a_pickle_that_runs_code(evil, tiny_world, capsys):
    path, marker = evil
    sets = [f"data.root={tiny_world}", "train.batch_size=1", "train.progress=false"]
    code = main(["train", str(CONFIG), "--out", str(path.parent), "--resume",
                 *[x for s in sets for x in ("--set", s)]])
    assert code == 2
    assert REFUSED.search(_error_line(capsys))
    assert not marker.exists()


def test_convert_refuses_a_full_pickle_unless_trusted(evil, tmp_path, capsys):
    path, marker = evil
    out = tmp_path / "converted.pt"
    assert main(["convert", "--from", "openpcdet", "--config", str(CONFIG), str(path), str(out)]) == 2
    line = _error_line(capsys)
    assert "--trust-pickle" in line, line
    assert not marker.exists() and not out.exists()


def _state_from_listing(path: Path) -> dict[str, torch.Tensor]:
    """Random tensors of the shapes an official state dict listing names (``key<TAB>shape`` lines)."""
    g = torch.Generator().manual_seed(0)
    state = {}
    for line in path.read_text().splitlines():
        if line and not line.startswith("#"):
            key, shape = line.split("\t")
            dims = [int(d) for d in re.findall(r"\d+", shape)]
            state[key] = torch.tensor(7) if key.endswith("num_batches_tracked") else torch.randn(*dims, generator=g)
    return state


def test_convert_with_trust_pickle_reads_an_official_checkpoint_that_needs_it(reference_dir, tmp_path, capsys):
    # OpenPCDet's checkpoints may carry numpy objects beside the weights; they need a full unpickle,
    # which the user asks for explicitly and is warned about.
    from apro3d.app.convert import convert_checkpoint

    config = ROOT / "configs" / "kitti" / "second.yaml"
    state = _state_from_listing(reference_dir / "openpcdet_second_kitti_state_dict_shapes.txt")
    official = tmp_path / "second_7862.pth"
    torch.save({"model_state": state, "epoch": 80, "it": np.int64(123456), "version": "pcdet+0.5.2"}, official)

    with pytest.raises(ValueError, match="--trust-pickle"):
        convert_checkpoint("openpcdet", official, tmp_path / "no.pt", config=config)
    assert not (tmp_path / "no.pt").exists()

    with pytest.warns(UserWarning, match="trust"):
        out = convert_checkpoint("openpcdet", official, tmp_path / "ours.pt", config=config, trust_pickle=True)
    data = torch.load(out, weights_only=True)  # what we write is weights-only again
    assert data["architecture"] == "second" and data["converted_from"] == "openpcdet:second_7862.pth"

    # a plain state dict needs no trust at all
    torch.save({"model_state": state}, tmp_path / "plain.pth")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        convert_checkpoint("openpcdet", tmp_path / "plain.pth", tmp_path / "plain_ours.pt", config=config)


def test_save_checkpoint_refuses_what_a_weights_only_load_could_not_read(tmp_path):
    with pytest.raises(CheckpointError, match=r"model\.w.*ndarray"):
        save_checkpoint(tmp_path / "a.pt", {"architecture": "x", "model": {"w": np.zeros(3)}})
    with pytest.raises(CheckpointError, match=r"config\.seed.*int64"):
        save_checkpoint(tmp_path / "a.pt", {"architecture": "x", "model": {}, "config": {"seed": np.int64(3)}})
    assert not (tmp_path / "a.pt").exists()
    payload = {"architecture": "x", "model": {"w": torch.ones(2)}, "torch_rng": torch.get_rng_state(),
               "config": {"a": [1, 2.5, "s", None, True], "b": (0.9, 0.99)}}
    save_checkpoint(tmp_path / "a.pt", payload)
    assert torch.load(tmp_path / "a.pt", weights_only=True)["config"]["b"] == (0.9, 0.99)


def test_a_trainer_checkpoint_loads_weights_only(tmp_path):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    try:
        import _ddp_worker as w
    finally:
        sys.path.pop(0)
    from apro3d.app.optim import OptimConfig
    from apro3d.app.trainer import TrainConfig, Trainer

    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.BatchNorm1d(8), torch.nn.Linear(8, 1))
    trainer = Trainer(model, w.Data(), w.collate, w.loss_fn,
                      train=TrainConfig(epochs=1, batch_size=4, max_steps=2, progress=False),
                      optim=OptimConfig(), out_dir=tmp_path, architecture="tiny",
                      extra_state={"config": {"train": {"seed": 0}}})
    trainer.fit()
    data = torch.load(tmp_path / "last.pt", weights_only=True)
    assert data["global_step"] == 2 and set(data["optimizer"]) == {"state", "param_groups"}
