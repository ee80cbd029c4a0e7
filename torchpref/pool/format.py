"""The pool format on disk: names, content hashes, strict safetensors reads and atomic writes.

A pool directory holds ``manifest.json``, one ``chunk_NNNNN.safetensors`` per chunk and, for a
``pairs_from`` pool, ``pairs.safetensors`` (the format is described in :mod:`torchpref.pool`).
This module writes those files (each through a temporary file renamed into place) and reads them
back strictly: :func:`read_safetensors` parses a file field by field and raises :class:`Damage`
with a phrase that follows the file's name, never another error. What each file of a pool must
hold is checked by :class:`torchpref.pool.layout.Layout`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..atomic import write_bytes
from ..checks import check_integer
from ..errors import PoolError, PoolNotFoundError, TorchprefError

MANIFEST = "manifest.json"
PAIRS_FILE = "pairs.safetensors"
LOCK_FILE = ".lock"
FORMAT_VERSION = 2
DEFAULT_CHUNK = 10_000
FIX = "rebuild it with the same command"  # the way out named by damage errors
# chunk tensors of recorded trajectories (``trajectories=True``); "actions" only where recorded
TRAJECTORY_KEYS = ("states_varying", "states_constant", "states_columns", "lengths")


def chunk_name(index: int) -> str:
    """``chunk_NNNNN.safetensors``, the file name of chunk ``index``."""
    return f"chunk_{index:05d}.safetensors"


def chunk_path(directory: Path, index: int) -> Path:
    """The path of chunk ``index`` in the pool ``directory``."""
    return directory / chunk_name(index)


CHUNK_RE = re.compile(r"^chunk_(\d{5,})\.safetensors$")


DTYPES = {  # safetensors dtype code -> (name, bytes per element)
    "F64": ("float64", 8),
    "F32": ("float32", 4),
    "F16": ("float16", 2),
    "BF16": ("bfloat16", 2),
    "I64": ("int64", 8),
    "I32": ("int32", 4),
    "I16": ("int16", 2),
    "I8": ("int8", 1),
    "U8": ("uint8", 1),
    "BOOL": ("bool", 1),
}
_CODES = {torch.float32: "F32", torch.int64: "I64"}
_TORCH = {"F32": torch.float32, "I64": torch.int64}
_MAX_HEADER = 100_000_000


def content_hash(tensors: dict[str, Tensor]) -> str:
    """SHA-256 of ``tensors``: for each key in sorted order, ``name:dtype:shape;`` then its bytes.

    Args:
        tensors: CPU float32 or int64 tensors by name.

    Returns:
        64 lowercase hex digits.

    >>> content_hash({"x": torch.zeros(2)})[:12]
    '1d8b39bbbac5'
    """
    h = hashlib.sha256()
    for key in sorted(tensors):
        t = tensors[key].detach().cpu().contiguous()
        h.update(_hash_line(key, _CODES[t.dtype], tuple(t.shape)))
        if t.numel():
            h.update(memoryview(t.numpy()).cast("B"))
    return h.hexdigest()


def _hash_line(key: str, code: str, shape: tuple[int, ...]) -> bytes:
    return f"{key}:{code}:{','.join(str(s) for s in shape)};".encode()


def file_metadata(seed, index: int | None, kind: str, task: str) -> dict[str, str]:
    """The safetensors metadata a pool file carries (``rows`` and ``sha256`` are added on write)."""
    out = {"format": str(FORMAT_VERSION), "seed": str(seed), "kind": kind, "task": str(task)}
    if index is not None:
        out["chunk"] = str(index)
    return out


def write_chunk(directory: Path, index: int, chunk: dict[str, Tensor], *, seed, kind: str, task: str) -> dict:
    """Write chunk ``index`` atomically; returns its ``{"rows", "sha256"}`` for the manifest."""
    return write_tensors(chunk_path(directory, index), chunk, file_metadata(seed, index, kind, task))


def write_tensors(path: Path, tensors: dict[str, Tensor], metadata: dict[str, str]) -> dict[str, Any]:
    """Write ``tensors`` to ``path`` atomically with ``metadata``; returns ``{"rows", "sha256"}``."""
    from safetensors.torch import save

    tensors = {k: tensors[k].detach().cpu().contiguous() for k in sorted(tensors)}
    rows = int(tensors.get("features", next(iter(tensors.values()))).shape[0])
    digest = content_hash(tensors)
    data = save(tensors, metadata=dict(metadata, rows=str(rows), sha256=digest))
    write_bytes(path, data)
    return {"rows": rows, "sha256": digest}


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` to ``path`` atomically as indented JSON with sorted keys."""
    write_bytes(path, json.dumps(data, indent=2, sort_keys=True).encode())


def remove_stale_temporaries(directory: Path) -> None:
    """Temporary files of writers that died (only called with the pool's lock held)."""
    for p in directory.glob("*.tmp"):
        if p.name.startswith(("chunk_", MANIFEST, PAIRS_FILE)):
            with contextlib.suppress(OSError):
                p.unlink()


def remove_chunks_beyond(directory: Path, count: int) -> None:
    """Remove the chunk files numbered ``count`` and above (only with the pool's lock held)."""
    for name in os.listdir(directory):
        m = CHUNK_RE.match(name)
        if m and int(m.group(1)) >= count:
            with contextlib.suppress(OSError):
                (directory / name).unlink()


class Damage(Exception):
    """What is wrong with one file, worded to follow its name."""


