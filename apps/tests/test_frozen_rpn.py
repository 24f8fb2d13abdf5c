"""A refiner trained on a fixed RPN (``train.freeze_rpn``, ``train.init_rpn_from``): the RPN's weights
and BatchNorm statistics come out of training (and precise BN) bit-identical while the refiner learns;
an RPN is initialised from a one-stage or a two-stage checkpoint of the same RPN config, and refused,
naming the key, from one of another config."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from apro3d.app.checkpoint import save_checkpoint
from apro3d.app.config import to_dict
from apro3d.app.demo import recalibrate_demo_batchnorm
from apro3d.app.experiment import build_model, load_config
from apro3d.app.training import make_trainer

REPO = Path(__file__).resolve().parents[2]
SMALL = ["train.batch_size=1", "train.epochs=1", "train.max_steps=2", "train.progress=false"]


def _cfg(name: str, world: Path, *extra: str):
    return load_config(REPO / f"configs/synthetic/{name}.yaml", [f"data.root={world}", *SMALL, *extra])


def _snapshot(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> list[str]:
    """Keys whose tensors differ (bitwise)."""
    return [k for k in a if not torch.equal(a[k], b[k])]


def test_a_frozen_rpn_is_bit_identical_after_training_and_precise_bn_while_the_refiner_learns(tiny_world, tmp_path):
    cfg = _cfg("apro3d", tiny_world, "train.freeze_rpn=true")
    trainer = make_trainer(cfg, tmp_path / "run")
    model = trainer.module
    assert not any(p.requires_grad for p in model.rpn.parameters())
    model.train()
    norms = lambda m: [x for x in m.modules() if isinstance(x, nn.modules.batchnorm._BatchNorm)]  # noqa: E731
    assert norms(model.rpn) and not any(b.training for b in norms(model.rpn))
    assert all(b.training for b in norms(model.refiner))
    assert model.rpn.training  # the RPN itself stays in training mode: its training-time proposals
    rpn_before, refiner_before = _snapshot(model.rpn), _snapshot(model.refiner)
    summary = trainer.fit()
    assert summary["global_step"] == 2
    assert _same(rpn_before, _snapshot(model.rpn)) == []
    changed = _same(refiner_before, _snapshot(model.refiner))
    assert any(k.endswith("weight") for k in changed) and any(k.endswith("running_mean") for k in changed)
    # precise BN re-estimates the refiner's statistics and leaves the frozen RPN's alone
    refiner_trained = _snapshot(model.refiner)
    recalibrate_demo_batchnorm(model, trainer.dataset, cfg, 1)
    assert _same(rpn_before, _snapshot(model.rpn)) == []
    assert any(k.endswith("running_var") for k in _same(refiner_trained, _snapshot(model.refiner)))


def test_freezing_a_one_stage_model_is_refused_by_name(tiny_world, tmp_path):
    with pytest.raises(ValueError, match=r"train.freeze_rpn: expected a two-stage architecture .* got 'second'"):
        make_trainer(_cfg("second", tiny_world, "train.freeze_rpn=true"), tmp_path)


def _checkpoint(path: Path, cfg, seed: int) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    model = build_model(cfg.model)
    save_checkpoint(path, {"architecture": cfg.model.architecture, "config": to_dict(cfg), "model": model.state_dict()})
    return _snapshot(model)


@pytest.mark.parametrize("source", ["second", "apro3d"])
def test_the_rpn_is_initialised_from_a_one_or_two_stage_checkpoint(tiny_world, tmp_path, source):
    saved = _checkpoint(tmp_path / "src.pt", _cfg(source, tiny_world), seed=123)
    want = {k[4:]: v for k, v in saved.items() if k.startswith("rpn.")}
    assert source != "second" or len(want) == len(saved)  # a one-stage model is all RPN
    trainer = make_trainer(_cfg("apro3d", tiny_world, f"train.init_rpn_from={tmp_path / 'src.pt'}"), tmp_path / "run")
    got = _snapshot(trainer.module.rpn)
    assert sorted(got) == sorted(want) and _same(want, got) == []
    # the refiner is the seeded fresh one, not the checkpoint's
    fresh = make_trainer(_cfg("apro3d", tiny_world), tmp_path / "fresh")
    assert _same(_snapshot(fresh.module.refiner), _snapshot(trainer.module.refiner)) == []


def test_an_rpn_of_another_config_is_refused_naming_the_key(tiny_world, tmp_path):
    other = _cfg("second", tiny_world, "model.rpn.voxelizer.max_points_per_voxel=4")
    _checkpoint(tmp_path / "other.pt", other, seed=1)
    with pytest.raises(ValueError, match=r"init_rpn_from: .*other.pt: its RPN config differs from model.rpn: "
                                         r"voxelizer.max_points_per_voxel: checkpoint=4 config=5"):
        make_trainer(_cfg("apro3d", tiny_world, f"train.init_rpn_from={tmp_path / 'other.pt'}"), tmp_path / "run")
