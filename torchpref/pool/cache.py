"""The pool cache of ``torchpref run``: one folder per pool identity, filled once, shared safely."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from ..errors import PoolError
from .build import build_locked, pool_lock
from .format import DEFAULT_CHUNK, read_manifest_file
from .plan import make_plan
from .query_pool import QueryPool
from .simulate import default_chunk

if TYPE_CHECKING:
    from ..envs import Task

# The cache key names the pool's numbers, which format 2 keeps identical to format 1.
_CACHE_KEY_VERSION = 1


def cache_dir() -> Path:
    """Where ``torchpref run`` keeps pools: ``$TORCHPREF_CACHE`` or ``~/.cache/torchpref``."""
    root = os.environ.get("TORCHPREF_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "torchpref"
    )
    return Path(root) / "pools"


def cache_key(
    spec: dict, size: int | None, seed: int, chunk_size: int = DEFAULT_CHUNK, pairs_from: int | None = None
) -> str:
    """A readable, collision-safe folder name for a pool's identity."""
    blob = json.dumps([spec, size, seed, chunk_size, _CACHE_KEY_VERSION, pairs_from], sort_keys=True).encode()
    kind = f"-pairs{pairs_from}" if pairs_from is not None else ""
    return f"{spec['task']}-K{size}{kind}-seed{seed}-{hashlib.sha256(blob).hexdigest()[:12]}"


def cached_pool(
    task: Task,
    size: int | None,
    seed: int,
    *,
    pairs_from: int | None = None,
    device: str | torch.device = "cpu",
    progress: bool = True,
    chunk_size: int | None = None,
    workers: int = 1,
    desc: str | None = None,
    trajectories: bool = False,
) -> tuple[QueryPool, Path, bool]:
    """Load the pool for ``(task, size, seed, pairs_from)`` from the cache, building it if missing.

    Safe for concurrent callers (two ``torchpref run``s on one cache entry): they take the
    entry's lock, so one builds and the others wait and load. A damaged entry is repaired
    (chunks that verify are kept, a damaged manifest is replaced). With ``trajectories`` an
    entry stored without them is rebuilt with them (an entry with them serves either way).

    Returns:
        ``(pool, directory, was_cached)``.
    """
    chunk_size = chunk_size or default_chunk(task)
    plan = make_plan(task, size, seed, chunk_size, pairs_from, trajectories)
    directory = cache_dir() / cache_key(task.spec(), size, seed, chunk_size, pairs_from)
    directory.mkdir(parents=True, exist_ok=True)
    with pool_lock(directory, progress):
        pool, reused = build_locked(
            plan, task, directory, workers, "process", progress, device, QueryPool.load,
            replace_foreign=True, desc=desc,
        )  # fmt: skip
    return pool, directory, reused


def cache_entry(
    task: Task, size: int | None, seed: int, *, pairs_from: int | None = None, chunk_size: int | None = None
) -> tuple[Path, bool]:
    """The cache folder ``cached_pool`` uses for these settings, and whether a complete pool is there."""
    chunk_size = chunk_size or default_chunk(task)
    directory = cache_dir() / cache_key(task.spec(), size, seed, chunk_size, pairs_from)
    try:
        complete = read_manifest_file(directory).get("complete", True) is True
    except (PoolError, OSError, KeyError, TypeError):
        complete = False
    return directory, complete
