"""The RFE multiply-add count against counts done by hand on tiny configs."""

from __future__ import annotations

import pytest

from apro3d.roi_refiners import PoolSource, RoiFeatureEncoderConfig
from apro3d.roi_refiners.flops import rfe_forward_macs

TINY = dict(
    sources=(PoolSource("a", 2, 3), PoolSource("b", 4, 5)),
    attention_dim=4,
    hidden_dim=8,
    shared_fc=(6,),
    cls_fc=(5,),
    reg_fc=(5,),
    auxiliary=None,
)


def test_vector_sequential_by_hand():
    cfg = RoiFeatureEncoderConfig(repetitions=1, position_encoding="center_and_vertices", **TINY)
    got = rfe_forward_macs(cfg, 1)
    # d = 4, hidden 8, position input 27; source a: 3 points of 2 channels, b: 5 points of 4
    assert got["projections"] == 3 * 2 * 4 + 5 * 4 * 4  # 104
    assert got["query"] == 2 * 16  # one module per source
    assert got["keys_values"] == 3 * 2 * 16 + 5 * 2 * 16  # 256
    assert got["position"] == 3 * (27 * 8 + 8 * 4) + 5 * (27 * 8 + 8 * 4)  # 1984
    assert got["weight_mlp"] == 3 * (4 * 8 + 8 * 4) + 5 * (4 * 8 + 8 * 4)  # 512
    assert got["attention"] == 3 * 4 + 5 * 4
    assert got["mlp"] == 2 * (4 * 8 + 8 * 4)
    assert got["heads"] == 4 * 6 + (6 * 5 + 5 * 1) + (6 * 5 + 5 * 7)  # 124
    assert got["total"] == 3172
    assert rfe_forward_macs(cfg, 10)["total"] == 31720
    two = RoiFeatureEncoderConfig(repetitions=2, position_encoding="center_and_vertices", **TINY)
    assert rfe_forward_macs(two, 1)["total"] == 3172 + (3172 - 104 - 124)


def test_multihead_all_at_once_without_position_by_hand():
    cfg = RoiFeatureEncoderConfig(
        attention="multihead", heads=2, scheme="all_at_once", depth=2, position_encoding="none", **TINY
    )
    got = rfe_forward_macs(cfg, 1)
    # every module sees all 8 points (already projected once per source)
    assert got["keys_values"] == 2 * (8 * 2 * 16)
    assert got["attention"] == 2 * (8 * 4 + 8 * 4)
    assert got["position"] == 0 and got["weight_mlp"] == 0
    assert got["total"] == 104 + 2 * 16 + 512 + 128 + 2 * 64 + 124
    with pytest.raises(ValueError, match="num_rois"):
        rfe_forward_macs(cfg, -1)
