"""Load official APRO3D-Net (quan-dao/APRO3D-Net, an OpenPCDet fork) weights into our modules.

``from_apro3d_official(state_dict)`` takes either the ROI head's own state dict (``SECONDAttnHead``:
keys such as ``attn_stack.0.metaformer_stack.1.mixer.make_Q.weight``) or a whole-model one (a
checkpoint's ``model_state``), whose ``roi_head.*`` and ``point_head.*`` keys are converted and
whose other keys (the RPN's: ``backbone_3d``, ``backbone_2d``, ``dense_head``, ...) are left out
because they belong to the RPN's converter. It returns a state dict for :class:`RoiFeatureEncoder`
(``auxiliary.*`` keys only when point-head keys were given). Layout changes:

* 1x1 ``Conv1d``/``Conv2d`` weights ``(out, in, 1[, 1])`` -> ``Linear`` ``(out, in)``;
* ``make_KV`` ``(2d, d)`` -> ``key`` (first d rows) and ``value`` (last d rows);
* FC stacks are mapped by the order of their conv / BatchNorm layers (dropout indices vary).
Any key this converter does not know raises ``ValueError`` (nothing is silently dropped).
"""

from __future__ import annotations

import re
from collections.abc import Mapping

from torch import Tensor

__all__ = ["from_apro3d_official"]

_RPN_PREFIXES = ("vfe.", "backbone_3d.", "map_to_bev_module.", "backbone_2d.", "dense_head.", "pfe.")

_MODULE_MAP = {
    "norm_in_mixer": "norm_attention",
    "mixer.make_Q": "attention.query",
    "mixer.mlp.0": "attention.weight_mlp.0",
    "mixer.mlp.1": "attention.weight_mlp.1",
    "mixer.mlp.3": "attention.weight_mlp.3",
    "norm_in_mlp": "norm_mlp",
    "mlp.0": "mlp.0",
    "mlp.3": "mlp.2",
    "pos_encoder.0": "position_mlp.0",
    "pos_encoder.1": "position_mlp.1",
    "pos_encoder.3": "position_mlp.3",
}

_POINT_HEAD_MAP = {"cls_layers": "cls", "part_reg_layers": "part", "box_layers": "center"}


def _linear(w: Tensor) -> Tensor:
    while w.ndim > 2:
        if w.shape[-1] != 1:
            raise ValueError(f"expected a 1x1 convolution weight, got shape {tuple(w.shape)}")
        w = w[..., 0]
    return w


def _convert_module(prefix: str, rest: str, value: Tensor, out: dict[str, Tensor], key: str) -> None:
    if rest == "mixer.make_KV.weight":
        d = value.shape[0] // 2
        out[f"{prefix}.attention.key.weight"] = value[:d].clone()
        out[f"{prefix}.attention.value.weight"] = value[d:].clone()
        return
    module, _, leaf = rest.rpartition(".")
    if module not in _MODULE_MAP:
        raise ValueError(f"state_dict: unknown key {key!r} (attention module part {module!r})")
    if leaf == "weight" and value.ndim > 2:
        value = _linear(value)
    out[f"{prefix}.{_MODULE_MAP[module]}.{leaf}"] = value


def _convert_fc(
    official: str, ours: str, items: dict[str, Tensor], out: dict[str, Tensor], has_out: bool
) -> None:
    """Map an official nn.Sequential of Conv/BN(/ReLU/Dropout) by the order of its layers."""
    if not items:
        raise ValueError(f"state_dict: expected {official}.* keys, got none")
    by_index: dict[int, dict[str, Tensor]] = {}
    for k, v in items.items():
        m = re.fullmatch(rf"{re.escape(official)}\.(\d+)\.(\w+)", k)
        if m is None:
            raise ValueError(f"state_dict: unknown key {k!r}")
        by_index.setdefault(int(m.group(1)), {})[m.group(2)] = v
    convs = [i for i in sorted(by_index) if "running_mean" not in by_index[i]]
    norms = [i for i in sorted(by_index) if "running_mean" in by_index[i]]
    last = convs[-1] if has_out else None
    blocks = [i for i in convs if i != last]
    if len(blocks) != len(norms):
        raise ValueError(f"state_dict: {official} has {len(blocks)} convolutions and {len(norms)} norms")
    for k, (ci, ni) in enumerate(zip(blocks, norms, strict=True)):
        if set(by_index[ci]) != {"weight"}:
            raise ValueError(
                f"state_dict: {official}.{ci} expected a bias-free conv, got {sorted(by_index[ci])}"
            )
        out[f"{ours}.blocks.{k}.linear.weight"] = _linear(by_index[ci]["weight"])
        for leaf, v in by_index[ni].items():
            out[f"{ours}.blocks.{k}.norm.{leaf}"] = v
    if last is not None:
        out[f"{ours}.out.weight"] = _linear(by_index[last]["weight"])
        out[f"{ours}.out.bias"] = by_index[last]["bias"]


