"""Load OpenPCDet / APRO3D-Net checkpoints into ``SECONDRPN``.

Key mapping (OpenPCDet ``model_state`` -> ``SECONDRPN.state_dict()``)::

    vfe.*                    MeanVFE has no parameters: any key here is an error
    backbone_3d.<rest>       backbone_3d.<rest>   (VoxelBackBone8x / VoxelResBackBone8x, same names)
    map_to_bev_module.*      HeightCompression has no parameters: any key here is an error
    backbone_2d.<rest>       backbone_2d.<rest>   (BaseBEVBackbone blocks.* / deblocks.*)
    dense_head.conv_cls.*    dense_head.conv_cls.*
    dense_head.conv_box.*    dense_head.conv_box.*
    dense_head.conv_dir_cls.* dense_head.conv_dir_cls.*

Keys of other stages (``point_head.``, ``roi_head.`` of APRO3D-Net / PV-RCNN checkpoints) are errors
unless named in ``skip_prefixes`` — then they are left out on purpose (a refiner converter takes them).

Sparse-conv weights: spconv 2.x ``(out, k0, k1, k2, in)`` pass as they are; spconv 1.x
``(k0, k1, k2, in, out)`` (the layout of the released checkpoints) are transposed. The layout is a
property of the whole checkpoint and is read off ``backbone_3d.conv_out.0.weight``, whose ``(3, 1, 1)``
kernel cannot be mistaken; every other sparse weight must then agree.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import torch
from torch import Tensor, nn

from .spconv_backend import spconv1_to_spconv2

__all__ = ["from_openpcdet", "detect_spconv_layout", "load_converted"]

_KNOWN = [
    re.compile(r"^backbone_3d\.(conv_input|conv1|conv2|conv3|conv4|conv_out)\.[0-9A-Za-z_.]+$"),
    re.compile(r"^backbone_2d\.(blocks|deblocks)\.\d+\.\d+\."
               r"(weight|bias|running_mean|running_var|num_batches_tracked)$"),
    re.compile(r"^dense_head\.(conv_cls|conv_box|conv_dir_cls)\.(weight|bias)$"),
]


def _sparse_weights(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    return {k: v for k, v in state_dict.items() if k.startswith("backbone_3d.") and v.ndim == 5}


def detect_spconv_layout(state_dict: Mapping[str, Tensor]) -> int | None:
    """1 or 2 for the spconv major version whose layout the sparse weights use; None without any."""
    sparse = _sparse_weights(state_dict)
    if not sparse:
        return None
    probe = sparse.get("backbone_3d.conv_out.0.weight")
    if probe is not None:
        if tuple(probe.shape[1:4]) == (3, 1, 1):
            layout = 2
        elif tuple(probe.shape[0:3]) == (3, 1, 1):
            layout = 1
        else:
            raise ValueError(f"backbone_3d.conv_out.0.weight: expected a (3, 1, 1) kernel as (out, 3, 1, 1, in) "
                             f"or (3, 1, 1, in, out), got shape {tuple(probe.shape)}")
    else:
        votes = set()
        for w in sparse.values():
            v2, v1 = tuple(w.shape[1:4]) == (3, 3, 3), tuple(w.shape[0:3]) == (3, 3, 3)
            if v2 != v1:
                votes.add(2 if v2 else 1)
        if len(votes) != 1:
            raise ValueError("state_dict: cannot tell the spconv weight layout of the backbone_3d weights "
                             f"{ {k: tuple(v.shape) for k, v in sparse.items()} }")
        layout = votes.pop()
    kernel_dims = slice(1, 4) if layout == 2 else slice(0, 3)
    bad = {k: tuple(v.shape) for k, v in sparse.items()
           if tuple(v.shape[kernel_dims]) not in ((3, 3, 3), (3, 1, 1))}
    if bad:
        raise ValueError(f"state_dict: sparse weights disagree with the spconv {layout}.x layout read off the "
                         f"checkpoint (kernel dims {kernel_dims.start}..{kernel_dims.stop - 1}): {bad}")
    return layout


def from_openpcdet(state_dict: Mapping[str, Tensor], *, skip_prefixes: tuple[str, ...] = ()) -> dict[str, Tensor]:
    """Map an OpenPCDet / APRO3D-Net ``model_state`` to ``SECONDRPN`` keys and spconv 2.x layout.

    Raises ``ValueError`` listing every key it does not know (after ``skip_prefixes``).
    """
    if not isinstance(state_dict, Mapping) or not all(isinstance(v, Tensor) for v in state_dict.values()):
        raise ValueError("state_dict: expected a mapping of parameter names to tensors (for an OpenPCDet "
                         "checkpoint file pass checkpoint['model_state'])")
    kept = {k: v for k, v in state_dict.items() if not any(k.startswith(p) for p in skip_prefixes)}
    unknown = sorted(k for k in kept if not any(p.match(k) for p in _KNOWN))
    if unknown:
        prefixes = sorted({k.split(".")[0] + "." for k in unknown})
        raise ValueError(f"state_dict: {len(unknown)} keys that SECOND does not have: {unknown[:20]}"
                         f"{' ...' if len(unknown) > 20 else ''} (prefixes {prefixes}; pass skip_prefixes="
                         f"{tuple(prefixes)} to leave them out on purpose)")
    layout = detect_spconv_layout(kept)
    out = {}
    for k, v in kept.items():
        if layout == 1 and k.startswith("backbone_3d.") and v.ndim == 5:
            v = spconv1_to_spconv2(v)
        out[k] = v
    return out


def load_converted(model: nn.Module, state_dict: Mapping[str, Tensor], *,
                   skip_prefixes: tuple[str, ...] = ()) -> None:
    """``from_openpcdet`` then a strict load: missing, unexpected or mis-shaped keys are listed in a ``ValueError``."""
    converted = from_openpcdet(state_dict, skip_prefixes=skip_prefixes)
    own = model.state_dict()
    missing = sorted(set(own) - set(converted))
    unexpected = sorted(set(converted) - set(own))
    shapes = {k: (tuple(converted[k].shape), tuple(own[k].shape)) for k in set(own) & set(converted)
              if tuple(converted[k].shape) != tuple(own[k].shape)}
    if missing or unexpected or shapes:
        raise ValueError(f"state_dict does not fit this model: missing {missing}, unexpected {unexpected}, "
                         f"shape (checkpoint, model) mismatches {shapes}")
    with torch.no_grad():
        model.load_state_dict(converted, strict=True)
