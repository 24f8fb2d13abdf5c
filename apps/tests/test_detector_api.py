"""The public entry point: ``from apro3d.app import Detector``; ``Detector.from_config`` takes a path
or a loaded config; every RPN config offers what the ``RPNConfig`` protocol says."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from apro3d.app.architectures import ARCHITECTURES, resolve

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_import_is_lazy_and_names_the_detector():
    code = ("import sys, apro3d.app as app; assert 'torch' not in sys.modules, 'torch imported'; "
            "from apro3d.app import Detector; from apro3d.app.detector import Detector as D; "
            "assert Detector is D; print('OK')")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and res.stdout.strip() == "OK", res.stdout + res.stderr


def test_from_config_takes_a_path_or_a_loaded_config():
    from apro3d.app import Detector, load_config

    path = CONFIGS / "synthetic" / "second.yaml"
    by_path = Detector.from_config(path, overrides=["model.rpn.post_processing.score_threshold=0.2"])
    loaded = Detector.from_config(load_config(path))
    assert by_path.architecture == loaded.architecture == "second"
    assert by_path.config.model.rpn.post_processing.score_threshold == 0.2
    assert loaded.config.model.rpn.post_processing.score_threshold == 0.1
    assert Detector.from_config(str(path)).config == loaded.config
    empty = by_path.predict(np.zeros((0, 4), np.float32))
    assert len(empty) == 0
    with pytest.raises(ValueError, match="config: expected an AppConfig or a YAML path, got dict"):
        Detector.from_config({})
    with pytest.raises(ValueError, match="overrides: expected none with a loaded AppConfig"):
        Detector.from_config(loaded.config, overrides=["train.epochs=1"])


@pytest.mark.parametrize("name", sorted(ARCHITECTURES))
def test_every_rpn_fulfils_the_protocol_members(name):
    from apro3d.box_ops.structures import RPN, RPNConfig

    arch = ARCHITECTURES[name]
    config_members = [n for n in vars(RPNConfig) if isinstance(vars(RPNConfig)[n], property)]
    assert sorted(config_members) == ["box_size", "class_names", "num_point_features", "point_cloud_range"]
    for member in config_members:
        assert hasattr(resolve(arch.rpn_config), member), f"{arch.rpn_config} lacks {member}"
    rpn_members = [n for n in ("feature_channels", "config", "predict") if n in RPN.__annotations__ or n in vars(RPN)]
    assert rpn_members == ["feature_channels", "config", "predict"]
    cls = resolve(arch.rpn)
    for member in ("feature_channels", "predict"):
        assert hasattr(cls, member), f"{arch.rpn} lacks {member}"
