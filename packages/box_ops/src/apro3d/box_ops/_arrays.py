"""Input validation and array-kind round trips shared by every public function.

Every public function of ``box_ops`` accepts numpy arrays or torch tensors (CPU or CUDA, float32 or
float64) and returns the same kind on the same device. torch is optional: it is never imported here
unless the caller already imported it (a torch tensor cannot exist otherwise).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

FLOAT_DTYPES = (np.float32, np.float64)


def is_torch(x: Any) -> bool:
    """True if ``x`` is a torch tensor (without importing torch)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def is_cuda(x: Any) -> bool:
    return is_torch(x) and x.is_cuda


def describe(x: Any) -> str:
    """Short description of what came, for error messages."""
    if is_torch(x):
        return f"torch.Tensor of shape {tuple(x.shape)}, dtype {x.dtype}, device {x.device}"
    if isinstance(x, np.ndarray):
        return f"numpy array of shape {x.shape}, dtype {x.dtype}"
    return f"{type(x).__name__}"


def _shape_str(shape: Sequence[int | None | str]) -> str:
    inner = ", ".join("*" if s is None else str(s) for s in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def check_array(
    x: Any,
    name: str,
    shape: Sequence[int | None | str],
    *,
    floating: bool = True,
    finite: bool = True,
) -> None:
    """Validate kind, rank, fixed dimensions, dtype and finiteness; raise ``ValueError`` otherwise.

    ``shape`` entries: an int is a required size; ``None`` any size; a string ``">=k"`` a minimum.
    """
    if not (is_torch(x) or isinstance(x, np.ndarray)):
        raise ValueError(f"{name}: expected a numpy array or torch tensor of shape {_shape_str(shape)}, "
                         f"got {describe(x)}")
    if x.ndim != len(shape):
        raise ValueError(f"{name}: expected shape {_shape_str(shape)}, got {describe(x)}")
    for dim, want in zip(x.shape, shape, strict=True):
        if want is None:
            continue
        if isinstance(want, str):
            if not want.startswith(">="):
                raise AssertionError(f"bad shape spec {want!r}")
            if dim < int(want[2:]):
                raise ValueError(f"{name}: expected shape {_shape_str(shape)}, got {describe(x)}")
        elif dim != want:
            raise ValueError(f"{name}: expected shape {_shape_str(shape)}, got {describe(x)}")
    if floating:
        if is_torch(x):
            import torch

            ok = x.dtype in (torch.float32, torch.float64)
        else:
            ok = x.dtype in FLOAT_DTYPES
        if not ok:
            raise ValueError(f"{name}: expected dtype float32 or float64, got {describe(x)}")
        n = x.numel() if is_torch(x) else x.size
        if finite and n:
            bad = not bool(x.isfinite().all() if is_torch(x) else np.isfinite(x).all())
            if bad:
                raise ValueError(f"{name}: expected finite values, got NaN or inf in {describe(x)}")


def check_boxes(x: Any, name: str, *, min_cols: int = 7, allow_zero_size: bool = False) -> None:
    """Validate ``(N, >=min_cols)`` float boxes with positive sizes ``dx, dy, dz`` in columns 3:6."""
    check_array(x, name, (None, f">={min_cols}"))
    sizes = x[:, 3:6]
    if sizes.shape[0]:
        low = (sizes < 0) if allow_zero_size else (sizes <= 0)
        if bool(low.any()):
            rows = np.nonzero(to_numpy(low).any(axis=1))[0]
            want = "non-negative" if allow_zero_size else "positive"
            raise ValueError(f"{name}: expected {want} sizes dx, dy, dz (columns 3:6), "
                             f"got {to_numpy(sizes[rows[0]]).tolist()} in row {int(rows[0])}")


def check_same_kind(**named: Any) -> None:
    """All arguments must be numpy, or all torch on one device; raise ``ValueError`` otherwise."""
    items = list(named.items())
    first_name, first = items[0]
    for name, x in items[1:]:
        if is_torch(first) != is_torch(x):
            raise ValueError(f"{name}: expected the same array kind as {first_name} "
                             f"({describe(first)}), got {describe(x)}")
        if is_torch(first) and first.device != x.device:
            raise ValueError(f"{name}: expected device {first.device} like {first_name}, "
                             f"got {describe(x)}")


def to_numpy(x: Any) -> np.ndarray:
    """A numpy view of a CPU tensor or array (copy from a CUDA tensor; call only off the GPU path)."""
    if is_torch(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def like(result: np.ndarray, ref: Any) -> Any:
    """Return ``result`` (numpy) as the kind and device of ``ref``."""
    if is_torch(ref):
        import torch

        return torch.from_numpy(np.ascontiguousarray(result)).to(ref.device)
    return result


def common_float_dtype(*arrays: Any) -> np.dtype:
    """float64 if any input is float64, else float32 (numpy dtype)."""
    for a in arrays:
        if str(a.dtype).endswith("float64"):
            return np.dtype(np.float64)
    return np.dtype(np.float32)


def namespace(x: Any):
    """The array module for ``x``: ``torch`` for tensors, ``numpy`` otherwise.

    The elementwise geometry is written once against the names numpy and torch share
    (``cos``, ``sin``, ``arctan2``, ``stack(axis=)``, ``concatenate(axis=)``, ...), so torch inputs
    keep their device and autograd graph.
    """
    if is_torch(x):
        import torch

        return torch
    return np


def const_like(values: Any, ref: Any) -> Any:
    """``values`` (nested lists / numpy) as an array of ``ref``'s kind, float dtype and device."""
    if is_torch(ref):
        import torch

        return torch.as_tensor(np.asarray(values), dtype=ref.dtype, device=ref.device)
    return np.asarray(values, dtype=ref.dtype)


def check_scalar_or_array(x: Any, name: str) -> None:
    """A python/numpy real number, or a float numpy array / torch tensor of any shape, all finite."""
    if isinstance(x, bool):
        raise ValueError(f"{name}: expected a real number or float array, got bool")
    if isinstance(x, (int, float, np.integer, np.floating)):
        if not np.isfinite(float(x)):
            raise ValueError(f"{name}: expected a finite value, got {x!r}")
        return
    check_array(x, name, (None,) * getattr(x, "ndim", 0))
