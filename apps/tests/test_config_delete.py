"""``_delete_: true`` in a ``_base_`` chain: a mapping replaces its base's mapping whole (mmengine)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from apro3d.app.config import ConfigError, load_yaml, merge

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _write(path, data):
    path.write_text(yaml.safe_dump(data))
    return path


def test_delete_replaces_the_base_mapping_and_never_survives(tmp_path):
    _write(tmp_path / "base.yaml", {"model": {"rpn": {"a": 1, "b": {"c": 2}},
                                              "refiner": {"pool_size": 6, "heads": {"fc": [1]}}}, "epochs": 2})
    child = _write(tmp_path / "child.yaml", {"_base_": "base.yaml", "model": {
        "refiner": {"_delete_": True, "sources": ["x"], "heads": {"dropout": 0.3}},
        "rpn": {"_delete_": False, "b": {"d": 3}}}})
    assert load_yaml(child) == {"model": {"rpn": {"a": 1, "b": {"c": 2, "d": 3}},
                                          "refiner": {"sources": ["x"], "heads": {"dropout": 0.3}}}, "epochs": 2}
    # nested _delete_ inside a replaced mapping is dropped too; a key the base lacks is simply set
    assert merge({}, {"x": {"_delete_": True, "y": {"_delete_": True, "z": 1}}}) == {"x": {"y": {"z": 1}}}


def test_delete_must_be_a_bool(tmp_path):
    _write(tmp_path / "base.yaml", {"model": {"a": 1}})
    child = _write(tmp_path / "child.yaml", {"_base_": "base.yaml", "model": {"_delete_": "yes", "b": 2}})
    with pytest.raises(ConfigError, match=r"model._delete_: expected true or false, got 'yes'"):
        load_yaml(child)


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*/*_rfe.yaml")), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_rfe_configs_inherit_their_rpn_section(path):
    """Each ``<rpn>_rfe.yaml`` names ``<rpn>.yaml`` as its base and writes no ``rpn`` section: the RPN
    it trains is the one of the recipe it swaps the refiner of."""
    raw = yaml.safe_load(path.read_text())
    assert raw["_base_"] == path.name.replace("_rfe", "")
    assert "rpn" not in raw["model"] and raw["model"]["refiner"]["_delete_"] is True
    own, base = load_yaml(path), load_yaml(path.with_name(raw["_base_"]))
    assert own["model"]["rpn"] == base["model"]["rpn"]
    assert own["model"]["architecture"] == path.stem and "sources" in own["model"]["refiner"]
