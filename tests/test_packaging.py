"""Monorepo invariants: namespace layout, per-package metadata, dependency direction."""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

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


#: the one sanctioned exception to the direction of dependencies: a sibling reached only through an
#: optional extra, imported inside functions (never at module level) of the modules named here.
#: folder: {sibling: (extra, {file names})}
LAZY_OPTIONAL = {
    "packages/roi_refiners": {"voxel_backbones": ("parta2", {"parta2_head.py"})},
}


def _imported_siblings(py: Path) -> set[tuple[str, bool]]:
    """(sibling, lazy) for every ``apro3d.<sibling>`` import; lazy = inside a function body. Imports
    spelt as ``importlib.import_module("apro3d....")`` / ``__import__`` count too (never lazy: they hide
    from this scan, so they are not allowed for optional siblings)."""
    tree = ast.parse(py.read_text(), filename=str(py))
    found = set()

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            lazy = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            mods = []
            if isinstance(child, ast.Import):
                mods = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                mods = [child.module]
            elif isinstance(child, ast.Call) and child.args and isinstance(child.args[0], ast.Constant) \
                    and isinstance(child.args[0].value, str):
                fn = child.func
                name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
                if name in ("import_module", "__import__"):
                    mods = [child.args[0].value]
                    lazy = False
            for m in mods:
                parts = m.split(".")
                if parts[0] == "apro3d" and len(parts) > 1:
                    found.add((parts[1], lazy))
            visit(child, lazy)

    visit(tree, False)
    return found


@pytest.mark.parametrize("folder", sorted(PACKAGES))
def test_dependencies_point_downward(folder):
    _, name, allowed = PACKAGES[folder]
    optional = LAZY_OPTIONAL.get(folder, {})
    for py in (ROOT / folder / "src").rglob("*.py"):
        rel = py.relative_to(ROOT)
        for sibling, lazy in _imported_siblings(py):
            if sibling in allowed or sibling == name:
                continue
            ok = sibling in optional and py.name in optional[sibling][1] and lazy
            assert ok, (f"{rel} imports {sibling!r}{' at module level' if not lazy else ''}; {name} may only "
                        f"import {sorted(allowed)}" + (f" (and {sorted(optional)} lazily, inside functions of "
                                                        f"{sorted(f for _, fs in optional.values() for f in fs)})"
                                                        if optional else ""))


def test_the_dependency_scan_catches_eager_and_hidden_imports(tmp_path):
    eager = tmp_path / "parta2_head.py"
    eager.write_text("from apro3d.voxel_backbones import spconv_backend\n")
    assert _imported_siblings(eager) == {("voxel_backbones", False)}
    lazy = tmp_path / "lazy.py"
    lazy.write_text("class A:\n    def f(self):\n        import apro3d.voxel_backbones.spconv_backend as sb\n")
    assert _imported_siblings(lazy) == {("voxel_backbones", True)}
    hidden = tmp_path / "hidden.py"
    hidden.write_text("import importlib\ndef f():\n    importlib.import_module('apro3d.voxel_backbones.parta2')\n")
    assert _imported_siblings(hidden) == {("voxel_backbones", False)}


def test_optional_siblings_come_through_their_extra():
    """roi_refiners may reach voxel_backbones (and so spconv) only through the ``parta2`` extra."""
    for folder, siblings in LAZY_OPTIONAL.items():
        meta = tomllib.loads((ROOT / folder / "pyproject.toml").read_text())["project"]
        runtime = {re.split(r"[\s<>=!~;\[]", r, maxsplit=1)[0].lower() for r in meta["dependencies"]}
        for sibling, (extra, _) in siblings.items():
            dist = PACKAGES[f"packages/{sibling}"][0]
            extra_reqs = {re.split(r"[\s<>=!~;\[]", r, maxsplit=1)[0].lower()
                          for r in meta["optional-dependencies"][extra]}
            assert dist in extra_reqs and dist not in runtime, (folder, extra, extra_reqs)
    extras = tomllib.loads((ROOT / "packages/roi_refiners/pyproject.toml").read_text())["project"]
    with_spconv = [e for e, reqs in extras["optional-dependencies"].items()
                   if any(r.startswith("spconv") for r in reqs)]
    assert with_spconv == ["parta2"], with_spconv


def test_roi_refiners_import_pulls_neither_spconv_nor_voxel_backbones():
    """Every roi_refiners module, the Part-A² head's included, imports without spconv or voxel_backbones."""
    import subprocess
    import sys

    code = ("import sys, pkgutil, importlib, apro3d.roi_refiners as r\n"
            "for m in pkgutil.iter_modules(r.__path__):\n"
            "    if 'cuda' not in m.name: importlib.import_module('apro3d.roi_refiners.' + m.name)\n"
            "import apro3d.roi_refiners.parta2_head\n"
            "bad=[m for m in ('spconv','apro3d.voxel_backbones') if m in sys.modules]\n"
            "print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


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
