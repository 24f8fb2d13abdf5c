"""The official-checkpoint converter on the real KITTI key listing and on edge cases."""

from __future__ import annotations

import re

import pytest
import torch

from apro3d.roi_refiners import RoiFeatureEncoder, RoiFeatureEncoderConfig, from_apro3d_official


def _read_shapes(path, prefix=""):
    sd = {}
    for line in path.read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        key, shape = line.split("\t")
        if not key.startswith(prefix):
            continue
        dims = [int(x) for x in re.findall(r"\d+", shape)]
        dtype = torch.int64 if key.endswith("num_batches_tracked") else torch.float32
        sd[key] = torch.randn(dims).to(dtype) if dtype == torch.float32 else torch.zeros(dims, dtype=dtype)
    return sd


def test_kitti_listing_loads_strictly_with_the_official_parameter_count(reference_dir):
    official = _read_shapes(reference_dir / "official_rfe_kitti_state_dict_shapes.txt")
    n_official = sum(
        v.numel()
        for k, v in official.items()
        if not k.endswith("num_batches_tracked") and "running_" not in k
    )
    assert n_official == 2_380_808
    model = RoiFeatureEncoder(RoiFeatureEncoderConfig(auxiliary=None))
    assert sum(p.numel() for p in model.parameters()) == 2_380_808
    converted = from_apro3d_official(official)
    model.load_state_dict(converted, strict=True)
    # values land where they should
    kv = official["attn_stack.2.metaformer_stack.1.mixer.make_KV.weight"]
    att = model.scheme.sweeps[2][1].attention
    assert torch.equal(att.key.weight, kv[:128]) and torch.equal(att.value.weight, kv[128:])
    assert torch.equal(model.heads.reg.out.weight, official["reg_layers.7.weight"][:, :, 0])
    assert torch.equal(model.heads.cls.blocks[1].norm.running_var, official["cls_layers.5.running_var"])
    assert torch.equal(model.source_projections[2].weight, official["src_dim_matcher.2.weight"])


def test_whole_model_listing_converts_roi_and_point_heads(reference_dir):
    whole = _read_shapes(reference_dir / "official_apro3d_kitti_state_dict_shapes.txt")
    converted = from_apro3d_official(whole)
    model = RoiFeatureEncoder()  # with the auxiliary point head
    model.load_state_dict(converted, strict=True)
    assert torch.equal(model.auxiliary.center[3].weight, whole["point_head.box_layers.3.weight"])
    assert torch.equal(model.auxiliary.projections[1].weight, whole["point_head.src_dim_matcher.1.weight"])


def test_all_at_once_layout(reference_dir):
    """The official all-at-once stack (``attn_stack.metaformer_stack.i``) maps onto ``scheme.stack``."""
    official = _read_shapes(reference_dir / "official_rfe_kitti_state_dict_shapes.txt")
    flat = {}
    for k, v in official.items():
        if k.startswith("attn_stack.0."):
            flat["attn_stack." + k[len("attn_stack.0.") :]] = v
        elif not k.startswith("attn_stack."):
            flat[k] = v
    model = RoiFeatureEncoder(RoiFeatureEncoderConfig(scheme="all_at_once", depth=3, auxiliary=None))
    model.load_state_dict(from_apro3d_official(flat), strict=True)
    assert torch.equal(
        model.scheme.stack[2].attention.query.weight,
        official["attn_stack.0.metaformer_stack.2.mixer.make_Q.weight"],
    )
    without_heads = {k: v for k, v in flat.items() if not k.startswith("cls_layers")}
    with pytest.raises(ValueError, match="cls_layers"):
        from_apro3d_official(without_heads)


def test_unknown_keys_raise():
    with pytest.raises(ValueError, match="unknown ROI-head key"):
        from_apro3d_official({"something_else.weight": torch.zeros(1)})
    with pytest.raises(ValueError, match="unknown whole-model key"):
        from_apro3d_official(
            {"roi_head.src_dim_matcher.0.weight": torch.zeros(2, 2), "optimizer.x": torch.zeros(1)}
        )
    with pytest.raises(ValueError, match="non-empty mapping"):
        from_apro3d_official({})
