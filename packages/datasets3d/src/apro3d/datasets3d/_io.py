"""Whole-file writes: a temporary file in the target folder, then ``os.replace``.

The temporary file is created with mode 0666 minus the umask, as ``open`` would (``tempfile.mkstemp``
makes 0600 files, which a shared results folder cannot read).
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

__all__ = ["write_bytes_atomic", "write_text_atomic", "open_temp_beside"]


def open_temp_beside(path: Path) -> tuple[int, Path]:
    """A new temporary file ``.NAME.XXXXXXXX.tmp`` beside ``path``: ``(fd open for writing, its path)``."""
    path = Path(path)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{path.parent}: no free temporary name for {path.name}")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` whole: a temporary file in the same folder, then ``os.replace``."""
    write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    path = Path(path)
    fd, tmp = open_temp_beside(path)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