def _convert_roi_head(sd: Mapping[str, Tensor], out: dict[str, Tensor]) -> None:
    fc: dict[str, dict[str, Tensor]] = {"shared_fc_layer": {}, "cls_layers": {}, "reg_layers": {}}
    for key, value in sd.items():
        head = key.split(".", 1)[0]
        if head in fc:
            fc[head][key] = value
            continue
        m = re.fullmatch(r"src_dim_matcher\.(\d+)\.weight", key)
        if m:
            out[f"source_projections.{m.group(1)}.weight"] = value
            continue
        if key == "roi_feat_initializer.0.weight":
            out["class_embedding.weight"] = value
            continue
        m = re.fullmatch(r"attn_stack\.(\d+)\.metaformer_stack\.(\d+)\.(.+)", key)
        if m:
            _convert_module(f"scheme.sweeps.{m.group(1)}.{m.group(2)}", m.group(3), value, out, key)
            continue
        m = re.fullmatch(r"attn_stack\.metaformer_stack\.(\d+)\.(.+)", key)
        if m:
            _convert_module(f"scheme.stack.{m.group(1)}", m.group(2), value, out, key)
            continue
        raise ValueError(f"state_dict: unknown ROI-head key {key!r}")
    _convert_fc("shared_fc_layer", "heads.shared", fc["shared_fc_layer"], out, has_out=False)
    _convert_fc("cls_layers", "heads.cls", fc["cls_layers"], out, has_out=True)
    _convert_fc("reg_layers", "heads.reg", fc["reg_layers"], out, has_out=True)


def _convert_point_head(sd: Mapping[str, Tensor], out: dict[str, Tensor]) -> None:
    for key, value in sd.items():
        m = re.fullmatch(r"src_dim_matcher\.(\d+)\.weight", key)
        if m:
            out[f"auxiliary.projections.{m.group(1)}.weight"] = value
            continue
        m = re.fullmatch(r"(cls_layers|part_reg_layers|box_layers)\.(\d+)\.(\w+)", key)
        if m:
            out[f"auxiliary.{_POINT_HEAD_MAP[m.group(1)]}.{m.group(2)}.{m.group(3)}"] = value
            continue
        raise ValueError(f"state_dict: unknown point-head key 'point_head.{key}'")


def from_apro3d_official(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Official ROI-head (or whole-model) state dict -> ``RoiFeatureEncoder`` state dict."""
    if not isinstance(state_dict, Mapping) or not state_dict:
        raise ValueError(
            f"state_dict: expected a non-empty mapping of names to tensors, got {type(state_dict).__name__}"
        )
    out: dict[str, Tensor] = {}
    whole = any(k.startswith(("roi_head.", "point_head.")) for k in state_dict)
    if not whole:
        _convert_roi_head(state_dict, out)
        return out
    roi, point = {}, {}
    for k, v in state_dict.items():
        if k.startswith("roi_head."):
            roi[k[len("roi_head.") :]] = v
        elif k.startswith("point_head."):
            point[k[len("point_head.") :]] = v
        elif not k.startswith(_RPN_PREFIXES):
            raise ValueError(
                f"state_dict: unknown whole-model key {k!r} (expected roi_head., point_head. "
                f"or an RPN prefix {_RPN_PREFIXES})"
            )
    if not roi:
        raise ValueError("state_dict: a whole-model state dict without roi_head.* keys")
    _convert_roi_head(roi, out)
    if point:
        _convert_point_head(point, out)
    return out
