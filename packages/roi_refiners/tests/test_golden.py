"""Parity with the official APRO3D-Net ROI head: weights, inputs and outputs computed by its code."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from apro3d.roi_refiners import PoolSource, RoiFeatureEncoder, RoiFeatureEncoderConfig, from_apro3d_official
from apro3d.roi_refiners.pooling import PooledPoints
from apro3d.roi_refiners.position_encoding import point_encoding


@pytest.fixture(scope="module")
def golden(reference_dir):
    data = np.load(reference_dir / "official_rfe_small_golden.npz")
    meta = json.loads((reference_dir / "official_rfe_small_golden.json").read_text())
    return {k: torch.from_numpy(data[k]) for k in data.files}, meta


def _model(meta) -> RoiFeatureEncoder:
    sources = tuple(
        PoolSource(n, c, m)
        for n, c, m in zip(
            meta["pool_sources"], meta["source_channels"], meta["points_per_source"], strict=True
        )
    )
    d = meta["attention_dim"]
    cfg = RoiFeatureEncoderConfig(
        num_classes=meta["n_class_embeddings"],
        sources=sources,
        attention_dim=d,
        hidden_dim=int(d * meta["hidden_scale"]),
        repetitions=meta["n_repetition"],
        shared_fc=tuple(meta["shared_fc"]),
        cls_fc=tuple(meta["cls_fc"]),
        reg_fc=tuple(meta["reg_fc"]),
        position_encoding="center_and_vertices",
        auxiliary=None,
    )
    return RoiFeatureEncoder(cfg)


def _run(golden):
    arrays, meta = golden
    model = _model(meta)
    params = {k[len("param/") :]: v for k, v in arrays.items() if k.startswith("param/")}
    model.load_state_dict(from_apro3d_official(params), strict=True)
    model.eval()
    rois = arrays["input/rois"]
    pooled = {}
    for src in meta["pool_sources"]:
        xyz = arrays[f"input/pooled_xyz/{src}"]
        pooled[src] = PooledPoints(
            xyz=xyz,
            features=arrays[f"input/pooled_feat/{src}"],
            empty=torch.zeros(rois.shape[0], dtype=torch.bool),
            count=torch.full((rois.shape[0],), xyz.shape[1]),
        )
    with torch.no_grad():
        feat = model.encode(pooled, rois[:, 3:6], arrays["input/roi_labels"] - 1)
        cls, reg = model.heads(feat)
    return arrays, meta, feat, cls, reg


def _close(got, want):
    np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-5, atol=1e-6 * float(want.abs().max()))


def test_golden_roi_feature_cls_reg(golden):
    arrays, _, feat, cls, reg = _run(golden)
    _close(feat, arrays["output/roi_feature"])
    _close(cls, arrays["output/cls"][:, 0])
    _close(reg, arrays["output/reg"])
    # the regression outputs must be non-trivial for the comparison to mean anything
    assert float(arrays["output/reg"].abs().max()) > 1e-2


def test_golden_position_encoding(golden):
    arrays, meta = golden
    rois = arrays["input/rois"]
    for src in meta["pool_sources"]:
        enc = point_encoding(arrays[f"input/pooled_xyz/{src}"], rois[:, 3:6])
        _close(enc, arrays[f"output/pos_emb/{src}"])


def test_golden_fails_with_a_perturbed_weight(golden):
    """The comparison is sensitive: one changed weight breaks it."""
    arrays, meta = golden
    model = _model(meta)
    params = {k[len("param/") :]: v.clone() for k, v in arrays.items() if k.startswith("param/")}
    params["attn_stack.1.metaformer_stack.2.mixer.make_KV.weight"][40, 3] += 0.5  # a value row
    model.load_state_dict(from_apro3d_official(params))
    model.eval()
    rois = arrays["input/rois"]
    pooled = {
        s: PooledPoints(
            arrays[f"input/pooled_xyz/{s}"],
            arrays[f"input/pooled_feat/{s}"],
            torch.zeros(5, dtype=torch.bool),
            torch.ones(5, dtype=torch.int64),
        )
        for s in meta["pool_sources"]
    }
    with torch.no_grad():
        feat = model.encode(pooled, rois[:, 3:6], arrays["input/roi_labels"] - 1)
    assert not np.allclose(feat.numpy(), arrays["output/roi_feature"].numpy(), rtol=1e-5)
