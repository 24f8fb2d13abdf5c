"""The 27-d encoding by hand, the 27-d ≡ centre-only degeneracy, and the `vertices` option."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.roi_refiners import RoiFeatureEncoder
from apro3d.roi_refiners.pooling import PooledPoints
from apro3d.roi_refiners.position_encoding import (
    point_encoding,
    position_input_dim,
    position_mlp_input,
    roi_keypoints,
)

from .conftest import SMALL_SOURCES, small_config


def test_27d_encoding_by_hand():
    # ROI of size (4, 2, 1): half sizes (2, 1, 0.5). Point p = (1, 0.5, -0.25).
    sizes = torch.tensor([[4.0, 2.0, 1.0]])
    p = torch.tensor([[[1.0, 0.5, -0.25]]])
    kps = [
        (0, 0, 0),
        (2, -1, 0.5),
        (2, 1, 0.5),
        (2, 1, -0.5),
        (2, -1, -0.5),
        (-2, -1, 0.5),
        (-2, 1, 0.5),
        (-2, 1, -0.5),
        (-2, -1, -0.5),
    ]
    want = []
    for kx, ky, kz in kps:
        want += [1.0 - kx, 0.5 - ky, -0.25 - kz]
    np.testing.assert_allclose(point_encoding(p, sizes)[0, 0].numpy(), want)
    np.testing.assert_allclose(roi_keypoints(sizes)[0].numpy(), np.array(kps, dtype=float))
    # the 8 vertices are the box's corners: every sign combination once
    assert {tuple(np.sign(k)) for k in kps[1:]} == {
        (sx, sy, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)
    }


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_center_and_vertices_input_is_minus_p_nine_times(seed):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(3, 5, 3, generator=g, dtype=torch.float64)
    sizes = torch.rand(3, 3, generator=g, dtype=torch.float64) * 4 + 0.2
    empty = torch.zeros(3, dtype=torch.bool)
    got = position_mlp_input(pts, sizes, empty, "center_and_vertices")
    torch.testing.assert_close(got, (-pts).repeat(1, 1, 9))
    torch.testing.assert_close(position_mlp_input(pts, sizes, empty, "center"), -pts)
    torch.testing.assert_close(position_mlp_input(pts, sizes, empty, "vertices"), point_encoding(pts, sizes))
    assert position_mlp_input(pts, sizes, empty, "none") is None


def test_empty_rois_encodings():
    pts = torch.zeros(2, 4, 3)
    sizes = torch.tensor([[2.0, 2.0, 2.0], [4.0, 2.0, 1.0]])
    empty = torch.tensor([True, False])
    assert float(position_mlp_input(pts + 1, sizes, empty, "vertices")[0].abs().sum()) == 0
    assert float(position_mlp_input(pts + 1, sizes, empty, "center")[0].abs().sum()) == 0
    # as the official code: the key's own encoding 0 - k_i remains
    torch.testing.assert_close(
        position_mlp_input(pts + 1, sizes, empty, "center_and_vertices")[0, 0],
        -roi_keypoints(sizes)[0].reshape(27),
    )
    with pytest.raises(ValueError, match="position_encoding"):
        position_mlp_input(pts, sizes, empty, "corners")
    assert [position_input_dim(m) for m in ("none", "center", "center_and_vertices", "vertices")] == [
        0,
        3,
        27,
        27,
    ]


def _pooled(g, r, sizes_scale=1.0):
    out = {}
    for s in SMALL_SOURCES:
        out[s.name] = PooledPoints(
            xyz=torch.randn(r, s.num_points, 3, generator=g, dtype=torch.float64),
            features=torch.randn(r, s.num_points, s.channels, generator=g, dtype=torch.float64),
            empty=torch.zeros(r, dtype=torch.bool),
            count=torch.full((r,), s.num_points),
        )
    return out


def test_27d_model_equals_a_centre_only_model():
    """The paper's 27-d encoding is a centre-only encoding in disguise: a centre-only model whose
    first position layer is the sum of the 27-d layer's nine 3-column blocks gives the same output."""
    torch.manual_seed(0)
    m27 = (
        RoiFeatureEncoder(small_config(position_encoding="center_and_vertices", auxiliary=None))
        .double()
        .eval()
    )
    m3 = RoiFeatureEncoder(small_config(position_encoding="center", auxiliary=None)).double().eval()
    sd = m27.state_dict()
    for k, v in list(sd.items()):
        if k.endswith("position_mlp.0.weight"):
            sd[k] = v.reshape(v.shape[0], 9, 3).sum(1)
    m3.load_state_dict(sd)
    g = torch.Generator().manual_seed(1)
    pooled = _pooled(g, 4)
    sizes = torch.rand(4, 3, generator=g, dtype=torch.float64) * 3 + 0.5
    labels = torch.tensor([0, 1, 2, 0])
    with torch.no_grad():
        a = m27.encode(pooled, sizes, labels)
        b = m3.encode(pooled, sizes, labels)
        c = m27.encode(pooled, sizes * 2.0, labels)  # the ROI size does not reach the 27-d encoder
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(a, c, rtol=1e-12, atol=1e-12)


def test_vertices_mode_sees_the_roi_size():
    torch.manual_seed(0)
    m = RoiFeatureEncoder(small_config(position_encoding="vertices", auxiliary=None)).double().eval()
    g = torch.Generator().manual_seed(2)
    pooled = _pooled(g, 3)
    sizes = torch.rand(3, 3, generator=g, dtype=torch.float64) + 0.5
    labels = torch.tensor([0, 1, 2])
    with torch.no_grad():
        a = m.encode(pooled, sizes, labels)
        b = m.encode(pooled, sizes * 2.0, labels)
    assert (a - b).abs().max() > 1e-3


def test_none_mode_has_no_position_mlp():
    m = RoiFeatureEncoder(small_config(position_encoding="none", auxiliary=None))
    assert not any("position_mlp" in k for k in m.state_dict())
