"""``apro3d visualize attention``: the paper's Fig. 4 — pooled points of a few ROIs, seen from
above in each ROI's canonical frame, coloured by the vector-attention weight of chosen channels.

The weights are read by wrapping, for one ``encode`` call, each vector-attention module's
``forward_rows`` with a recorder that recomputes γ's logits from the module's own layers (eval mode)
and takes the per-channel softmax over points; the model code carries no visualisation switches.
The pooled points are handed over in the dense layout (``cyclic=False``), which the encoder computes
exactly as the distinct-point layout it uses otherwise, so every pooled slot gets its weight.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from ._io import atomic_write
from .detector import Detector
from .experiment import open_split

__all__ = ["attention_weights", "render_attention"]


def attention_weights(refiner, pooled, roi_sizes, roi_labels) -> list[dict]:
    """Run ``refiner.encode`` and return, per attention call in order, ``{"source", "repetition",
    "weights" (R, M, d)}`` — the per-channel softmax over each ROI's pooled points."""
    from apro3d.roi_refiners.attention import VectorAttention

    modules = [m for m in refiner.scheme.modules() if isinstance(m, VectorAttention)]
    if not modules:
        raise ValueError("checkpoint: the refiner uses multi-head attention; the figure shows vector "
                         "attention's per-channel weights")
    calls: list[dict] = []

    def recorder(mod, idx):
        original = mod.forward_rows

        def forward_rows(roi, rows, zeta):
            if rows.weight is not None:
                raise ValueError("attention_weights: expected the dense point layout (pooled with cyclic=False)")
            feats = rows.features if rows.projection is None else rows.features @ rows.projection.T
            rel = mod.query(roi).index_select(0, rows.roi) - feats @ mod.key.weight.T
            if zeta is not None:
                rel = rel + zeta
            # each ROI's rows in their order (for the all-at-once scheme: source after source)
            order = torch.argsort(rows.roi, stable=True)
            logits = mod.weight_mlp(rel).index_select(0, order).reshape(rows.num_rois, -1, rel.shape[1])
            calls.append({"module": idx, "weights": torch.softmax(logits, dim=1)})
            return original(roi, rows, zeta)

        return forward_rows

    for idx, mod in enumerate(modules):
        mod.forward_rows = recorder(mod, idx)  # instance attribute: shadows the method for this call
    dense = {name: dataclasses.replace(p, cyclic=False) for name, p in pooled.items()}
    try:
        with torch.no_grad():
            refiner.encode(dense, roi_sizes, roi_labels)
    finally:
        for mod in modules:
            del mod.forward_rows
    names = [s.name for s in refiner.config.sources]
    for i, call in enumerate(calls):
        call["source"] = names[i % len(names)] if refiner.config.scheme == "sequential" else "all"
        call["repetition"] = i // len(names) if refiner.config.scheme == "sequential" else i
    return calls


def _colour(t: np.ndarray) -> np.ndarray:
    """Blue (low) -> yellow (high)."""
    t = np.clip(t, 0.0, 1.0)[:, None]
    low, high = np.array([40, 60, 200]), np.array([255, 220, 30])
    return (low + (high - low) * t).astype(np.uint8)


def render_attention(checkpoint: Path, frame_id: str, out_dir: Path, *, split: str = "val", num_rois: int = 4,
                     channels: list[int] | tuple[int, ...] = (0, 1, 2), panel: int = 220) -> list[Path]:
    from PIL import Image, ImageDraw

    detector = Detector.from_checkpoint(checkpoint)
    from apro3d.roi_refiners.roi_feature_encoder import RoiFeatureEncoder

    if not isinstance(getattr(detector.model, "refiner", None), RoiFeatureEncoder):
        raise ValueError(f"checkpoint: expected a model refined by the ROI Feature Encoder (e.g. 'apro3d'), "
                         f"got architecture {detector.architecture!r}")
    cfg = detector.config
    dataset = open_split(cfg.data, split, cfg.model.rpn.point_cloud_range)
    if frame_id not in dataset.frame_ids:
        raise ValueError(f"--frame: {frame_id!r} is not in the {split} split ({len(dataset)} frames, e.g. "
                         f"{dataset.frame_ids[0]})")
    frame = dataset[dataset.frame_ids.index(frame_id)]
    model = detector.model.eval()
    refiner = model.refiner
    dim = refiner.config.attention_dim
    bad = [c for c in channels if not 0 <= c < dim]
    if bad:
        raise ValueError(f"--channels: expected channels in [0, {dim}), got {bad}")
    pts = torch.from_numpy(np.concatenate([np.zeros((len(frame.points), 1), np.float32), frame.points], 1))
    with torch.no_grad():
        rpn_out = model.rpn(pts, 1)
    props = rpn_out.proposals
    scores = torch.where(props.valid[0], props.scores[0], -1.0)
    order = torch.argsort(scores, descending=True)[:num_rois]
    order = order[props.valid[0, order]]
    if len(order) == 0:
        raise ValueError(f"--frame: the RPN proposes no box in frame {frame_id}")
    rois = props.boxes[0, order, :7]
    labels = props.labels[0, order]
    with torch.no_grad():
        pooled = refiner.pool(rpn_out.features, rois, torch.zeros(len(order), dtype=torch.long), 1)
    calls = attention_weights(refiner, pooled, rois[:, 3:6], labels)
    # the last sweep's module over the finest source: the densest picture
    last_source = refiner.config.sources[-1].name
    call = [c for c in calls if c["source"] in (last_source, "all")][-1]
    xyz = pooled[last_source].xyz.numpy() if call["source"] != "all" else None
    if xyz is None:
        xyz = torch.cat([pooled[s.name].xyz for s in refiner.config.sources], 1).numpy()
    weights = call["weights"].numpy()
    image = Image.new("RGB", (panel * len(channels), panel * len(order)), (16, 16, 20))
    draw = ImageDraw.Draw(image)
    extra = np.asarray(refiner.config.pool_extra_width)
    for r in range(len(order)):
        size = rois[r, 3:6].numpy()
        half = (size[:2] + extra[:2]) / 2
        scale = 0.45 * panel / max(float(half.max()), 1e-3)
        for ci, ch in enumerate(channels):
            ox, oy = ci * panel + panel / 2, r * panel + panel / 2
            w = weights[r, :, ch]
            t = (w - w.min()) / max(float(w.max() - w.min()), 1e-12)
            # x (the ROI's heading) points up, y left, as in the BEV pictures
            u = ox - xyz[r, :, 1] * scale
            v = oy - xyz[r, :, 0] * scale
            hx, hy = size[0] / 2 * scale, size[1] / 2 * scale
            draw.rectangle([ox - hy, oy - hx, ox + hy, oy + hx], outline=(90, 200, 90))
            for (uu, vv), col in zip(np.stack([u, v], 1), _colour(t), strict=True):
                draw.ellipse([uu - 2, vv - 2, uu + 2, vv + 2], fill=tuple(int(c) for c in col))
            name = cfg.data.classes[int(labels[r])]
            draw.text((ci * panel + 4, r * panel + 4), f"ROI {r} {name} ch {ch}", fill=(230, 230, 230))
    out = Path(out_dir) / f"attention_{frame_id}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, lambda tmp: image.save(tmp, format="PNG"))
    return [out]
