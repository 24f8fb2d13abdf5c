"""``apro3d convert``: official APRO3D-Net / OpenPCDet checkpoints -> apro3d checkpoints.

The packages own the key mappings (``apro3d.voxel_backbones.convert.from_openpcdet`` for the RPN,
spconv 1.x weight layout included; ``apro3d.roi_refiners.convert.from_apro3d_official`` for the RFE
and its auxiliary point head); this module only splits a whole-model state dict between them and
loads the result strictly into the model that an apro3d config describes.

The official file is read weights-only (tensors and plain data). Some carry other pickled objects
(numpy scalars, argparse namespaces, ...), and a full unpickle runs whatever code the file names, so
it happens only with ``trust_pickle=True`` (``apro3d convert --trust-pickle``) and a warning.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor

from .architectures import get_architecture, resolve
from .checkpoint import UnsafePickleError, read_weights_only, save_checkpoint
from .config import to_dict
from .experiment import AppConfig, build_model, load_config

__all__ = ["convert_state_dict", "convert_checkpoint", "SOURCES"]

SOURCES = ("apro3d-official", "openpcdet")
_SECOND_STAGE = ("roi_head.", "point_head.")


def second_rpn_from_openpcdet(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """SECOND's keys of a whole OpenPCDet / APRO3D-Net model state (its second stage left out)."""
    from apro3d.voxel_backbones.convert import from_openpcdet

    return from_openpcdet(state_dict, skip_prefixes=_SECOND_STAGE)


def convert_state_dict(source: str, state_dict: Mapping[str, Tensor], cfg: AppConfig) -> dict[str, Tensor]:
    """An official whole-model ``model_state`` -> the state dict of ``build_model(cfg.model)``.

    The architecture's converters (``architectures.ARCHITECTURES``) each pick their module's keys.
    """
    if source not in SOURCES:
        raise ValueError(f"source: expected one of {SOURCES}, got {source!r}")
    name = cfg.model.architecture
    arch = get_architecture(name)
    has_roi_head = any(k.startswith("roi_head.") for k in state_dict)
    if arch.two_stage:
        if not has_roi_head:
            raise ValueError(f"state_dict: the config describes {arch.description} but the checkpoint has no "
                             f"roi_head.* keys (is it a single-stage checkpoint?)")
        if arch.rpn_converter is None or arch.refiner_converter is None:
            raise ValueError(f"architecture {name!r}: no published checkpoint layout to convert from (its "
                             f"parts are trained together only in apro3d)")
        out = {f"rpn.{k}": v for k, v in resolve(arch.rpn_converter)(state_dict).items()}
        out.update({f"refiner.{k}": v for k, v in resolve(arch.refiner_converter)(state_dict).items()})
        return out
    if any(k.startswith(_SECOND_STAGE) for k in state_dict):
        raise ValueError(f"state_dict: the config describes {arch.description} but the checkpoint has a "
                         f"second stage (roi_head.* / point_head.*); use a two-stage config")
    from apro3d.voxel_backbones.convert import from_openpcdet

    return {f"rpn.{k}": v for k, v in from_openpcdet(state_dict).items()}


def _load_strict(model: torch.nn.Module, state: Mapping[str, Tensor]) -> None:
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or shapes:
        raise ValueError(f"checkpoint does not fit the config's model: {len(missing)} missing "
                         f"{missing[:5]}, {len(unexpected)} unexpected {unexpected[:5]}, "
                         f"{len(shapes)} of another shape {shapes[:5]}")
    model.load_state_dict(state, strict=True)


def _read_official(checkpoint: Path, trust_pickle: bool):
    try:
        return read_weights_only(checkpoint)
    except UnsafePickleError as exc:
        if not trust_pickle:
            raise UnsafePickleError(f"{exc}; reading them runs code from the file. If you trust where it comes "
                                    f"from, add --trust-pickle") from None
    warnings.warn(f"{checkpoint}: fully unpickling it as asked (--trust-pickle): any code the file names "
                  f"runs now; do this only for files from a source you trust", UserWarning, stacklevel=3)
    return torch.load(checkpoint, map_location="cpu", weights_only=False)


def convert_checkpoint(source: str, checkpoint: Path, output: Path, *, config: str | os.PathLike,
                       trust_pickle: bool = False) -> Path:
    """Convert an official checkpoint into an apro3d one (weights-only loadable) at ``output``.

    ``trust_pickle``: allow a full unpickle of ``checkpoint`` when a weights-only read refuses it.
    """
    if not Path(checkpoint).is_file():
        raise ValueError(f"checkpoint not found: {checkpoint}")
    cfg = load_config(config)
    raw = _read_official(Path(checkpoint), trust_pickle)
    state = raw.get("model_state", raw) if isinstance(raw, Mapping) else None
    if not isinstance(state, Mapping) or not state or not all(isinstance(v, Tensor) for v in state.values()):
        raise ValueError(f"{checkpoint}: expected an OpenPCDet checkpoint (a dict with 'model_state') or a "
                         f"plain state dict")
    model = build_model(cfg.model)
    _load_strict(model, convert_state_dict(source, state, cfg))
    save_checkpoint(output, {"architecture": cfg.model.architecture, "config": to_dict(cfg),
                             "model": model.state_dict(), "converted_from": f"{source}:{Path(checkpoint).name}"})
    return Path(output)
