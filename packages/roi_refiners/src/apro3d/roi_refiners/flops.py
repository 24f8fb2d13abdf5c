"""Multiply-add count of the RFE's forward, from the module shapes.

The count is that of the model as defined (the dense (R, M) pooled layout, as the official code
computes it): the linear layers and the attention's products and weighted sums. BatchNorm,
activations, softmax and pooling are not multiply-adds of that kind and are left out; so is the
auxiliary point head (training only, per feature-map point, not per ROI). The implementation may do
fewer (it skips the repeats of cyclically pooled points), so a rate computed from this count is the
rate of the model's work, not of the arithmetic units.
"""

from __future__ import annotations

from .position_encoding import position_input_dim
from .roi_feature_encoder import RoiFeatureEncoderConfig

__all__ = ["rfe_forward_macs"]


def rfe_forward_macs(config: RoiFeatureEncoderConfig, num_rois: int) -> dict[str, int]:
    """Multiply-adds of ``encode`` + ``heads`` for ``num_rois`` ROIs, by part and ``total``.

    Parts: ``projections`` (pooled features to d_a), ``query``, ``keys_values``, ``position`` (the
    position MLP ζ), ``weight_mlp`` (γ, vector attention), ``attention`` (logits of multi-head and
    the weighted sums), ``mlp`` (the modules' MLPs), ``heads``.
    """
    if num_rois < 0:
        raise ValueError(f"num_rois: expected >= 0, got {num_rois}")
    cfg = config
    d, h = cfg.attention_dim, cfg.hidden_dim
    dp = position_input_dim(cfg.position_encoding)
    points = {s.name: s.num_points for s in cfg.sources}
    if cfg.scheme == "sequential":
        visits = [points[s.name] for s in cfg.sources] * cfg.repetitions
    else:
        visits = [sum(points.values())] * cfg.depth
    parts = dict.fromkeys(
        ("projections", "query", "keys_values", "position", "weight_mlp", "attention", "mlp", "heads"), 0
    )
    parts["projections"] = sum(s.num_points * s.channels * d for s in cfg.sources)
    for m in visits:
        parts["query"] += d * d
        parts["keys_values"] += 2 * m * d * d
        if dp:
            parts["position"] += m * (dp * h + h * d)
        if cfg.attention == "vector":
            parts["weight_mlp"] += m * 2 * d * h
            parts["attention"] += m * d  # Σ_j softmax ⊙ value
        else:
            parts["attention"] += 2 * m * d  # q · k per head, then Σ_j w (v + ζ)
        parts["mlp"] += 2 * d * h
    c_in, heads = d, 0
    for w in cfg.shared_fc:
        heads += c_in * w
        c_in = w
    for widths, out in ((cfg.cls_fc, 1), (cfg.reg_fc, 7)):
        c = c_in
        for w in widths:
            heads += c * w
            c = w
        heads += c * out
    parts["heads"] = heads
    per_roi = sum(parts.values())
    out = {k: v * num_rois for k, v in parts.items()}
    out["total"] = per_roi * num_rois
    return out
