"""Whole-file writes for everything the app writes: a temporary file beside the target, then
``os.replace``, so a reader never sees half a checkpoint, config, picture or JSON file.

The temporary file is created with mode 0666 minus the umask (``tempfile.mkstemp`` would make every
result 0600), and both it and its folder are fsynced, so that after a power cut the new name points at
whole data. A write killed half-way leaves ``.NAME.XXXXXXXX.tmp`` behind; ``remove_stale_temps`` clears
those of given names when a run starts.
"""

from __future__ import annotations

import os
import re
import secrets
from collections.abc import Callable, Iterable
from pathlib import Path

__all__ = ["atomic_write", "write_text_atomic", "remove_stale_temps"]

_TEMP = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")


def _create_temp(folder: Path, name: str) -> Path:
    for _ in range(100):
        tmp = folder / f".{name}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(f"{folder}: no free temporary name for {name}")


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    if os.name == "posix":  # a folder cannot be opened for fsync on Windows
        _fsync_path(folder)


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """``write(tmp_path)`` fills a temporary file, which is fsynced and then replaces ``path`` in one step
    (the folder fsynced too)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _create_temp(path.parent, path.name)
    try:
        write(str(tmp))
        _fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def remove_stale_temps(folder: str | os.PathLike, names: Callable[[str], bool] | Iterable[str]) -> list[Path]:
    """Delete the temporary files that interrupted ``atomic_write`` calls left in ``folder`` for targets
    whose name is in ``names`` (or for which ``names(name)`` is true); returns what was removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    wanted = names if callable(names) else set(names).__contains__
    removed = []
    for entry in folder.iterdir():
        match = _TEMP.match(entry.name)
        if match and wanted(match.group("name")) and entry.is_file():
            entry.unlink(missing_ok=True)
            removed.append(entry)
    return removed
