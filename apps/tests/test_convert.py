"""Whole official checkpoints load through the converters into the model our configs build."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from apro3d.app.convert import convert_checkpoint, convert_state_dict
from apro3d.app.detector import Detector
from apro3d.app.experiment import build_model, load_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _state_from_listing(path: Path, spconv1: bool = False) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    state = {}
    for line in path.read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        key, shape = line.split("\t")
        dims = [int(d) for d in re.findall(r"\d+", shape)]
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(7)
            continue
        t = torch.randn(*dims, generator=g) if dims else torch.randn((), generator=g)
        if spconv1 and len(dims) == 5:  # spconv 1.x layout (k, k, k, in, out)
            t = t.permute(1, 2, 3, 4, 0).contiguous()
        state[key] = t
    return state


@pytest.mark.parametrize("spconv1", [False, True])
def test_official_apro3d_kitti_checkpoint_loads_whole(reference_dir, tmp_path, spconv1):
    listing = reference_dir / "official_apro3d_kitti_state_dict_shapes.txt"
    state = _state_from_listing(listing, spconv1=spconv1)
    cfg = load_config(CONFIGS / "kitti" / "apro3d.yaml")
    model = build_model(cfg.model)
    assert sum(p.numel() for p in model.parameters()) == 7_740_823
    converted = convert_state_dict("apro3d-official", state, cfg)
    model.load_state_dict(converted, strict=True)
    # a sparse-conv weight came through in spconv 2.x layout (out, k, k, k, in) with its values
    w = model.state_dict()["rpn.backbone_3d.conv_input.0.weight"]
    assert tuple(w.shape) == (16, 3, 3, 3, 4)
    src = state["backbone_3d.conv_input.0.weight"]
    if spconv1:
        src = src.permute(4, 0, 1, 2, 3)
    torch.testing.assert_close(w, src)

    torch.save({"model_state": state, "epoch": 80}, tmp_path / "official.pth")
    out = convert_checkpoint("apro3d-official", tmp_path / "official.pth", tmp_path / "ours.pt",
                             config=CONFIGS / "kitti" / "apro3d.yaml")
    det = Detector.from_checkpoint(out)
    assert det.architecture == "apro3d"
    torch.testing.assert_close(det.model.state_dict()["rpn.backbone_3d.conv_input.0.weight"], w)


def test_openpcdet_second_into_an_apro3d_config_is_refused(reference_dir):
    state = _state_from_listing(reference_dir / "openpcdet_second_kitti_state_dict_shapes.txt")
    cfg = load_config(CONFIGS / "kitti" / "apro3d.yaml")
    with pytest.raises(ValueError, match="no roi_head"):
        convert_state_dict("openpcdet", state, cfg)
    second = load_config(CONFIGS / "kitti" / "second.yaml")
    model = build_model(second.model)
    model.load_state_dict(convert_state_dict("openpcdet", state, second), strict=True)
