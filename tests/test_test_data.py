"""tests/data: every file is listed in its README with the sha256 it has, the set stays small, and no
tracked file points outside the checkout."""

from __future__ import annotations

import hashlib
import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"
ROW = re.compile(r"^\| (\S+) \| (\d+) \|.*`([0-9a-f]{64})` \|$")


def _listed() -> dict[str, tuple[int, str]]:
    rows = {}
    for line in (DATA / "README.md").read_text().splitlines():
        m = ROW.match(line)
        if m:
            assert m.group(1) not in rows, f"README.md lists {m.group(1)} twice"
            rows[m.group(1)] = (int(m.group(2)), m.group(3))
    return rows


def _files() -> list[Path]:
    return sorted(p for p in DATA.rglob("*") if p.is_file() and p.name != "README.md")


def test_every_file_is_listed_with_its_size_and_sha256():
    listed = _listed()
    files = {p.relative_to(DATA).as_posix(): p for p in _files()}
    assert sorted(listed) == sorted(files)
    for name, path in files.items():
        data = path.read_bytes()
        assert (len(data), hashlib.sha256(data).hexdigest()) == listed[name], name


def test_the_set_stays_small():
    total = sum(p.stat().st_size for p in DATA.rglob("*") if p.is_file())
    assert total < 10_000_000, f"tests/data holds {total} bytes"


def test_no_tracked_file_points_outside_the_checkout():
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("needs a git checkout (git ls-files) to know the tracked files")
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    needles = [b"../" + b"shared", b"/" + b"work/"]  # split so that this file does not hold them
    offenders = []
    for name in tracked.decode().split("\0"):
        path = REPO / name
        if not name or not path.is_file():
            continue
        text = path.read_bytes()
        if b"\0" in text[:8192]:
            continue  # binary data
        offenders += [f"{name}: {n.decode()}" for n in needles if n in text]
    assert not offenders
