"""Checkpoints written whole (temp file + rename, fsynced) and read as data only, with an architecture check.

A ``.pt`` file is a pickle, and a full unpickle runs whatever code the file names. apro3d's own
checkpoints therefore hold nothing but tensors, numbers, strings, ``None`` and lists / tuples / dicts of
them (``save_checkpoint`` refuses anything else), and ``load_checkpoint`` reads them with
``torch.load(weights_only=True)``, which rebuilds only those types and refuses every other object.
Official checkpoints that need more are read only by ``apro3d convert --trust-pickle``.
"""

from __future__ import annotations

import os
import pickle
import re
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch

from ._io import atomic_write

__all__ = ["CheckpointError", "UnsafePickleError", "save_checkpoint", "load_checkpoint", "read_weights_only",
           "check_weights_only"]

FORMAT = "apro3d-checkpoint-v1"

_SCALARS = (int, float, bool, str, type(None))
_CONTAINERS = (list, tuple, torch.Size)
_MAPPINGS = (dict, OrderedDict)
_TENSORS = (torch.Tensor, torch.nn.Parameter)


class CheckpointError(ValueError):
    pass


def check_weights_only(obj: Any, where: str = "payload") -> None:
    """Raise ``CheckpointError`` naming the first value (by its key path) that a weights-only load
    could not rebuild. Types are matched exactly: ``numpy.float64`` is a ``float`` subclass, yet it
    pickles as a numpy object."""
    kind = type(obj)
    if kind in _SCALARS or kind in _TENSORS:
        return
    if kind in _CONTAINERS:
        for i, value in enumerate(obj):
            check_weights_only(value, f"{where}[{i}]")
        return
    if kind in _MAPPINGS:
        for key, value in obj.items():
            if type(key) not in (str, int):
                raise CheckpointError(f"save_checkpoint: {where} has a key of type {type(key).__name__} "
                                      f"({key!r}); expected str or int keys")
            check_weights_only(value, f"{where}.{key}")
        return
    raise CheckpointError(f"save_checkpoint: {where} is a {kind.__module__}.{kind.__qualname__}; a checkpoint "
                          f"holds only tensors, int/float/bool/str/None and lists, tuples and dicts of them "
                          f"(all a weights-only load reads): convert it to plain types")


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Write ``payload`` (must hold ``architecture`` and ``model``) atomically and durably to ``path``."""
    path = Path(path)
    for key in ("architecture", "model"):
        if key not in payload:
            raise CheckpointError(f"save_checkpoint: payload lacks {key!r}")
    for key, value in payload.items():
        check_weights_only(value, key)
    atomic_write(path, lambda tmp: torch.save({"format": FORMAT, **payload}, tmp))


class UnsafePickleError(CheckpointError):
    """A weights-only read refused the file: it names objects beyond tensors and plain data."""


def _refused_global(exc: BaseException) -> str:
    match = re.search(r"GLOBAL ([\w.]+)", str(exc))
    return f"it names {match.group(1)}" if match else "objects a weights-only load does not rebuild"


def read_weights_only(path: str | os.PathLike) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU; ``UnsafePickleError`` when the file names other
    objects (a full unpickle would run code from it), ``CheckpointError`` when it is no checkpoint at all."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "GLOBAL" in str(exc):  # torch's refusal names the global the pickle asked for
            raise UnsafePickleError(f"{path}: holds pickled objects beyond tensors and plain data "
                                    f"({_refused_global(exc)})") from None
        error: BaseException = exc
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear message
        error = exc
    first = (str(error).strip().splitlines() or [""])[0]
    if "Weights only load failed" in first:  # torch's preamble; the cause is further down
        causes = [ln for ln in str(error).splitlines() if "Unsupported" in ln]
        first = causes[0].strip() if causes else "not a pickle"
    raise CheckpointError(f"{path}: not a readable checkpoint ({type(error).__name__}: {first})") from None


def load_checkpoint(path: str | os.PathLike, *, architecture: str | None = None) -> dict[str, Any]:
    """Read a checkpoint as data (weights-only); with ``architecture`` given, refuse one written by another
    architecture."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        data = read_weights_only(path)
    except UnsafePickleError as exc:
        raise UnsafePickleError(f"{exc}: refused, a weights-only load does not run them and apro3d checkpoints "
                                f"never need them. An official checkpoint from a source you trust is read by "
                                f"`apro3d convert --trust-pickle`") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an apro3d checkpoint (convert official ones with "
                              f"`apro3d convert`)")
    if architecture is not None and data.get("architecture") != architecture:
        raise CheckpointError(f"{path}: checkpoint is for architecture {data.get('architecture')!r}, "
                              f"expected {architecture!r}")
    return data
