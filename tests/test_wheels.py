"""The "install one component" promise, checked on every commit.

Each distribution is built as a wheel from a copy of its folder and installed alone into a fresh
virtual environment that holds nothing but the wheel and the installed closure of the requirements
the wheel itself declares (resolved from the metadata of this environment's distributions, extras
off, markers evaluated for this interpreter). The closure is linked in, not downloaded, so the test
needs no network; what it proves is that the declared requirements are complete: a module that
imports something the wheel does not declare fails to import here. Every public module of the
wheel is imported and every lazily exported name resolved, and the heavy dependencies a package
promises not to need (torch and spconv for box_ops, spconv for datasets3d and roi_refiners) are
checked to be absent from that environment.
"""

from __future__ import annotations

import importlib.metadata as md
import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]

# folder, distribution, modules that need an optional dependency (not imported), what it must not pull.
# box_ops: `testing` needs the [testing] extra (hypothesis); `structures` holds the RPN/refiner
# contract as torch dataclasses and `pointnet` the PointNet++ torch modules, torch being optional for
# box_ops (DESIGN.md section 1).
CASES = {
    "box_ops": ("packages/box_ops", "apro3d-box-ops", {"apro3d.box_ops.testing", "apro3d.box_ops.structures",
                                                   "apro3d.box_ops.pointnet"},
                {"torch", "spconv"}),
    "datasets3d": ("packages/datasets3d", "apro3d-datasets3d", set(), {"spconv"}),
    "voxel_backbones": ("packages/voxel_backbones", "apro3d-voxel-backbones", set(), set()),
    "roi_refiners": ("packages/roi_refiners", "apro3d-roi-refiners", {"apro3d.roi_refiners.parta2_head"},
                     {"spconv"}),
    "app": ("apps", "apro3d", set(), set()),
}
FOLDER_OF = {dist: folder for folder, dist, _, _ in CASES.values()}

# box_ops imports numba lazily (DESIGN.md: no compile at import time), so one call proves it is there.
SMOKE = {
    "box_ops": "import numpy as np; from apro3d.box_ops import iou_bev; "
               "b = np.array([[0, 0, 0, 2, 2, 2, 0]], np.float32); assert abs(float(iou_bev(b, b)[0, 0]) - 1) < 1e-6",
}

IMPORT_CHECK = r"""
import importlib, sys
modules, forbidden = sys.argv[1].split(","), [m for m in sys.argv[2].split(",") if m]
exec(sys.argv[3])
for name in modules:
    module = importlib.import_module(name)
    for public in getattr(module, "__all__", ()):
        getattr(module, public)
for name in forbidden:
    try:
        importlib.import_module(name)
    except ImportError:
        continue
    raise SystemExit(f"{name} is importable in an environment that should not have it")
print("\n".join(importlib.import_module("apro3d").__path__))
"""


def _closure(requirements: list[str]) -> tuple[set[str], set[str]]:
    """(installed third-party distributions, apro3d distributions) needed by ``requirements``."""
    env = default_environment()
    third, ours = set(), set()
    stack = list(requirements)
    while stack:
        req = Requirement(stack.pop())
        if req.marker is not None and not req.marker.evaluate({**env, "extra": ""}):
            continue
        name = canonicalize_name(req.name)
        if name in FOLDER_OF:
            if name not in ours:
                ours.add(name)
                stack.extend(md.requires(name) or [])
            continue
        if name in third:
            continue
        third.add(name)
        stack.extend(md.requires(name) or [])
    return third, ours


def _top_level_entries(dist: str) -> set[str]:
    """What ``dist`` put at the top of site-packages (packages, modules, .libs, its dist-info)."""
    d = md.distribution(dist)
    entries = set()
    for f in d.files or []:
        head = Path(f).parts[0]
        if head != ".." and not head.endswith(".pth") and head != "__pycache__":
            entries.add(head)
    return entries


def _build_wheel(folder: str, dest: Path) -> Path:
    src = dest / "src" / Path(folder).name
    shutil.copytree(ROOT / folder, src,
                    ignore=shutil.ignore_patterns("*.egg-info", "build", "__pycache__", "tests", ".*"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "--disable-pip-version-check", "-w", str(dest / "wheels"), str(src)],
                   check=True, capture_output=True, text=True)
    (wheel,) = (dest / "wheels").glob("*.whl")
    return wheel


def _public_modules(wheel: Path) -> list[str]:
    names = []
    for member in zipfile.ZipFile(wheel).namelist():
        if not member.endswith(".py") or not member.startswith("apro3d/"):
            continue
        parts = Path(member).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if any(p.startswith("_") for p in parts):
            continue
        names.append(".".join(parts))
    return sorted(names)


def _site_packages(env_dir: Path) -> Path:
    return env_dir / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_wheel_installs_and_imports_alone(case, tmp_path):
    folder, dist, need_extras, forbidden = CASES[case]
    third, ours = _closure(md.requires(dist) or [])
    assert not {canonicalize_name(f) for f in forbidden} & {n.split("-")[0] for n in third}, (
        f"{dist} declares a dependency it promises not to need: {sorted(third)}")
    if case == "box_ops":
        assert third == {"numpy", "numba", "llvmlite"}, third

    wheel = _build_wheel(folder, tmp_path / dist)
    wheels = [wheel] + [_build_wheel(FOLDER_OF[d], tmp_path / d) for d in sorted(ours)]
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False, symlinks=True).create(env_dir)
    python = env_dir / "bin" / "python"
    site = _site_packages(env_dir)
    here = Path(md.distribution("numpy").locate_file(""))
    for name in sorted(third):
        for entry in _top_level_entries(name):
            target = here / entry
            if target.exists() and not (site / entry).exists():
                (site / entry).symlink_to(target)
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps",
                    "--no-index", "--disable-pip-version-check", *map(str, wheels)],
                   check=True, capture_output=True, text=True)
    check = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "check",
                            "--disable-pip-version-check"], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr

    modules = [m for m in _public_modules(wheel)
               if m not in need_extras and not any(m.startswith(e + ".") for e in need_extras)]
    assert modules, f"no public module found in {dist}'s wheel"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba_cache")
    run = subprocess.run([str(python), "-I", "-c", IMPORT_CHECK, ",".join(modules), ",".join(sorted(forbidden)),
                          SMOKE.get(case, "")],
                         capture_output=True, text=True, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    # the package came from the installed wheel, not from this checkout
    assert all(str(ROOT) not in line for line in run.stdout.splitlines()), run.stdout
