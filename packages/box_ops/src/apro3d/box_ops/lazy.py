"""Lazy public names for the apro3d packages (PEP 562).

A package lists ``name -> submodule`` once; the submodule is imported when the name is first
used, so ``import apro3d.<package>`` stays cheap (no numba compile, no torch or spconv import).
Every apro3d package depends on ``box_ops``, which is why this small utility lives here.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[Callable, Callable, list[str]]:
    """``(__getattr__, __dir__, __all__)`` for ``package`` whose public names live in submodules.

    Use in a package ``__init__``: ``__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)``.
    """
    table = dict(exports)

    def __getattr__(name: str):
        submodule = table.get(name)
        if submodule is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{submodule}"), name)
        setattr(sys.modules[package], name, value)  # later lookups skip __getattr__
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(table))

    return __getattr__, __dir__, sorted(table)
