"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Every write goes to a temporary file next to the target, unique to its writer (process id and a
random token), and is renamed over the target with ``os.replace``; a writer that dies leaves at
most a ``*.tmp`` file, never a truncated target.

>>> import tempfile, pathlib
>>> path = pathlib.Path(tempfile.mkdtemp()) / "note.txt"
>>> write_bytes(path, b"hello"); path.read_bytes()
b'hello'
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

__all__ = ["temporary_path", "write_bytes"]


def temporary_path(path: Path) -> Path:
    """A temporary file name next to ``path`` unique to this writer: ``NAME.PID.TOKEN.tmp``."""
    return path.with_name(f"{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


def write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` atomically, through a temporary file unique to this writer.

    Args:
        path: the target file (its folder must exist).
        data: the bytes to write.
        fsync: flush the bytes to the disk before the rename, so that a crash of the machine,
            not only of the process, leaves either the old file or the new one.
    """
    path = Path(path)
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)  # atomic: a killed writer never leaves a half-written file
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
