"""Checkpoints written whole (temp file + rename) and read with an architecture check."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from ._io import atomic_write

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint"]

FORMAT = "apro3d-checkpoint-v1"


class CheckpointError(ValueError):
    pass


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Write ``payload`` (must hold ``architecture`` and ``model``) atomically to ``path``."""
    path = Path(path)
    for key in ("architecture", "model"):
        if key not in payload:
            raise CheckpointError(f"save_checkpoint: payload lacks {key!r}")
    atomic_write(path, lambda tmp: torch.save({"format": FORMAT, **payload}, tmp))


def load_checkpoint(path: str | os.PathLike, *, architecture: str | None = None) -> dict[str, Any]:
    """Read a checkpoint; with ``architecture`` given, refuse one written by another architecture."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an apro3d checkpoint (convert official ones with "
                              f"`apro3d convert`)")
    if architecture is not None and data.get("architecture") != architecture:
        raise CheckpointError(f"{path}: checkpoint is for architecture {data.get('architecture')!r}, "
                              f"expected {architecture!r}")
    return data
