"""The demo's committed model (``apro3d.app.demo_model``): export of a finished run, the config check,
and the committed files themselves (issue 16, item 3).

Oracles: the run's own checkpoint (the exported weights are its weights, tensor for tensor), the shipped
config (``configs/synthetic/apro3d.yaml``) for the committed model's config, and the training log for its
recorded length."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from apro3d.app.checkpoint import load_checkpoint, save_checkpoint
from apro3d.app.config import save_yaml, to_dict
from apro3d.app.demo import find_config
from apro3d.app.demo_model import (
    BUDGET_KEYS,
    MAX_MODEL_BYTES,
    MODEL_DIR,
    config_differences,
    export_demo_model,
    find_demo_model,
    read_provenance,
)
from apro3d.app.detector import Detector
from apro3d.app.experiment import load_config

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def shipped():
    return load_config(find_config("synthetic/apro3d.yaml"))


def _fake_run(path: Path, cfg, steps: int = 3) -> Detector:
    """A finished run as the trainer leaves it: last.pt with optimiser state, config, log."""
    torch.manual_seed(0)
    det = Detector(cfg)
    for p in det.model.parameters():
        p.data.normal_()  # weights unlike a fresh build's, so the test sees which ones were written
    state = det.state()
    opt = {"state": {0: {"exp_avg": torch.ones(5)}}, "param_groups": [{"lr": 0.1}]}
    path.mkdir(parents=True)
    save_checkpoint(path / "last.pt", {**state, "optimizer": opt, "global_step": steps})
    save_yaml(cfg, path / "config.yaml")
    (path / "train_log.jsonl").write_text("".join(json.dumps({"step": s + 1, "loss": 1.0, "time": 2.5 * (s + 1)})
                                                  + "\n" for s in range(steps)))
    (path / "metrics.json").write_text('{"Car": {}}')
    return det


def test_export_writes_the_runs_weights_only_with_provenance(tmp_path, shipped):
    det = _fake_run(tmp_path / "run", shipped)
    prov = export_demo_model(tmp_path / "run", tmp_path / "dest", command="make demo-model", commit="abc123",
                             machine="a test")
    data = load_checkpoint(tmp_path / "dest" / "model.pt")
    assert "optimizer" not in data and data["architecture"] == shipped.model.architecture
    want = det.model.state_dict()
    assert set(data["model"]) == set(want)
    for k, v in want.items():
        assert torch.equal(data["model"][k], v), k
    loaded = Detector.from_checkpoint(tmp_path / "dest" / "model.pt")
    assert loaded.config == shipped
    assert prov == read_provenance(tmp_path / "dest")
    assert (prov["command"], prov["commit"], prov["steps"], prov["train_seconds"]) == (
        "make demo-model", "abc123", 3, 7.5)
    assert prov["model_bytes"] == (tmp_path / "dest" / "model.pt").stat().st_size
    for name in ("train_log.jsonl", "metrics.json"):
        assert (tmp_path / "dest" / name).read_bytes() == (tmp_path / "run" / name).read_bytes()
    assert load_config(tmp_path / "dest" / "config.yaml") == shipped
    # a run made in another folder is recorded with the data folder the command names
    export_demo_model(tmp_path / "run", tmp_path / "dest2", command="x", data_root="data/elsewhere")
    moved = Detector.from_checkpoint(tmp_path / "dest2" / "model.pt").config
    assert moved.data.root == "data/elsewhere" and load_config(tmp_path / "dest2" / "config.yaml") == moved
    assert find_demo_model(tmp_path) is None  # dest is not at MODEL_DIR under tmp_path
    (tmp_path / MODEL_DIR).parent.mkdir(parents=True)
    (tmp_path / "dest").rename(tmp_path / MODEL_DIR)
    assert find_demo_model(tmp_path) == tmp_path / MODEL_DIR


def test_export_refuses_an_unfinished_run_or_foreign_weights(tmp_path, shipped):
    _fake_run(tmp_path / "run", shipped)
    (tmp_path / "run" / "train_log.jsonl").unlink()
    with pytest.raises(ValueError, match="run_dir: expected a finished training run holding train_log.jsonl"):
        export_demo_model(tmp_path / "run", tmp_path / "dest", command="x")
    _fake_run(tmp_path / "run2", shipped)
    data = load_checkpoint(tmp_path / "run2" / "last.pt")
    data["model"].pop(next(iter(data["model"])))
    save_checkpoint(tmp_path / "run2" / "last.pt", {k: v for k, v in data.items() if k != "format"})
    with pytest.raises(ValueError, match="weights do not fit"):
        export_demo_model(tmp_path / "run2", tmp_path / "dest", command="x")
    assert not (tmp_path / "dest" / "model.pt").exists()


def test_config_differences_by_hand():
    a = {"model": {"x": 1, "y": [1, 2]}, "train": {"max_steps": 10, "seed": 0}}
    assert config_differences(a, {"model": {"x": 1, "y": (1, 2)}, "train": {"max_steps": 99, "seed": 0}}) == []
    got = config_differences(a, {"model": {"x": 2, "y": [1, 2]}, "train": {"seed": 1}})
    assert got == ["model.x: trained=1 shipped=2", "train.seed: trained=0 shipped=1"]
    assert config_differences({"model": {"z": 1}}, {"model": {}}) == ["model.z: trained=1 shipped='<absent>'"]
    assert "train.max_steps" in BUDGET_KEYS and "train.seed" not in BUDGET_KEYS


# ------------------------------------------------------------------------------------------------
# the committed files


def test_the_committed_model_is_of_the_shipped_config_and_loads(shipped):
    model_dir = REPO / MODEL_DIR
    assert (model_dir / "model.pt").is_file(), f"{MODEL_DIR}/model.pt is missing (`make demo-model` makes it)"
    size = (model_dir / "model.pt").stat().st_size
    assert size <= MAX_MODEL_BYTES
    det = Detector.from_checkpoint(model_dir / "model.pt")  # strict: every weight fits the model
    assert "optimizer" not in load_checkpoint(model_dir / "model.pt")
    # every key that decides the model, its training recipe and its world matches the shipped config,
    # apart from the run's length and the data folder (BUDGET_KEYS)
    assert config_differences(to_dict(det.config), to_dict(shipped)) == []
    prov = read_provenance(model_dir)
    assert prov["command"].startswith("apro3d curves configs/synthetic/apro3d.yaml") or \
        prov["command"].startswith("make demo-model")
    assert len(prov["commit"]) == 40 and all(c in "0123456789abcdef" for c in prov["commit"])
    assert prov["model_bytes"] == size and prov["seed"] == det.config.train.seed
    log = [json.loads(x) for x in (model_dir / "train_log.jsonl").read_text().splitlines() if x.strip()]
    assert log[-1]["step"] == prov["steps"] == det.config.train.max_steps
    assert load_config(model_dir / "config.yaml") == det.config
    metrics = json.loads((model_dir / "metrics.json").read_text())
    assert metrics["steps"] == prov["steps"] and "Car" in metrics["final"]
