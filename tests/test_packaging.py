"""Monorepo invariants: namespace layout, per-package metadata, dependency direction."""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {
    # folder: (distribution, import name, siblings it may import)
    "packages/box_ops": ("apro3d-box-ops", "box_ops", set()),
    "packages/datasets3d": ("apro3d-datasets3d", "datasets3d", {"box_ops"}),
    "packages/voxel_backbones": ("apro3d-voxel-backbones", "voxel_backbones", {"box_ops"}),
    "packages/roi_refiners": ("apro3d-roi-refiners", "roi_refiners", {"box_ops"}),
    "apps": ("apro3d", "app", {"box_ops", "datasets3d", "voxel_backbones", "roi_refiners"}),
}


def _requirement_names(dist: str, *, extras: bool) -> set[str]:
    names = set()
    for req in md.requires(dist) or []:
        if not extras and "extra ==" in req:
            continue
        names.add(re.split(r"[\s<>=!~;\[]", req, maxsplit=1)[0].lower())
    return names


@pytest.mark.parametrize("folder", sorted(PACKAGES))
def test_package_layout(folder):
    dist, name, _ = PACKAGES[folder]
    base = ROOT / folder
    for f in ("pyproject.toml", "README.md", "CHANGELOG.md"):
        assert (base / f).is_file(), f"{folder} lacks {f}"
    meta = tomllib.loads((base / "pyproject.toml").read_text())["project"]
    assert meta["name"] == dist
    assert re.fullmatch(r"\d+\.\d+\.\d+", meta["version"])
    # PEP 420: no apro3d/__init__.py, so each distribution installs alone.
    assert not (base / "src" / "apro3d" / "__init__.py").exists()
    assert (base / "src" / "apro3d" / name / "__init__.py").is_file()
    assert md.version(dist) == meta["version"], "installed metadata is stale: rerun make venv"


def test_box_ops_installs_without_torch_or_spconv():
    runtime = _requirement_names("apro3d-box-ops", extras=False)
    assert runtime == {"numpy", "numba"}, runtime
    assert not any(n.startswith(("torch", "spconv")) for n in runtime)


def test_roi_refiners_never_needs_spconv():
    runtime = _requirement_names("apro3d-roi-refiners", extras=False)
    assert not any(n.startswith("spconv") for n in runtime), runtime


def _imported_siblings(py: Path) -> set[str]:
    tree = ast.parse(py.read_text(), filename=str(py))
    found = set()
    for node in ast.walk(tree):
        mods = []
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            mods = [node.module]
        for m in mods:
            parts = m.split(".")
            if parts[0] == "apro3d" and len(parts) > 1:
                found.add(parts[1])
    return found


@pytest.mark.parametrize("folder", sorted(PACKAGES))
def test_dependencies_point_downward(folder):
    _, name, allowed = PACKAGES[folder]
    for py in (ROOT / folder / "src").rglob("*.py"):
        bad = _imported_siblings(py) - allowed - {name}
        assert not bad, f"{py.relative_to(ROOT)} imports {sorted(bad)}; {name} may only import {sorted(allowed)}"


def test_box_ops_import_is_cheap():
    """Importing box_ops must not pull torch, spconv or numba.cuda (checked in a fresh interpreter)."""
    import subprocess
    import sys

    code = ("import sys, apro3d.box_ops; "
            "bad=[m for m in ('torch','spconv','numba.cuda') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize("module", ["apro3d.box_ops", "apro3d.datasets3d.kitti", "apro3d.datasets3d.augment",
                                    "apro3d.datasets3d.nuscenes", "apro3d.datasets3d.synthetic",
                                    "apro3d.voxel_backbones", "apro3d.roi_refiners"])
def test_every_lazy_public_name_resolves(module):
    import importlib

    mod = importlib.import_module(module)
    assert mod.__all__, module
    for name in mod.__all__:
        assert getattr(mod, name) is not None, f"{module}.{name}"
        assert name in dir(mod)
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        mod.not_a_name  # noqa: B018
