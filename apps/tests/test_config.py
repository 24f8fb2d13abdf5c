"""Strict config loading: inheritance, overrides, typed validation with key paths."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest
import yaml

from apro3d.app.config import MAX_BASE_DEPTH, ConfigError, apply_overrides, build, load_yaml, save_yaml, to_dict
from apro3d.app.trainer import TrainConfig


@dataclass(frozen=True)
class Optim:
    lr: float = 0.01
    betas: tuple[float, float] = (0.95, 0.85)


@dataclass(frozen=True)
class Model:
    name: Literal["second", "apro3d"]
    classes: tuple[str, ...] = ("Car",)
    layers: list[int] = field(default_factory=lambda: [5, 5])


@dataclass(frozen=True)
class Root:
    model: Model
    optim: Optim = Optim()
    epochs: int = 1
    tag: str | None = None
    flag: bool = False


def _write(path, data):
    path.write_text(yaml.safe_dump(data))
    return path


def test_base_inheritance_merges_mappings_and_replaces_lists(tmp_path):
    _write(tmp_path / "base.yaml", {"model": {"name": "second", "layers": [1, 2, 3], "classes": ["Car"]},
                                    "optim": {"lr": 0.1}, "epochs": 3})
    child = _write(tmp_path / "child.yaml", {"_base_": "base.yaml", "model": {"layers": [7]},
                                             "optim": {"betas": [0.9, 0.8]}})
    data = load_yaml(child)
    assert data == {"model": {"name": "second", "layers": [7], "classes": ["Car"]},
                    "optim": {"lr": 0.1, "betas": [0.9, 0.8]}, "epochs": 3}
    cfg = build(Root, data)
    assert cfg.model.layers == [7] and cfg.optim == Optim(lr=0.1, betas=(0.9, 0.8)) and cfg.epochs == 3


def test_base_chains_merge_nearest_file_last(tmp_path):
    _write(tmp_path / "a.yaml", {"epochs": 1, "model": {"name": "a", "layers": [1, 2]}, "optim": {"lr": 1.0}})
    (tmp_path / "sub").mkdir()
    _write(tmp_path / "sub" / "b.yaml", {"_base_": "../a.yaml", "model": {"name": "b"}, "optim": {"lr": 2.0}})
    c = _write(tmp_path / "sub" / "c.yaml", {"_base_": "b.yaml", "optim": {"lr": 3.0}, "epochs": 4})
    # each level resolves its _base_ relative to itself; later files override earlier ones
    assert load_yaml(c) == {"epochs": 4, "model": {"name": "b", "layers": [1, 2]}, "optim": {"lr": 3.0}}


def test_base_cycles_and_runaway_chains_are_errors(tmp_path):
    _write(tmp_path / "a.yaml", {"_base_": "c.yaml"})
    _write(tmp_path / "b.yaml", {"_base_": "a.yaml"})
    c = _write(tmp_path / "c.yaml", {"_base_": "b.yaml"})
    with pytest.raises(ConfigError, match="cycle: .*c.yaml -> .*b.yaml -> .*a.yaml -> .*c.yaml"):
        load_yaml(c)
    _write(tmp_path / "self.yaml", {"_base_": "self.yaml"})
    with pytest.raises(ConfigError, match="cycle"):
        load_yaml(tmp_path / "self.yaml")
    _write(tmp_path / "l0.yaml", {"epochs": 1})
    for i in range(1, MAX_BASE_DEPTH + 2):
        _write(tmp_path / f"l{i}.yaml", {"_base_": f"l{i - 1}.yaml"})
    assert load_yaml(tmp_path / f"l{MAX_BASE_DEPTH}.yaml") == {"epochs": 1}
    with pytest.raises(ConfigError, match=f"more than {MAX_BASE_DEPTH} levels"):
        load_yaml(tmp_path / f"l{MAX_BASE_DEPTH + 1}.yaml")


def test_unknown_key_names_its_path():
    with pytest.raises(ConfigError, match=r"model\.'?depth"):
        build(Root, {"model": {"name": "second", "depth": 3}})
    with pytest.raises(ConfigError, match="unknown key 'epoch'"):
        build(Root, {"model": {"name": "second"}, "epoch": 3})


def test_missing_and_mistyped_keys():
    with pytest.raises(ConfigError, match="missing key 'model'"):
        build(Root, {})
    with pytest.raises(ConfigError, match="missing key 'model.name'"):
        build(Root, {"model": {}})
    with pytest.raises(ConfigError, match=r"epochs: expected an integer, got 1\.5"):
        build(Root, {"model": {"name": "second"}, "epochs": 1.5})
    with pytest.raises(ConfigError, match=r"model\.name: expected one of"):
        build(Root, {"model": {"name": "pointpillars"}})
    with pytest.raises(ConfigError, match=r"optim\.betas: expected a list of 2 items"):
        build(Root, {"model": {"name": "second"}, "optim": {"betas": [1.0]}})
    with pytest.raises(ConfigError, match=r"model\.layers\[1\]: expected an integer"):
        build(Root, {"model": {"name": "second", "layers": [1, "x"]}})
    with pytest.raises(ConfigError, match="flag: expected true or false"):
        build(Root, {"model": {"name": "second"}, "flag": 1})


def test_overrides_are_typed_and_must_exist():
    data = {"model": {"name": "second"}, "optim": {"lr": 0.01}, "epochs": 1}
    out = apply_overrides(data, ["optim.lr=0.5", "epochs=4", "model.name=apro3d"])
    assert out["optim"]["lr"] == 0.5 and out["epochs"] == 4 and data["optim"]["lr"] == 0.01
    assert build(Root, out).model.name == "apro3d"
    with pytest.raises(ConfigError, match="unknown key 'optim.momentum'"):
        apply_overrides(data, ["optim.momentum=0.9"])
    with pytest.raises(ConfigError, match="expected key=value"):
        apply_overrides(data, ["epochs"])


def test_round_trip_through_yaml(tmp_path):
    cfg = build(Root, {"model": {"name": "apro3d", "classes": ["Car", "Cyclist"]}, "tag": "x"})
    save_yaml(cfg, tmp_path / "out" / "resolved.yaml")
    again = build(Root, load_yaml(tmp_path / "out" / "resolved.yaml"))
    assert again == cfg
    assert to_dict(cfg)["model"]["classes"] == ["Car", "Cyclist"]
    assert not list((tmp_path / "out").glob("*.tmp"))


def test_a_duplicate_key_is_an_error_naming_its_path_and_lines(tmp_path):
    # PyYAML keeps the last of two equal keys without a word; a config must not change meaning that way
    dup = tmp_path / "dup.yaml"
    dup.write_text("model:\n  name: second\n  layers: [1]\n  name: apro3d\nepochs: 1\n")
    with pytest.raises(ConfigError, match=r"dup\.yaml: model\.name: duplicate key \(line 4, first given on line 2\)"):
        load_yaml(dup)
    top = tmp_path / "top.yaml"
    top.write_text("epochs: 1\nmodel: {name: second}\nepochs: 2\n")
    with pytest.raises(ConfigError, match=r"top\.yaml: epochs: duplicate key \(line 3"):
        load_yaml(top)
    # the same key in two different mappings is no duplicate
    ok = tmp_path / "ok.yaml"
    ok.write_text("model: {name: second}\noptim: {lr: 0.1}\nother: [{name: a}, {name: b}]\n")
    assert load_yaml(ok)["other"] == [{"name": "a"}, {"name": "b"}]


@dataclass(frozen=True)
class WithTrain:
    train: TrainConfig = TrainConfig()


@pytest.mark.parametrize(("key", "value", "message"), [
    ("max_steps", 0, r"train\.max_steps: expected >= 1"),
    ("max_steps", -3, r"train\.max_steps: expected >= 1"),
    ("max_minutes", float("nan"), r"train\.max_minutes: expected a finite number > 0.*got nan"),
    ("max_minutes", -1.0, r"train\.max_minutes: expected a finite number > 0.*got -1\.0"),
    ("max_minutes", 0, r"train\.max_minutes: expected a finite number > 0"),
    ("max_minutes", float("inf"), r"train\.max_minutes: expected a finite number > 0"),
    ("log_every", 0, r"train\.log_every: expected >= 1"),
])
def test_train_section_values_that_cannot_run_are_errors_at_load(key, value, message):
    """Before: max_steps 0 trained nothing, a NaN budget never stopped, log_every 0 raised
    ZeroDivisionError after a whole training step."""
    assert build(WithTrain, {"train": {key: 1}}).train == TrainConfig(**{key: 1})
    with pytest.raises(ConfigError, match=message):
        build(WithTrain, {"train": {key: value}})