@dataclass
class SafeTensors:
    """One safetensors file read whole: its metadata and, per tensor, dtype, shape and byte span."""

    buf: bytearray
    metadata: dict[str, str]
    entries: dict[str, tuple[str, tuple[int, ...], int, int]]  # name -> (code, shape, start, end)

    def digest(self) -> str:
        """:func:`content_hash` of the file's tensors, from the bytes read (no copy)."""
        h = hashlib.sha256()
        view = memoryview(self.buf)
        for key in sorted(self.entries):
            code, shape, start, end = self.entries[key]
            h.update(_hash_line(key, code, shape))
            h.update(view[start:end])
        return h.hexdigest()

    def tensor(self, key: str) -> Tensor:
        """Tensor ``key``, a view of the bytes read where its offset is aligned (else a copy)."""
        code, shape, start, end = self.entries[key]
        if start == end:
            return torch.empty(shape, dtype=_TORCH[code])
        if start % DTYPES[code][1]:  # unaligned: copy
            return torch.frombuffer(bytes(self.buf[start:end]), dtype=_TORCH[code]).reshape(shape)
        n = (end - start) // DTYPES[code][1]
        return torch.frombuffer(self.buf, dtype=_TORCH[code], count=n, offset=start).reshape(shape)


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = {}
    for k, v in pairs:
        if k in out:
            raise Damage(f"has a header naming '{k}' twice")
        out[k] = v
    return out


def read_safetensors(path: Path) -> SafeTensors:
    """Read and parse a safetensors file strictly; raises ``Damage`` (never another error)."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            buf = bytearray(size)
            got = f.readinto(buf)
    except FileNotFoundError:
        raise Damage("is missing") from None
    except IsADirectoryError:
        raise Damage("is a directory, not a file") from None
    except OSError as err:
        raise Damage(f"cannot be read ({err.strerror or err})") from None
    if got != size:
        raise Damage(f"changed while it was read ({got} of {size} bytes)")
    if size == 0:
        raise Damage("is empty")
    if size < 8:
        raise Damage(f"is truncated ({size} bytes)")
    (n,) = struct.unpack("<Q", bytes(buf[:8]))
    if n < 2 or n > _MAX_HEADER or 8 + n > size:
        raise Damage(
            f"is truncated or not a safetensors file (its header claims {n} bytes, the file has {size})"
        )
    try:
        header = json.loads(bytes(buf[8 : 8 + n]).decode("utf-8"), object_pairs_hook=_no_duplicates)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise Damage("has an unreadable header (not valid JSON)") from None
    if not isinstance(header, dict):
        raise Damage("has a header that is not a JSON object")
    metadata = header.pop("__metadata__", {})
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise Damage("has metadata that is not a map of strings")
    base = 8 + n
    entries: dict[str, tuple[str, tuple[int, ...], int, int]] = {}
    spans = []
    for key, e in header.items():
        if not isinstance(e, dict) or set(e) != {"dtype", "shape", "data_offsets"}:
            raise Damage(f"has a malformed header entry '{key}'")
        code, shape, offsets = e["dtype"], e["shape"], e["data_offsets"]
        if code not in DTYPES:
            raise Damage(f"has tensor '{key}' of an unknown dtype {code!r}")
        ints = isinstance(shape, list) and isinstance(offsets, list) and len(offsets) == 2
        ints = ints and all(is_int(v, 0) for v in shape + offsets)
        if not ints:
            raise Damage(f"has a malformed shape or offsets for tensor '{key}'")
        start, end = offsets
        if end < start or base + end > size:
            raise Damage(f"is truncated (tensor '{key}' needs bytes up to {base + end}, the file has {size})")
        if end - start != math.prod(shape) * DTYPES[code][1]:
            raise Damage(f"has tensor '{key}' whose byte span does not match its shape {tuple(shape)}")
        entries[key] = (code, tuple(shape), base + start, base + end)
        spans.append((start, end))
    spans.sort()
    at = 0
    for start, end in spans:
        if start != at:
            raise Damage("has overlapping or gapped tensor data")
        at = end
    if base + at != size:
        raise Damage(f"has {size - base - at} bytes after its tensor data")
    return SafeTensors(buf, metadata, entries)


def one_line(err: BaseException) -> str:
    """The first line of ``err``'s message (its type's name if it has none)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def read_manifest_file(directory: Path) -> dict[str, Any]:
    """``manifest.json`` as a dict, or a one-line PoolError (PoolNotFoundError when absent)."""
    path = directory / MANIFEST
    if not path.exists() and not path.is_symlink():
        where = "no such directory" if not directory.exists() else f"missing {MANIFEST}"
        raise PoolNotFoundError(f"no pool in {directory} ({where})")
    try:
        text = path.read_bytes().decode("utf-8")
    except IsADirectoryError:
        raise PoolError(f"pool {directory} is damaged: {MANIFEST} is a directory; {FIX}") from None
    except FileNotFoundError:
        raise PoolNotFoundError(f"no pool in {directory} ({MANIFEST} is a broken link)") from None
    except OSError as err:
        raise PoolError(f"pool {directory}: {MANIFEST} cannot be read ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise PoolError(f"pool {directory} is damaged: {MANIFEST} is not UTF-8 text; {FIX}") from None
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as err:
        raise PoolError(
            f"pool {directory} is damaged: {MANIFEST} is not valid JSON "
            f"({err.msg} at line {err.lineno}); {FIX}"
        ) from None
    if not isinstance(manifest, dict):
        raise PoolError(
            f"pool {directory} is damaged: {MANIFEST} holds a JSON {type(manifest).__name__}, "
            f"not an object; {FIX}"
        )
    return manifest


def is_int(v, low: int = 0) -> bool:
    """Whether ``v`` (read from a file) passes :func:`~torchpref.checks.check_integer`."""
    try:
        check_integer(v, "value", low=low)
    except TorchprefError:
        return False
    return True
