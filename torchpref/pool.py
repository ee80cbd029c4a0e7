"""Query pools: K pre-simulated query pairs of a task, as tensors, built reproducibly in chunks.

A pool depends only on the task, its options, the pool size and the pool seed: chunk ``c`` is
drawn from a generator seeded with ``(pool seed, c)``, so the pool is the same whichever
process (or how many) builds it. On disk a pool is a directory holding ``manifest.json`` and
one safetensors file of plain tensors per chunk; nothing is pickled.

Two kinds of pool:

- ``independent`` (the paper's): each pair's two sides are drawn independently, uniformly
  inside the task's bounds;
- ``pairs_from``: ``N`` trajectories are simulated once and the pool holds all their
  ``N (N - 1) / 2`` pairs (or a seeded subsample), which makes large pools of expensive
  simulators cheap; its pairs share sides, so they are not independent.

Pairs whose sides give (nearly) identical, finite features are dropped: such a pair is
uninformative and is a maximiser of volume removal under Bradley-Terry. Non-finite features
are refused when the pool is built.

Pool format 2 (format 1 pools still load, with structure checks only; they have no hashes):

- ``manifest.json`` adds ``"format": 2``, ``"input_dim"`` (``z``, or ``null`` for a pool of
  features alone), ``"feature_dim"`` (``d``) and ``"chunk_info"``: per chunk
  ``{"rows": r, "sha256": h}``, where ``h`` is :func:`content_hash` of the chunk's tensors.
  A ``pairs_from`` pool also has ``"pairs_info": {"rows": K, "sha256": h}`` and
  ``"dropped_identical"``.
- Each ``chunk_NNNNN.safetensors`` holds float32 ``features [r, sides, d]`` (and ``inputs
  [r, sides, z]``; ``sides`` is 2, or 1 for a ``pairs_from`` pool's trajectories) and carries
  in its safetensors metadata the format, pool seed, chunk number, kind, task, rows and its
  own content hash, so a chunk verifies on its own (a resumed build relies on that).
- A ``pairs_from`` pool stores ``pairs.safetensors``: int64 ``pairs [K, 2]``, the indices of
  each pair's two sides in the per-trajectory table, so loading never re-draws them.
- A pool built with ``trajectories=True`` (``torchpref pool --trajectories``) has
  ``"trajectories": true`` and ``"trajectory_shape": {"steps": T, "state_dim": s,
  "action_dim": a or null}`` in its manifest, and each chunk also holds its rollouts
  (:class:`~torchpref.features.RawTrajectories` split by chunk): float32 ``states_varying
  [r, sides, T, v]``, ``states_constant [T, c]`` (the state columns equal in every trajectory of
  the chunk, stored once), int64 ``states_columns [s]`` (where each state column is), int64
  ``lengths [r, sides]`` and, where the task records actions, float32 ``actions [r, sides, T,
  a]``. They are covered by the chunk's content hash like the features. A ``pairs_from`` pool
  keeps them per trajectory (its ``N`` rows), not per pair. Without the flag the chunks hold none.

The hash is a *content* hash: SHA-256 over, for each tensor in sorted key order, a short
``name:dtype:shape;`` line and then the tensor's raw little-endian bytes. It is computed from
the in-memory tensors just before they are saved (by the process that writes the chunk), and
on load from the bytes of the one read of the file, without a copy. Everything else in the
file (its header) is parsed and checked field by field, so a single flipped bit anywhere is
refused.

Builders of one pool directory take an exclusive ``fcntl.flock`` on ``.lock`` in it, so
concurrent builds (or ``torchpref run``s filling one cache entry) wait for each other and then
share the finished chunks; every write goes to a temporary file unique to its writer and is
renamed into place atomically.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import platform
import re
import struct
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from .atomic import write_bytes
from .checks import all_finite, check_finite, check_integer
from .errors import (
    PoolError,
    PoolNotFoundError,
    TorchprefError,
    UnsupportedError,
    UnsupportedOperationError,
)
from .resources import available_memory_bytes, estimate_pool_bytes, human_bytes
from .workers import run_processes, run_ray

if TYPE_CHECKING:
    from .envs import Rollout, Task
    from .features.trajectories import RawTrajectories

try:  # POSIX only; elsewhere builds of one pool are not serialised
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

MANIFEST = "manifest.json"
PAIRS_FILE = "pairs.safetensors"
LOCK_FILE = ".lock"
FORMAT_VERSION = 2
DEFAULT_CHUNK = 10_000
MIN_PSI_NORM = 1e-6
# The cache key names the pool's numbers, which format 2 keeps identical to format 1.
_CACHE_KEY_VERSION = 1
_FIX = "rebuild it with the same command"
# chunk tensors of recorded trajectories (``trajectories=True``); "actions" only where recorded
TRAJECTORY_KEYS = ("states_varying", "states_constant", "states_columns", "lengths")

log = logging.getLogger(__name__)


def chunk_seed(seed: int, index: int, stream: str = "pool") -> int:
    """A 63-bit seed for chunk ``index`` of the pool with seed ``seed``."""
    words = [int(seed), int(index), *stream.encode()]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint64)[0] >> np.uint64(1))


def versions() -> dict[str, str]:
    """Versions of the packages that can change a pool's numbers."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("torchpref", "torch", "numpy", "gymnasium", "mujoco", "pytorch-kinematics"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[name] = metadata.version(name)
    return out


def simulate_chunk(
    task: Task, seed: int, index: int, rows: int, sides: int = 2, trajectories: bool = False
) -> dict[str, Tensor]:
    """Inputs and features of one chunk: ``rows`` entries of ``sides`` trajectories each.

    Args:
        task: the task to simulate.
        seed: the pool seed.
        index: the chunk number (with ``seed``, it seeds the chunk's inputs).
        rows: entries in the chunk.
        sides: trajectories per entry (2 for pairs, 1 for a ``pairs_from`` table).
        trajectories: also record the inputs' rollout (see :func:`record_trajectories`).

    Returns:
        ``{"inputs": [rows, sides, z], "features": [rows, sides, d]}`` (float32, CPU), with
        ``trajectories`` also the :data:`TRAJECTORY_KEYS` tensors (and ``actions``).

    Raises:
        PoolError: the task returned NaN or infinite features (naming task, chunk and row).
        UnsupportedError: ``trajectories`` for a task that records no states.
    """
    g = torch.Generator().manual_seed(chunk_seed(seed, index))
    inputs = task.sample_inputs(rows * sides, generator=g, dtype=torch.float32)
    rollout = None
    if trajectories:  # one simulation for both, where the task can
        try:
            features, rollout = task.features_and_rollout(inputs)
        except UnsupportedOperationError:
            raise UnsupportedError(_no_states(task)) from None
    else:
        features = task.features(inputs)
    features = features.to(torch.float32)
    if not all_finite(features):
        row = int((~torch.isfinite(features).all(dim=1)).nonzero()[0, 0]) // sides
        raise PoolError(
            f"task '{task.name}' chunk {index} row {row} has NaN or infinite features "
            f"(pool seed {seed}); the task must give finite features for every input in its bounds"
        )
    out = {
        "inputs": inputs.reshape(rows, sides, -1).contiguous(),
        "features": features.reshape(rows, sides, -1).contiguous(),
    }
    if trajectories:
        out.update(record_trajectories(task, rollout, rows, sides))
    return out


def trajectory_bytes(task: Task) -> int:
    """Bytes one stored trajectory of ``task`` takes, from one rollout: ``T x (s + a) x 4 + 8``.

    An upper bound: state columns that every trajectory shares are stored once per pool, not per
    trajectory (Driver's other car), so its stored rows are smaller.

    Raises:
        UnsupportedError: the task records no states.

    >>> from torchpref import envs
    >>> trajectory_bytes(envs.make("driver"))  # 50 steps of 8 state columns, and a length
    1608
    """
    from torchpref.envs import Task as Base

    if getattr(type(task), "_rollout", Base._rollout) is Base._rollout:
        raise UnsupportedError(_no_states(task))
    inputs = task.sample_inputs(1, generator=torch.Generator().manual_seed(0), dtype=torch.float32)
    try:
        r = task.rollout(inputs)
    except UnsupportedOperationError:
        raise UnsupportedError(_no_states(task)) from None
    width = r.states.shape[1] * (r.states.shape[2] + (0 if r.actions is None else r.actions.shape[2]))
    return 4 * width + 8


def _no_states(task: Task) -> str:
    return f"task '{task.name}' records no states (no rollout), so its pool cannot store trajectories"


def record_trajectories(task: Task, rollout: Rollout, rows: int, sides: int) -> dict[str, Tensor]:
    """``task``'s rollout of ``rows * sides`` trajectories as chunk tensors (float32 and int64, CPU).

    Returns:
        ``states_varying [rows, sides, T, v]``, ``states_constant [T, c]``, ``states_columns
        [s]``, ``lengths [rows, sides]`` and, where the task records them, ``actions [rows,
        sides, T, a]`` (see :class:`~torchpref.features.RawTrajectories`).

    Raises:
        PoolError: non-finite states.

    >>> from torchpref import envs
    >>> task = envs.make("driver")
    >>> out = record_trajectories(task, task.rollout(task.sample_inputs(6, dtype=torch.float32)), 3, 2)
    >>> out["states_varying"].shape, out["states_constant"].shape, out["lengths"].shape
    (torch.Size([3, 2, 50, 4]), torch.Size([50, 4]), torch.Size([3, 2]))
    """
    from .features.trajectories import RawTrajectories

    actions = None if rollout.actions is None else rollout.actions.detach().cpu()
    raw = RawTrajectories.from_rollout(rollout.states.detach().cpu(), rollout.lengths.cpu(), actions)
    for name, t in (("states", raw.varying), ("states", raw.constant), ("actions", raw.actions)):
        if t is not None and not all_finite(t):
            raise PoolError(f"task '{task.name}' recorded NaN or infinite {name}")
    steps = raw.varying.shape[1]
    out = {
        "states_varying": raw.varying.reshape(rows, sides, steps, -1).contiguous(),
        "states_constant": raw.constant.contiguous(),
        "states_columns": raw.columns.contiguous(),
        "lengths": raw.lengths.reshape(rows, sides).contiguous(),
    }
    if raw.actions is not None:
        out["actions"] = raw.actions.reshape(rows, sides, steps, -1).contiguous()
    return out


def _raw_from_chunks(chunks: list[dict[str, Tensor]]) -> RawTrajectories | None:
    """The chunks' trajectories as one table (rows in chunk order, then side), or None.

    A state column is kept once in ``constant`` only if every chunk found it constant with the
    same values; elsewhere it is folded into ``varying``.
    """
    if not chunks or "states_varying" not in chunks[0]:
        return None
    from .features.trajectories import RawTrajectories

    def full_index(c: dict[str, Tensor]) -> Tensor:  # [s]: column j in cat([varying, constant])
        cols = c["states_columns"]
        return torch.where(cols >= 0, cols, c["states_varying"].shape[-1] - 1 - cols)

    def constant_values(c: dict[str, Tensor]) -> Tensor:  # [T, s]: meaningful where cols < 0
        cols, const = c["states_columns"], c["states_constant"]
        if const.shape[1] == 0:
            return torch.zeros(const.shape[0], cols.numel())
        return const[:, (-1 - cols).clamp(min=0)]

    first = chunks[0]
    values = constant_values(first)
    keep = first["states_columns"] < 0
    for c in chunks[1:]:
        keep &= (c["states_columns"] < 0) & (constant_values(c) == values).all(0)
    vary_idx, const_idx = (~keep).nonzero().flatten(), keep.nonzero().flatten()
    parts = []
    for c in chunks:
        v = c["states_varying"]
        full = torch.cat([v, c["states_constant"].expand(*v.shape[:2], -1, -1)], -1)
        parts.append(full[..., full_index(c)[vary_idx]].flatten(0, 1))
    columns = torch.empty(keep.numel(), dtype=torch.int64)
    columns[vary_idx] = torch.arange(vary_idx.numel())
    columns[const_idx] = -1 - torch.arange(const_idx.numel())
    actions = torch.cat([c["actions"].flatten(0, 1) for c in chunks]) if "actions" in first else None
    return RawTrajectories(
        torch.cat(parts),
        values[:, const_idx].contiguous(),
        columns,
        torch.cat([c["lengths"].flatten() for c in chunks]),
        actions,
    )


def _raw_chunk(raw: RawTrajectories, rows: Tensor, sides: int) -> dict[str, Tensor]:
    """Chunk tensors of ``raw``'s ``rows [r * sides]`` (CPU), as :func:`record_trajectories` gives."""
    rows = rows.to(raw.varying.device)
    r, steps = rows.numel() // sides, raw.varying.shape[1]
    out = {
        "states_varying": raw.varying[rows].reshape(r, sides, steps, -1).cpu(),
        "states_constant": raw.constant.cpu(),
        "states_columns": raw.columns.cpu(),
        "lengths": raw.lengths[rows].reshape(r, sides).cpu(),
    }
    if raw.actions is not None:
        out["actions"] = raw.actions[rows].reshape(r, sides, steps, -1).cpu()
    return out


def _trajectory_shape(raw: RawTrajectories) -> dict[str, int | None]:
    """``{"steps": T, "state_dim": s, "action_dim": a or None}`` of a table, for the manifest."""
    return {
        "steps": int(raw.varying.shape[1]),
        "state_dim": raw.state_dim,
        "action_dim": None if raw.actions is None else int(raw.actions.shape[2]),
    }


@dataclass(frozen=True)
class PoolPlan:
    """What to build: the manifest minus the results; the rows of chunk ``i`` in O(1)."""

    spec: dict[str, Any]
    size: int | None
    seed: int
    chunk_size: int
    pairs_from: int | None
    trajectories: bool = False

    @property
    def total(self) -> int:
        """Rows over all chunks: pairs, or with ``pairs_from`` trajectories."""
        return self.pairs_from if self.pairs_from is not None else self.size

    @property
    def num_chunks(self) -> int:
        """Chunks in the plan (the last may be shorter)."""
        return -(-self.total // self.chunk_size)

    def chunk_rows(self, index: int) -> int:
        """Rows of chunk ``index``: ``chunk_size``, except a shorter last chunk."""
        if not 0 <= index < self.num_chunks:
            raise IndexError(f"chunk {index} is outside the plan's {self.num_chunks} chunks")
        return min(self.chunk_size, self.total - index * self.chunk_size)

    @property
    def sides(self) -> int:
        """Trajectories per row: 1 for a ``pairs_from`` plan, 2 for independent pairs."""
        return 1 if self.pairs_from is not None else 2

    @property
    def kind(self) -> str:
        """``"pairs_from"`` or ``"independent"``."""
        return "pairs_from" if self.pairs_from is not None else "independent"

    def manifest(self) -> dict[str, Any]:
        """The plan's part of the pool manifest (before any results)."""
        return {
            "format": FORMAT_VERSION,
            "task": self.spec["task"],
            "options": self.spec["options"],
            "spec": self.spec,
            "kind": self.kind,
            "size": self.size,
            "pairs_from": self.pairs_from,
            "seed": self.seed,
            "chunk_size": self.chunk_size,
            "chunks": self.num_chunks,
            "input_dim": len(self.spec["low"]) if "low" in self.spec else None,
            "feature_dim": len(self.spec["feature_names"]) if "feature_names" in self.spec else None,
            "trajectories": self.trajectories,
            "versions": versions(),
        }


def default_chunk(task: Task) -> int:
    """Pairs per chunk for ``task``: large for torch tasks, small for slow simulators."""
    return int(getattr(task, "pool_chunk", DEFAULT_CHUNK))


def _chunk_name(index: int) -> str:
    return f"chunk_{index:05d}.safetensors"


def _chunk_path(directory: Path, index: int) -> Path:
    return directory / _chunk_name(index)


_CHUNK_RE = re.compile(r"^chunk_(\d{5,})\.safetensors$")


def _check_size(name: str, value: int) -> int:
    try:
        return check_integer(value, name)
    except TorchprefError as err:
        raise PoolError(str(err)) from None


@dataclass(frozen=True)
class Trajectories:
    """The per-trajectory table of a ``pairs_from`` pool: pair ``k`` is rows ``pairs[k]``.

    Attributes:
        features: ``[N, d]`` float32 features of each simulated trajectory.
        inputs: ``[N, z]`` float32 inputs of each trajectory, or None for a pool of features.
    """

    features: Tensor
    inputs: Tensor | None = None

    def __len__(self) -> int:
        return self.features.shape[0]

    def to(self, device: str | torch.device) -> Trajectories:
        """The table on ``device``."""
        inputs = None if self.inputs is None else self.inputs.to(device)
        return Trajectories(self.features.to(device), inputs)


def _check_finite(x: Tensor, name: str) -> None:
    """:func:`torchpref.checks.check_finite`, raising a :class:`PoolError`."""
    try:
        check_finite(x, name)
    except TorchprefError as err:
        raise PoolError(str(err)) from None


class QueryPool:
    """K query pairs of one task, as tensors on a device.

    Attributes:
        inputs: ``[K, 2, z]`` float32 each side's full input (initial state, then controls), or
            None for a pool made from features alone.
        features: ``[K, 2, d]`` float32 each side's features.
        psi: ``[K, d]`` feature differences ``phi(A) - phi(B)``.
        pairs: ``[K, 2]`` int64 row indices of each pair's sides in ``trajectories`` (a
            ``pairs_from`` pool), or None (an independent pool).
        trajectories: the per-trajectory table ``pairs`` index (a ``pairs_from`` pool), or None.
        raw_trajectories: the recorded rollouts of the pool's trajectories
            (:class:`~torchpref.features.RawTrajectories`, float32 states ``[N, T, s]``), or None
            when the pool stores none: ``N = 2 K`` for an independent pool (pair ``k`` is rows
            ``2k, 2k + 1``), the ``N`` rows of ``trajectories`` for a ``pairs_from`` pool.
        manifest: where the pool came from (task spec, seed, sizes, versions).

    >>> pool = QueryPool(None, torch.zeros(3, 2, 2), {"task": "lds"})
    >>> pool.psi.shape, pool.inputs
    (torch.Size([3, 2]), None)
    """

    def __init__(
        self,
        inputs: Tensor | None,
        features: Tensor,
        manifest: dict[str, Any],
        *,
        pairs: Tensor | None = None,
        trajectories: Trajectories | None = None,
        raw_trajectories: RawTrajectories | None = None,
    ):
        if features.dim() != 3 or features.shape[1] != 2:
            raise PoolError(f"pool features must be K x 2 x d, got {tuple(features.shape)}")
        if inputs is not None:
            if inputs.dim() != 3 or inputs.shape[:2] != features.shape[:2]:
                raise PoolError(
                    f"pool inputs must be K x 2 x z matching features {tuple(features.shape)}, "
                    f"got {tuple(inputs.shape)}"
                )
            _check_finite(inputs, "pool inputs")
        _check_finite(features, "pool features")
        if pairs is not None and (
            pairs.dtype != torch.int64 or pairs.dim() != 2 or pairs.shape != (features.shape[0], 2)
        ):
            raise PoolError(
                f"pool pairs must be int64 K x 2 with K = {features.shape[0]}, "
                f"got {pairs.dtype} {tuple(pairs.shape)}"
            )
        if raw_trajectories is not None:
            per_trajectory = pairs is not None and trajectories is not None
            n = len(trajectories) if per_trajectory else 2 * features.shape[0]
            if len(raw_trajectories) != n:
                what = "its trajectories" if per_trajectory else "2 K, the sides of its K pairs"
                raise PoolError(
                    f"pool raw_trajectories has {len(raw_trajectories)} rows, expected {n} ({what})"
                )
        self.inputs, self.features, self.manifest = inputs, features, manifest
        self.pairs, self.trajectories = pairs, trajectories
        self.raw_trajectories = raw_trajectories
        self.psi = features[:, 0] - features[:, 1]

    def __len__(self) -> int:
        return self.psi.shape[0]

    def __repr__(self) -> str:
        return f"QueryPool(task={self.task_name!r}, K={len(self)}, d={self.dim}, device={self.device})"

    @property
    def task_name(self) -> str | None:
        """The registry name of the pool's task, or None for a pool made from features alone."""
        return self.manifest["task"]

    @property
    def has_task(self) -> bool:
        """Whether the pool was simulated from a task (False: made by ``from_features``)."""
        return self.manifest.get("task") is not None

    @property
    def spec(self) -> dict[str, Any]:
        """The task spec the pool was built for (see ``Task.spec``)."""
        return self.manifest["spec"]

    @property
    def dim(self) -> int:
        """``d``, the feature dimension."""
        return self.psi.shape[1]

    @property
    def device(self) -> torch.device:
        """Where the pool's tensors live."""
        return self.psi.device

    def to(self, device: str | torch.device) -> QueryPool:
        """The pool on ``device`` (this pool itself when it is there already)."""
        if torch.device(device) == self.device:
            return self
        return QueryPool(
            None if self.inputs is None else self.inputs.to(device),
            self.features.to(device),
            self.manifest,
            pairs=None if self.pairs is None else self.pairs.to(device),
            trajectories=None if self.trajectories is None else self.trajectories.to(device),
            raw_trajectories=None if self.raw_trajectories is None else self.raw_trajectories.to(device),
        )

    def make_task(self, purpose: str = "simulate new behaviour") -> Task:
        """A fresh task object for this pool's spec.

        Args:
            purpose: what the task is needed for, worded for the error a task-less pool raises.

        Raises:
            UnsupportedError: the pool was made from features alone, so it has no task.
        """
        from torchpref import envs

        if not self.has_task:
            raise UnsupportedError(no_task_message(self.manifest, purpose))
        return envs.make(self.task_name, **self.manifest["options"])

    # ---- building ------------------------------------------------------------------------
    @classmethod
    def sample(
        cls,
        task: Task,
        size: int,
        seed: int = 0,
        *,
        chunk_size: int | None = None,
        device: str | torch.device = "cpu",
        progress: bool = False,
        trajectories: bool = False,
    ) -> QueryPool:
        """Build a pool of ``size`` independent pairs in memory (one process).

        Args:
            task: a ``torchpref.envs.Task``.
            size: K, the number of pairs requested (near-identical pairs are dropped).
            seed: the pool seed.
            chunk_size: pairs per chunk (part of the pool's identity).
            device: where the returned tensors live.
            progress: show a progress bar.
            trajectories: also record each side's rollout in ``raw_trajectories`` (``2 K`` rows).

        Raises:
            PoolError: bad sizes, a pool too large for memory, non-finite features.
            UnsupportedError: ``trajectories`` for a task that records no states.

        >>> from torchpref import envs
        >>> pool = QueryPool.sample(envs.make("lds", dim=2), 50, seed=0)
        >>> pool, pool.inputs.shape, pool.psi.shape
        (QueryPool(task='lds', K=50, d=2, device=cpu), torch.Size([50, 2, 2]), torch.Size([50, 2]))
        """
        plan = _plan(task, size, seed, chunk_size or default_chunk(task), None, trajectories)
        chunks = _run_chunks(plan, task, range(plan.num_chunks), progress=progress)
        return _assemble(plan, [chunks.pop(i) for i in range(plan.num_chunks)], device)

    @classmethod
    def build(
        cls,
        task: Task,
        directory: str | os.PathLike,
        size: int | None = None,
        seed: int = 0,
        *,
        pairs_from: int | None = None,
        chunk_size: int | None = None,
        workers: int = 1,
        backend: str = "process",
        progress: bool = True,
        device: str | torch.device = "cpu",
        trajectories: bool = False,
    ) -> QueryPool:
        """Build a pool into ``directory``, writing each chunk as it finishes.

        A build that was stopped resumes where it stopped: chunk files already there are kept
        if they verify (content hash, seed, chunk number, rows, shapes) and rebuilt if not. The
        result is the same whatever ``workers`` or ``backend``. Concurrent builds of one
        directory wait for each other (a lock on ``directory/.lock``) and share its chunks.

        Args:
            task: a ``torchpref.envs.Task``.
            directory: the pool directory (created; must not hold another pool).
            size: K independent pairs, or with ``pairs_from`` an optional subsample size.
            seed: the pool seed.
            pairs_from: simulate this many trajectories and form all their pairs.
            chunk_size: pairs (or trajectories) per chunk.
            workers: parallel processes (``backend="process"``) or Ray tasks in flight.
            backend: ``"process"`` (local processes) or ``"ray"`` (a Ray cluster).
            progress: show a progress bar.
            device: where the returned pool lives.
            trajectories: also store each trajectory's rollout in the chunks (loaded as
                ``raw_trajectories``); chunks of an earlier build without them are rebuilt.

        Raises:
            PoolError: bad sizes, too large for memory, non-finite features, another pool or a
                damaged manifest in ``directory``.
            UnsupportedError: ``trajectories`` for a task that records no states.

        >>> import tempfile; from torchpref import envs
        >>> with tempfile.TemporaryDirectory() as d:
        ...     len(QueryPool.build(envs.make("lds", dim=2), d, 30, chunk_size=10, progress=False))
        30
        """
        plan = _plan(task, size, seed, chunk_size or default_chunk(task), pairs_from, trajectories)
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        with _pool_lock(directory, progress):
            return _build_locked(plan, task, directory, workers, backend, progress, device)[0]

    # ---- disk ----------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        """Write the pool as ``manifest.json`` plus chunk files of plain tensors (format 2).

        The pool is saved as independent pairs (a ``pairs_from`` pool's pairs are expanded, its
        ``raw_trajectories`` too); chunk files of an earlier pool beyond the new count are removed.
        """
        if not isinstance(self.manifest.get("spec"), dict):
            raise PoolError(
                "this pool's manifest has no task spec, so it cannot be saved; add manifest['spec']"
            )
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        if not self.has_task and self.pairs is not None and self.trajectories is not None:
            return _save_feature_pairs(self, directory)
        manifest = dict(self.manifest, kind="independent", pairs_from=None, complete=True)
        manifest.pop("pairs_info", None)
        manifest.pop("dropped_identical", None)
        manifest.pop("trajectory_shape", None)
        raw = self.raw_trajectories
        order = None
        if raw is not None:  # row 2k + j of the saved table is side j of pair k
            order = self.pairs.reshape(-1) if self.pairs is not None else torch.arange(2 * len(self))
            manifest["trajectory_shape"] = _trajectory_shape(raw)
        manifest["trajectories"] = raw is not None
        chunk = int(manifest.get("chunk_size") or DEFAULT_CHUNK)
        starts = range(0, len(self), chunk)
        seed = manifest.get("seed", 0)
        with contextlib.suppress(FileNotFoundError):
            (directory / MANIFEST).unlink()  # no manifest describes half-written chunks
        infos = []
        for i, s in enumerate(starts):
            part = {"features": self.features[s : s + chunk].cpu()}
            if self.inputs is not None:
                part["inputs"] = self.inputs[s : s + chunk].cpu()
            if raw is not None:
                part.update(_raw_chunk(raw, order[2 * s : 2 * (s + chunk)], 2))
            infos.append(_write_chunk(directory, i, part, seed=seed, kind="saved", task=self.task_name))
        _remove_chunks_beyond(directory, len(starts))
        manifest.setdefault("size", len(self))
        manifest.update(
            format=FORMAT_VERSION,
            seed=seed,
            chunk_size=chunk,
            chunks=len(starts),
            saved_rows=[info["rows"] for info in infos],
            chunk_info=infos,
            input_dim=None if self.inputs is None else int(self.inputs.shape[2]),
            feature_dim=int(self.features.shape[2]),
        )
        _write_json(directory / MANIFEST, manifest)
        return directory

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike,
        spec: dict | None = None,
        device: str | torch.device = "cpu",
        verify: bool = True,
    ) -> QueryPool:
        """Read a pool directory, checking every chunk.

        Args:
            directory: written by ``save`` or ``build``.
            spec: if given, the task spec the pool must have been built for.
            device: where the tensors go.
            verify: check each chunk's content hash (the only costly check; shapes, dtypes,
                metadata and counts are always checked). Format 1 pools have no hashes.

        Raises:
            PoolNotFoundError: no pool there. PoolError: incomplete, built for another spec, or
                damaged (one line naming the file and what differs).
        """
        layout = _Layout.read(Path(directory))
        if spec is not None and _spec_identity(layout.manifest["spec"]) != _spec_identity(spec):
            raise PoolError(
                f"the pool in {layout.directory} was built for {_describe_spec(layout.manifest['spec'])}, "
                f"not for {_describe_spec(spec)}"
            )
        chunks = [layout.read_chunk(i, verify) for i in range(layout.chunks)]
        manifest = layout.manifest
        if layout.kind == "saved":
            features = torch.cat([c["features"] for c in chunks])
            inputs = torch.cat([c["inputs"] for c in chunks]) if layout.input_dim is not None else None
            raw = _raw_from_chunks(chunks)
            del chunks
            return cls(
                None if inputs is None else inputs.to(device),
                features.to(device),
                manifest,
                raw_trajectories=None if raw is None else raw.to(device),
            )
        pairs = layout.read_pairs(verify) if layout.fmt >= 2 and layout.kind == "pairs_from" else None
        return _assemble(layout.plan, chunks, device, manifest, pairs=pairs)

    # ---- features computed elsewhere ------------------------------------------------------
    @classmethod
    def from_features(
        cls,
        phi_a: Tensor | np.ndarray | None = None,
        phi_b: Tensor | np.ndarray | None = None,
        *,
        psi: Tensor | np.ndarray | None = None,
        phi: Tensor | np.ndarray | None = None,
        pairs: Tensor | np.ndarray | None = None,
        inputs: Tensor | np.ndarray | None = None,
        ids: list | None = None,
        meta: dict[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> QueryPool:
        """A pool of features computed elsewhere: no task, so no simulation, render or synthesis.

        Give one of: ``phi_a`` and ``phi_b`` (``[K, d]`` each, the two sides of each query);
        ``psi`` alone (``[K, d]`` differences, stored as sides ``(psi, 0)``); or ``phi``
        (``[N, d]`` trajectories) with ``pairs`` (``[K, 2]`` row indices into ``phi``), saved in
        the ``pairs_from`` format. Pairs whose sides have (nearly) identical features are
        dropped, as in every pool; ``manifest["dropped_rows"]`` lists them.

        Args:
            phi_a: ``[K, d]`` features of each query's side A.
            phi_b: ``[K, d]`` features of each query's side B.
            psi: ``[K, d]`` feature differences ``phi(A) - phi(B)``, instead of the sides.
            phi: ``[N, d]`` features of trajectories that ``pairs`` index.
            pairs: ``[K, 2]`` integer indices into ``phi``.
            inputs: whatever produced the features, kept for reference: ``[K, 2, z]`` (or
                ``[N, z]`` with ``phi``). Optional.
            ids: ``K`` JSON values (strings or integers) naming the queries, kept in the manifest.
            meta: JSON-able notes kept in the manifest; ``meta["source"]`` describes where the
                features come from and ``meta["feature_names"]`` names them.
            device: where the tensors live.

        Returns:
            A pool whose manifest has ``"task": null``, a ``"source"`` and a spec that holds the
            content's SHA-256, so two pools of other features never pass for each other.

        Raises:
            PoolError: a wrong combination, shape, length, index or a NaN (naming the row).

        >>> pool = QueryPool.from_features(torch.eye(3), torch.zeros(3, 3), ids=["a", "b", "c"])
        >>> pool, pool.manifest["task"], pool.manifest["ids"]
        (QueryPool(task=None, K=3, d=3, device=cpu), None, ['a', 'b', 'c'])
        """
        meta = dict(meta or {})
        given = {
            k for k, v in (("phi_a", phi_a), ("phi_b", phi_b), ("psi", psi), ("phi", phi)) if v is not None
        }
        if given == {"phi_a", "phi_b"}:
            a, b = _feature_matrix(phi_a, "phi_a"), _feature_matrix(phi_b, "phi_b")
            _same_shape(a, "phi_a", b, "phi_b")
            features, kind = torch.stack([a, b], 1), "independent"
        elif given == {"psi"}:
            p = _feature_matrix(psi, "psi")
            features, kind = torch.stack([p, torch.zeros_like(p)], 1), "independent"
        elif given == {"phi"}:
            if pairs is None:
                raise PoolError("phi needs pairs [K, 2] (row indices into phi)")
            table, kind = _feature_matrix(phi, "phi"), "pairs_from"
        else:
            raise PoolError(
                "give phi_a and phi_b, or psi alone, or phi with pairs; got "
                + (", ".join(sorted(given)) or "none")
            )
        if pairs is not None and kind != "pairs_from":
            raise PoolError("pairs index phi; give phi [N, d] with pairs [K, 2]")
        if kind == "pairs_from":
            index = _pair_matrix(pairs, len(table))
            k = len(index)
            traj_inputs = None if inputs is None else _feature_matrix(inputs, "inputs", rows=len(table))
        else:
            k = features.shape[0]
            if inputs is not None:
                inputs = _as_float32(inputs, "inputs")
                if inputs.dim() != 3 or tuple(inputs.shape[:2]) != (k, 2):
                    raise PoolError(
                        f"inputs must be [{k}, 2, z] to match the features, got {tuple(inputs.shape)}"
                    )
                _check_rows_finite(inputs, "inputs")
        if ids is not None:
            ids = list(ids)
            if len(ids) != k:
                raise PoolError(f"ids has {len(ids)} entries but there are {k} queries")
            bad = next(
                (i for i, v in enumerate(ids) if not isinstance(v, (str, int)) or isinstance(v, bool)), None
            )
            if bad is not None:
                raise PoolError(f"ids row {bad} is {ids[bad]!r}, not a string or an integer")
        if kind == "pairs_from":
            diff = table[index[:, 0]] - table[index[:, 1]]
        else:
            diff = features[:, 0] - features[:, 1]
        overflow = ~torch.isfinite(diff).all(-1)
        if bool(overflow.any()):
            row = int(overflow.nonzero()[0])
            raise PoolError(
                f"query {row}: the difference of its two sides overflows float32 (beyond about 3.4e38); "
                "rescale the features"
            )
        same = _identical(diff)
        if bool(same.all()):
            raise PoolError(
                f"all {k} queries have two sides with identical features; a pool needs a difference"
            )
        dropped = same.nonzero()[:, 0].tolist()
        keep = ~same
        tensors: dict[str, Tensor]
        if kind == "pairs_from":
            index = index[keep]
            tensors = {"features": table, "pairs": index}
            if traj_inputs is not None:
                tensors["inputs"] = traj_inputs
        else:
            features = features[keep]
            inputs = None if inputs is None else inputs[keep].contiguous()
            tensors = {"features": features.contiguous()}
            if inputs is not None:
                tensors["inputs"] = inputs
        if ids is not None and dropped:
            ids = [v for v, s in zip(ids, same.tolist()) if not s]
        digest = hashlib.sha256(
            (content_hash(tensors) + json.dumps(ids, separators=(",", ":"))).encode()
        ).hexdigest()
        d = int(tensors["features"].shape[-1])
        names = meta.get("feature_names") or [f"phi_{i}" for i in range(d)]
        if not isinstance(names, list) or len(names) != d or not all(isinstance(n, str) for n in names):
            raise PoolError(f"meta['feature_names'] must be a list of {d} strings")
        source = str(meta.get("source") or "features given to QueryPool.from_features")
        z = tensors["inputs"].shape[-1] if "inputs" in tensors else None
        spec = {"task": None, "options": {}, "source": source, "sha256": digest, "feature_names": names}
        manifest = {
            "format": FORMAT_VERSION,
            "task": None,
            "options": {},
            "spec": spec,
            "source": source,
            "kind": kind,
            "size": k,
            "pairs_from": len(table) if kind == "pairs_from" else None,
            "seed": 0,
            "chunk_size": DEFAULT_CHUNK,
            "input_dim": None if z is None else int(z),
            "feature_dim": d,
            "dropped_identical": len(dropped),
            "dropped_rows": dropped,
            "ids": ids,
            "meta": meta,
            "versions": versions(),
        }
        try:
            json.dumps(manifest)
        except (TypeError, ValueError) as err:
            raise PoolError(f"meta must be JSON-able: {err}") from None
        if kind == "pairs_from":
            traj = Trajectories(table, tensors.get("inputs"))
            sides = torch.stack([table[index[:, 0]], table[index[:, 1]]], 1)
            pair_inputs = (
                None
                if traj.inputs is None
                else torch.stack([traj.inputs[index[:, 0]], traj.inputs[index[:, 1]]], 1)
            )
            pool = cls(pair_inputs, sides, manifest, pairs=index, trajectories=traj)
        else:
            pool = cls(inputs, features, manifest)
        return pool.to(device) if torch.device(device) != torch.device("cpu") else pool


# ---- helpers --------------------------------------------------------------------------------
FEATURE_FILE_KEYS = ("phi_a", "phi_b", "psi", "phi", "pairs", "inputs", "ids")


def read_feature_file(path: str | os.PathLike) -> dict[str, Any]:
    """The arrays of a file of features computed elsewhere, for :meth:`QueryPool.from_features`.

    Two formats, told apart by the file's ending:

    - ``.npz`` (``numpy.savez``): ``phi_a`` and ``phi_b`` (``[K, d]`` each), or ``psi``
      (``[K, d]``) alone, or ``phi`` (``[N, d]``) with ``pairs`` (``[K, 2]`` integers);
      optional ``inputs`` and ``ids`` (``K`` strings or integers). Nothing pickled is read.
    - ``.csv``: a header row naming the columns ``a_0 .. a_{d-1}`` and ``b_0 .. b_{d-1}``
      (side A's and side B's features), and optionally ``id``; one row per query.

    Returns:
        The keyword arguments of ``from_features`` the file holds.

    Raises:
        PoolError: an unreadable file, a missing or unknown key, ragged rows or a value that is
            not a number (one line naming the key or column and the row).
    """
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return _read_feature_csv(path)
    if path.suffix.lower() != ".npz":
        raise PoolError(f"{path}: unknown feature file type '{path.suffix}'; give a .npz or a .csv file")
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise PoolError(f"{path}: not a readable .npz file ({_one_line(err)})") from None
    with archive:
        keys = set(archive.files)
        unknown = sorted(keys - set(FEATURE_FILE_KEYS))
        if unknown:
            raise PoolError(f"{path}: unknown key '{unknown[0]}'; known keys: {', '.join(FEATURE_FILE_KEYS)}")
        for need, partner in (("phi_a", "phi_b"), ("phi_b", "phi_a"), ("phi", "pairs"), ("pairs", "phi")):
            if need in keys and partner not in keys:
                raise PoolError(f"{path}: lacks key '{partner}' (it has '{need}')")
        if not keys & {"phi_a", "psi", "phi"}:
            raise PoolError(f"{path}: lacks key 'phi_a' (give phi_a and phi_b, or psi, or phi with pairs)")
        out: dict[str, Any] = {}
        for key in sorted(keys):
            try:
                value = archive[key]
            except ValueError:
                raise PoolError(
                    f"{path}: key '{key}' is ragged or holds Python objects; store a numeric array"
                    + (" (ids: strings or integers)" if key == "ids" else "")
                ) from None
            if key == "ids":
                if value.ndim != 1 or value.dtype.kind not in "iuU":
                    raise PoolError(f"{path}: key 'ids' must be a 1-d array of strings or integers")
                value = value.tolist()
            out[key] = value
    return out


def _read_feature_csv(path: Path) -> dict[str, Any]:
    import csv

    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise PoolError(f"{path}: not a readable .csv file ({_one_line(err)})") from None
    if not rows:
        raise PoolError(f"{path}: is empty; it needs a header row a_0,..,b_0,.. and one row per query")
    header = [h.strip() for h in rows[0]]
    a_cols = sorted((int(h[2:]), i) for i, h in enumerate(header) if re.fullmatch(r"a_\d+", h))
    b_cols = sorted((int(h[2:]), i) for i, h in enumerate(header) if re.fullmatch(r"b_\d+", h))
    unknown = [h for h in header if not re.fullmatch(r"[ab]_\d+", h) and h != "id"]
    if unknown:
        raise PoolError(f"{path}: unknown column '{unknown[0]}'; columns are a_0.., b_0.. and optionally id")
    if len(set(header)) != len(header):
        raise PoolError(f"{path}: the header names a column twice")
    d = max([j + 1 for j, _ in a_cols + b_cols], default=1)
    for side in ("a", "b"):
        for j in range(d):
            if f"{side}_{j}" not in header:
                raise PoolError(
                    f"{path}: lacks column '{side}_{j}' (the header needs a_0..a_{{d-1}} and b_0..b_{{d-1}})"
                )
    data = rows[1:]
    if not data:
        raise PoolError(f"{path}: has a header but no rows")
    id_col = header.index("id") if "id" in header else None
    a = np.empty((len(data), len(a_cols)), np.float64)
    b = np.empty_like(a)
    ids = []
    for r, row in enumerate(data):
        if len(row) != len(header):
            raise PoolError(f"{path}: row {r} (line {r + 2}) has {len(row)} values, the header {len(header)}")
        for target, cols in ((a, a_cols), (b, b_cols)):
            for j, c in cols:
                try:
                    target[r, j] = float(row[c])
                except ValueError:
                    raise PoolError(
                        f"{path}: column '{header[c]}' row {r} (line {r + 2}) is {row[c]!r}, not a number"
                    ) from None
        if id_col is not None:
            ids.append(row[id_col])
    out: dict[str, Any] = {"phi_a": a, "phi_b": b}
    if id_col is not None:
        out["ids"] = ids
    return out


def no_task_message(manifest: dict[str, Any], purpose: str) -> str:
    """Why a pool made from features alone cannot ``purpose`` (one line)."""
    source = manifest.get("source") or manifest.get("spec", {}).get("source") or "elsewhere"
    return (
        f"this pool has no task (its features come from {source}), so it cannot {purpose}; "
        "only pool methods (e.g. successive_elimination) work on it"
    )


def _as_float32(x, name: str) -> Tensor:
    """``x`` (a tensor, an array or nested lists of numbers) as a CPU float32 tensor."""
    if isinstance(x, Tensor):
        t = x.detach().cpu()
    else:
        try:
            arr = np.asarray(x)
        except ValueError:
            raise PoolError(f"{name} is ragged (its rows have different lengths)") from None
        if arr.dtype == object:
            raise PoolError(f"{name} is ragged (its rows have different lengths) or not numeric")
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise PoolError(f"{name} must hold numbers, got dtype {arr.dtype}")
        t = torch.from_numpy(np.ascontiguousarray(arr))
    if t.is_complex():
        raise PoolError(f"{name} must hold real numbers, got {t.dtype}")
    return t.to(torch.float32).contiguous()


def _check_rows_finite(x: Tensor, name: str) -> None:
    if not all_finite(x):
        row = int((~torch.isfinite(x.reshape(x.shape[0], -1)).all(1)).nonzero()[0, 0])
        raise PoolError(f"{name} row {row} holds NaN or infinity")


def _feature_matrix(x, name: str, rows: int | None = None) -> Tensor:
    """``x`` as a finite ``[rows, d]`` float32 matrix; errors name ``name`` and the row."""
    t = _as_float32(x, name)
    if t.dim() != 2 or t.shape[0] == 0 or t.shape[1] == 0:
        raise PoolError(f"{name} must be a non-empty 2-d array [rows, d], got shape {tuple(t.shape)}")
    if rows is not None and t.shape[0] != rows:
        raise PoolError(f"{name} has {t.shape[0]} rows, expected {rows}")
    _check_rows_finite(t, name)
    return t


def _same_shape(a: Tensor, a_name: str, b: Tensor, b_name: str) -> None:
    if a.shape[0] != b.shape[0]:
        raise PoolError(
            f"{a_name} has {a.shape[0]} rows but {b_name} has {b.shape[0]}; give one row per query"
        )
    if a.shape[1] != b.shape[1]:
        raise PoolError(f"{a_name} has {a.shape[1]} features per row but {b_name} has {b.shape[1]}")


def _pair_matrix(pairs, n: int) -> Tensor:
    """``pairs`` as an int64 ``[K, 2]`` tensor of distinct row indices into ``n`` trajectories."""
    t = pairs.detach().cpu() if isinstance(pairs, Tensor) else None
    if t is None:
        try:
            arr = np.asarray(pairs)
        except ValueError:
            raise PoolError("pairs is ragged (its rows have different lengths)") from None
        if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
            raise PoolError("pairs must be integers [K, 2]")
        t = torch.from_numpy(np.ascontiguousarray(arr))
    if t.dim() != 2 or t.shape[1] != 2 or t.shape[0] == 0:
        raise PoolError(f"pairs must be [K, 2] with K >= 1, got shape {tuple(t.shape)}")
    if t.is_floating_point() and (not all_finite(t) or bool((t != t.round()).any())):
        row = int((~torch.isfinite(t) | (t != t.round())).any(1).nonzero()[0, 0])
        raise PoolError(f"pairs row {row} holds a value that is not an integer")
    t = t.to(torch.int64)
    bad = ((t < 0) | (t >= n)).any(1)
    if bool(bad.any()):
        row = int(bad.nonzero()[0, 0])
        raise PoolError(f"pairs row {row} is {t[row].tolist()}, outside the rows 0..{n - 1} of phi")
    same = t[:, 0] == t[:, 1]
    if bool(same.any()):
        row = int(same.nonzero()[0, 0])
        raise PoolError(f"pairs row {row} pairs trajectory {int(t[row, 0])} with itself")
    return t.contiguous()


def _save_feature_pairs(pool: QueryPool, directory: Path) -> Path:
    """Save a task-less pool of ``phi`` and ``pairs`` in the ``pairs_from`` format."""
    m = dict(pool.manifest)
    table = pool.trajectories
    chunk = int(m.get("chunk_size") or DEFAULT_CHUNK)
    n = len(table)
    with contextlib.suppress(FileNotFoundError):
        (directory / MANIFEST).unlink()
    infos = []
    for i, s in enumerate(range(0, n, chunk)):
        part = {"features": table.features[s : s + chunk, None].cpu()}
        if table.inputs is not None:
            part["inputs"] = table.inputs[s : s + chunk, None].cpu()
        infos.append(_write_chunk(directory, i, part, seed=m["seed"], kind="pairs_from", task=None))
    _remove_chunks_beyond(directory, len(infos))
    metadata = _file_metadata(m["seed"], None, "pairs", None)
    m.update(
        format=FORMAT_VERSION,
        kind="pairs_from",
        pairs_from=n,
        chunk_size=chunk,
        chunks=len(infos),
        chunk_info=infos,
        pairs_info=_write_tensors(directory / PAIRS_FILE, {"pairs": pool.pairs.cpu()}, metadata),
        complete=True,
    )
    m.pop("saved_rows", None)
    _write_json(directory / MANIFEST, m)
    return directory


def _plan(task, size, seed, chunk_size, pairs_from, trajectories: bool = False) -> PoolPlan:
    _check_size("chunk size", chunk_size)
    per_trajectory = trajectory_bytes(task) if trajectories else 0
    try:
        check_integer(seed, "pool seed", low=0)
    except TorchprefError as err:
        raise PoolError(str(err)) from None
    if pairs_from is None:
        if size is None:
            raise PoolError("a pool needs a size (number of pairs)")
        _check_size("pool size", size)
    else:
        _check_size("pairs_from", pairs_from)
        if pairs_from < 2:
            raise PoolError(f"pairs_from needs at least 2 trajectories, got {pairs_from}")
        most = pairs_from * (pairs_from - 1) // 2
        if size is not None:
            _check_size("pool size", size)
            if size > most:
                raise PoolError(
                    f"pool size {size} exceeds the {most} pairs of {pairs_from} trajectories; "
                    "lower size or raise pairs_from"
                )
    _check_memory(task.input_dim, task.feature_dim, size, pairs_from, per_trajectory)
    return PoolPlan(task.spec(), size, seed, chunk_size, pairs_from, bool(trajectories))


def _check_memory(
    input_dim: int, feature_dim: int, size: int | None, pairs_from: int | None, per_trajectory: int = 0
) -> None:
    """Refuse a pool larger than the memory available (``per_trajectory``: stored trajectory bytes)."""
    stored = per_trajectory * (pairs_from if pairs_from is not None else 2 * size)
    need = estimate_pool_bytes(input_dim, feature_dim, size, pairs_from) + stored
    have = available_memory_bytes()
    if need <= have:
        return
    with_them = " with trajectories" if per_trajectory else ""
    if pairs_from is None:
        what, param = f"a pool of {size} pairs{with_them}", "size"
    else:
        m = pairs_from * (pairs_from - 1) // 2
        what = f"a pool of {size if size is not None else m} pairs of {pairs_from} trajectories{with_them}"
        # name size only when a smaller subsample alone would make it fit
        fits_subsampled = estimate_pool_bytes(input_dim, feature_dim, 1, pairs_from) + stored <= have
        param = "size" if size is not None and fits_subsampled else "pairs_from"
        if size is None and fits_subsampled:
            param = "pairs_from, or give a size to subsample its pairs"
    raise PoolError(
        f"{what} needs about {human_bytes(need)} of memory, more than the {human_bytes(have)} "
        f"available; lower {param}"
    )


def _build_locked(
    plan: PoolPlan,
    task,
    directory: Path,
    workers: int,
    backend: str,
    progress: bool,
    device,
    *,
    replace_foreign: bool = False,
    desc: str | None = None,
) -> tuple[QueryPool, bool]:
    """``QueryPool.build`` once the lock on ``directory`` is held.

    Returns:
        ``(pool, reused)``: reused when a complete pool that verifies was already there.
    """
    manifest_path = directory / MANIFEST
    manifest = plan.manifest()
    old = None
    if manifest_path.exists() or manifest_path.is_symlink():
        try:
            old = _read_manifest(directory)
            same = _identity(old) == _identity(manifest)
        except PoolNotFoundError:
            old = None
        except (PoolError, KeyError, TypeError) as err:
            if not replace_foreign:
                raise PoolError(
                    f"pool {directory} has a damaged {MANIFEST} ({_one_line(err)}); "
                    f"remove {manifest_path} and run the build again (chunks that verify are kept)"
                ) from None
            old = None
        else:
            if not same and not replace_foreign:
                raise PoolError(
                    f"{directory} holds another pool ({_describe(old)}); "
                    f"choose another directory to build {_describe(manifest)}"
                )
            old = old if same else None
    enough = old is not None and (old.get("trajectories") is True or not plan.trajectories)
    if enough and old.get("complete", True) is True:
        try:  # the usual case of a second builder: the pool is there, and verifies
            return QueryPool.load(directory, device=device), True
        except PoolError as err:
            log.warning("rebuilding the damaged parts of pool %s: %s", directory, _one_line(err))
    if manifest_path.is_dir() and not manifest_path.is_symlink():
        manifest_path.rmdir()  # only when empty (else rmdir fails and says so)
    manifest["complete"] = False
    _write_json(manifest_path, manifest)
    _remove_stale_temporaries(directory)
    _remove_chunks_beyond(directory, plan.num_chunks)
    layout = _Layout.for_plan(directory, manifest)
    infos: dict[int, dict[str, Any]] = {}
    todo = []
    for i in range(plan.num_chunks):
        if not _chunk_path(directory, i).exists():
            todo.append(i)
            continue
        try:
            infos[i] = layout.check_kept_chunk(i)
        except _Damage as err:
            log.warning("rebuilding %s of pool %s: it %s", _chunk_name(i), directory, err)
            todo.append(i)
    started = time.perf_counter()
    _run_chunks(
        plan,
        task,
        todo,
        directory=directory,
        workers=workers,
        backend=backend,
        progress=progress,
        on_written=infos.__setitem__,
        desc=desc,
    )
    manifest["chunk_info"] = [infos[i] for i in range(plan.num_chunks)]
    if plan.trajectories:
        manifest["trajectory_shape"] = _chunk_trajectory_shape(_chunk_path(directory, 0))
    if plan.pairs_from is not None:
        layout = _Layout.for_plan(directory, manifest)
        chunks = [layout.read_chunk(i) for i in range(plan.num_chunks)]
        table = torch.cat([c["features"] for c in chunks])[:, 0]
        del chunks
        pairs, dropped = _drop_identical(table, _pair_indices(plan))
        metadata = _file_metadata(plan.seed, None, "pairs", plan.spec["task"])
        manifest["pairs_info"] = _write_tensors(directory / PAIRS_FILE, {"pairs": pairs}, metadata)
        manifest["dropped_identical"] = dropped
    manifest["complete"] = True
    manifest["build_seconds"] = round(time.perf_counter() - started, 3)
    _write_json(manifest_path, manifest)
    return QueryPool.load(directory, device=device), False


def _chunk_trajectory_shape(path: Path) -> dict[str, int | None]:
    """``trajectory_shape`` read from a chunk file's header (its tensors are checked on load)."""
    try:
        entries = _read_safetensors(path).entries
        steps, state_dim = entries["states_varying"][1][2], entries["states_columns"][1][0]
    except (_Damage, KeyError, IndexError):
        raise PoolError(f"{path} holds no well-formed trajectories; {_FIX}") from None
    action_dim = entries["actions"][1][3] if "actions" in entries else None
    return {"steps": steps, "state_dim": state_dim, "action_dim": action_dim}


@contextlib.contextmanager
def _pool_lock(directory: Path, progress: bool = False) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``directory/.lock`` (not re-entrant: never nest it)."""
    if fcntl is None:  # pragma: no cover
        yield
        return
    fd = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if progress:
                print(f"waiting for another build of the pool in {directory}", file=sys.stderr)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _run_chunks(
    plan,
    task,
    todo: Iterable[int],
    *,
    directory=None,
    workers=1,
    backend="process",
    progress=False,
    on_written: Callable[[int, dict[str, Any]], None] | None = None,
    desc: str | None = None,
):
    """Simulate the chunks in ``todo``; write them to ``directory`` if given, else return them.

    Each written chunk's ``{"rows", "sha256"}`` goes to ``on_written``. Local worker processes
    are terminated when this raises (an error, Ctrl-C, or SIGTERM, which becomes ``SystemExit``
    while the workers run), and die on their own if this process is killed.
    """
    from tqdm.auto import tqdm

    todo = list(todo)
    _check_size("workers", workers)
    results: dict[int, dict[str, Tensor]] = {}
    bar = tqdm(
        total=sum(plan.chunk_rows(i) for i in todo),
        unit="pair" if plan.sides == 2 else "traj",
        desc=desc or f"pool {plan.spec['task']}",
        disable=not progress,
        leave=False,
    )

    def finish(index: int, chunk: dict[str, Tensor]) -> None:
        if directory is not None:
            info = _write_chunk(
                directory, index, chunk, seed=plan.seed, kind=plan.kind, task=plan.spec["task"]
            )
            if on_written is not None:
                on_written(index, info)
        else:
            results[index] = chunk
        bar.update(plan.chunk_rows(index))

    args = [
        (plan.spec["task"], plan.spec["options"], plan.seed, i, plan.chunk_rows(i), plan.sides)
        + (plan.trajectories,)
        for i in todo
    ]
    try:
        if backend == "ray":
            _run_ray(args, workers, finish)
        elif backend != "process":
            raise PoolError(f"unknown pool backend '{backend}'; known: process, ray")
        elif workers == 1 or len(args) <= 1:
            for a in args:
                finish(a[3], simulate_chunk(task, *a[2:]))
        else:
            _run_processes(args, workers, finish)
    finally:
        bar.close()
    return results


def _run_processes(args: list[tuple], workers: int, finish: Callable[[int, dict], None]) -> None:
    run_processes(_worker_chunk, args, workers, lambda i, chunk: finish(args[i][3], chunk))


_WORKER_TASKS: dict[str, Any] = {}


def _worker_chunk(
    name: str, options: dict, seed: int, index: int, rows: int, sides: int, trajectories: bool = False
) -> dict[str, Tensor]:
    key = json.dumps([name, options], sort_keys=True)
    if key not in _WORKER_TASKS:
        from torchpref import envs

        _WORKER_TASKS[key] = envs.make(name, **options)
    return simulate_chunk(_WORKER_TASKS[key], seed, index, rows, sides, trajectories)


def _run_ray(args: list[tuple], workers: int, finish: Callable[[int, dict], None]) -> None:
    run_ray(_worker_chunk, args, workers, lambda i, chunk: finish(args[i][3], chunk))


# ---- files ----------------------------------------------------------------------------------
_DTYPES = {  # safetensors dtype code -> (name, bytes per element)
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


def _file_metadata(seed, index: int | None, kind: str, task: str) -> dict[str, str]:
    out = {"format": str(FORMAT_VERSION), "seed": str(seed), "kind": kind, "task": str(task)}
    if index is not None:
        out["chunk"] = str(index)
    return out


def _write_chunk(
    directory: Path, index: int, chunk: dict[str, Tensor], *, seed, kind: str, task: str
) -> dict:
    """Write chunk ``index`` atomically; returns its ``{"rows", "sha256"}`` for the manifest."""
    return _write_tensors(_chunk_path(directory, index), chunk, _file_metadata(seed, index, kind, task))


def _write_tensors(path: Path, tensors: dict[str, Tensor], metadata: dict[str, str]) -> dict[str, Any]:
    from safetensors.torch import save

    tensors = {k: tensors[k].detach().cpu().contiguous() for k in sorted(tensors)}
    rows = int(tensors.get("features", next(iter(tensors.values()))).shape[0])
    digest = content_hash(tensors)
    data = save(tensors, metadata=dict(metadata, rows=str(rows), sha256=digest))
    write_bytes(path, data)
    return {"rows": rows, "sha256": digest}


_write_bytes = write_bytes  # the old name, still imported by torchpref.loop: use torchpref.atomic.write_bytes


def _write_json(path: Path, data: dict) -> None:
    write_bytes(path, json.dumps(data, indent=2, sort_keys=True).encode())


def _remove_stale_temporaries(directory: Path) -> None:
    """Temporary files of writers that died (only called with the pool's lock held)."""
    for p in directory.glob("*.tmp"):
        if p.name.startswith(("chunk_", MANIFEST, PAIRS_FILE)):
            with contextlib.suppress(OSError):
                p.unlink()


def _remove_chunks_beyond(directory: Path, count: int) -> None:
    for name in os.listdir(directory):
        m = _CHUNK_RE.match(name)
        if m and int(m.group(1)) >= count:
            with contextlib.suppress(OSError):
                (directory / name).unlink()


class _Damage(Exception):
    """What is wrong with one file, worded to follow its name."""


@dataclass
class _SafeTensors:
    """One safetensors file read whole: its metadata and, per tensor, dtype, shape and byte span."""

    buf: bytearray
    metadata: dict[str, str]
    entries: dict[str, tuple[str, tuple[int, ...], int, int]]  # name -> (code, shape, start, end)

    def digest(self) -> str:
        h = hashlib.sha256()
        view = memoryview(self.buf)
        for key in sorted(self.entries):
            code, shape, start, end = self.entries[key]
            h.update(_hash_line(key, code, shape))
            h.update(view[start:end])
        return h.hexdigest()

    def tensor(self, key: str) -> Tensor:
        code, shape, start, end = self.entries[key]
        if start == end:
            return torch.empty(shape, dtype=_TORCH[code])
        if start % _DTYPES[code][1]:  # unaligned: copy
            return torch.frombuffer(bytes(self.buf[start:end]), dtype=_TORCH[code]).reshape(shape)
        n = (end - start) // _DTYPES[code][1]
        return torch.frombuffer(self.buf, dtype=_TORCH[code], count=n, offset=start).reshape(shape)


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = {}
    for k, v in pairs:
        if k in out:
            raise _Damage(f"has a header naming '{k}' twice")
        out[k] = v
    return out


def _read_safetensors(path: Path) -> _SafeTensors:
    """Read and parse a safetensors file strictly; raises ``_Damage`` (never another error)."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            buf = bytearray(size)
            got = f.readinto(buf)
    except FileNotFoundError:
        raise _Damage("is missing") from None
    except IsADirectoryError:
        raise _Damage("is a directory, not a file") from None
    except OSError as err:
        raise _Damage(f"cannot be read ({err.strerror or err})") from None
    if got != size:
        raise _Damage(f"changed while it was read ({got} of {size} bytes)")
    if size == 0:
        raise _Damage("is empty")
    if size < 8:
        raise _Damage(f"is truncated ({size} bytes)")
    (n,) = struct.unpack("<Q", bytes(buf[:8]))
    if n < 2 or n > _MAX_HEADER or 8 + n > size:
        raise _Damage(
            f"is truncated or not a safetensors file (its header claims {n} bytes, the file has {size})"
        )
    try:
        header = json.loads(bytes(buf[8 : 8 + n]).decode("utf-8"), object_pairs_hook=_no_duplicates)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise _Damage("has an unreadable header (not valid JSON)") from None
    if not isinstance(header, dict):
        raise _Damage("has a header that is not a JSON object")
    metadata = header.pop("__metadata__", {})
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise _Damage("has metadata that is not a map of strings")
    base = 8 + n
    entries: dict[str, tuple[str, tuple[int, ...], int, int]] = {}
    spans = []
    for key, e in header.items():
        if not isinstance(e, dict) or set(e) != {"dtype", "shape", "data_offsets"}:
            raise _Damage(f"has a malformed header entry '{key}'")
        code, shape, offsets = e["dtype"], e["shape"], e["data_offsets"]
        if code not in _DTYPES:
            raise _Damage(f"has tensor '{key}' of an unknown dtype {code!r}")
        ints = isinstance(shape, list) and isinstance(offsets, list) and len(offsets) == 2
        ints = ints and all(_is_int(v, 0) for v in shape + offsets)
        if not ints:
            raise _Damage(f"has a malformed shape or offsets for tensor '{key}'")
        start, end = offsets
        if end < start or base + end > size:
            raise _Damage(
                f"is truncated (tensor '{key}' needs bytes up to {base + end}, the file has {size})"
            )
        if end - start != math.prod(shape) * _DTYPES[code][1]:
            raise _Damage(f"has tensor '{key}' whose byte span does not match its shape {tuple(shape)}")
        entries[key] = (code, tuple(shape), base + start, base + end)
        spans.append((start, end))
    spans.sort()
    at = 0
    for start, end in spans:
        if start != at:
            raise _Damage("has overlapping or gapped tensor data")
        at = end
    if base + at != size:
        raise _Damage(f"has {size - base - at} bytes after its tensor data")
    return _SafeTensors(buf, metadata, entries)


def _one_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _read_manifest(directory: Path) -> dict[str, Any]:
    """``manifest.json`` as a dict, or a one-line PoolError (PoolNotFoundError when absent)."""
    path = directory / MANIFEST
    if not path.exists() and not path.is_symlink():
        where = "no such directory" if not directory.exists() else f"missing {MANIFEST}"
        raise PoolNotFoundError(f"no pool in {directory} ({where})")
    try:
        text = path.read_bytes().decode("utf-8")
    except IsADirectoryError:
        raise PoolError(f"pool {directory} is damaged: {MANIFEST} is a directory; {_FIX}") from None
    except FileNotFoundError:
        raise PoolNotFoundError(f"no pool in {directory} ({MANIFEST} is a broken link)") from None
    except OSError as err:
        raise PoolError(f"pool {directory}: {MANIFEST} cannot be read ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise PoolError(f"pool {directory} is damaged: {MANIFEST} is not UTF-8 text; {_FIX}") from None
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as err:
        raise PoolError(
            f"pool {directory} is damaged: {MANIFEST} is not valid JSON "
            f"({err.msg} at line {err.lineno}); {_FIX}"
        ) from None
    if not isinstance(manifest, dict):
        raise PoolError(
            f"pool {directory} is damaged: {MANIFEST} holds a JSON {type(manifest).__name__}, "
            f"not an object; {_FIX}"
        )
    return manifest


def _is_int(v, low: int = 0) -> bool:
    """Whether ``v`` (read from a file) passes :func:`~torchpref.checks.check_integer`."""
    try:
        check_integer(v, "value", low=low)
    except TorchprefError:
        return False
    return True


_HEX64 = re.compile(r"^[0-9a-f]{64}$")


@dataclass
class _Layout:
    """A pool directory's manifest, checked, and what every file in it must hold."""

    directory: Path
    manifest: dict[str, Any]
    fmt: int
    kind: str  # "independent", "pairs_from" or "saved"
    plan: PoolPlan | None
    rows: list[int]  # per chunk
    hashes: list[str] | None  # per chunk, format 2
    input_dim: int | None  # None: no inputs; -1: unknown yet (format 1 without a spec)
    feature_dim: int  # -1: unknown yet
    trajectories: bool = False  # the chunks hold recorded trajectories
    trajectory_shape: dict[str, Any] | None = None  # None while a build is in progress

    @property
    def chunks(self) -> int:
        return len(self.rows)

    @property
    def sides(self) -> int:
        return 1 if self.kind == "pairs_from" else 2

    def damaged(self, what: str) -> PoolError:
        return PoolError(f"pool {self.directory} is damaged: {what}; {_FIX}")

    # -- the manifest ---------------------------------------------------------------------
    @classmethod
    def read(cls, directory: Path) -> _Layout:
        manifest = _read_manifest(directory)
        layout = cls._check(directory, manifest)
        if not manifest.get("complete", True):
            raise PoolError(f"the pool in {directory} is incomplete; run the same build again to resume it")
        layout.check_files()
        return layout

    @classmethod
    def for_plan(cls, directory: Path, manifest: dict[str, Any]) -> _Layout:
        """The layout of a build in progress (its manifest may lack chunk_info)."""
        return cls._check(directory, manifest, partial=True)

    @classmethod
    def _check(cls, directory: Path, m: dict[str, Any], partial: bool = False) -> _Layout:
        def bad(what: str) -> PoolError:
            return PoolError(f"pool {directory} is damaged: {MANIFEST} {what}; {_FIX}")

        if "format" in m and not _is_int(m["format"], 1):
            raise bad(f"has format {m['format']!r}, not a positive integer")
        fmt = m.get("format", 1)
        if fmt > FORMAT_VERSION:
            raise PoolError(
                f"the pool in {directory} has format {fmt}, newer than this torchpref reads "
                f"({FORMAT_VERSION}); upgrade torchpref"
            )
        need = ["spec", "seed", "chunk_size", "chunks", "size"]
        if fmt >= 2:
            need += ["kind", "feature_dim", "input_dim"] + ([] if partial else ["chunk_info"])
        missing = [k for k in need if k not in m]
        if missing:
            raise bad("lacks " + ", ".join(f"'{k}'" for k in missing))
        spec = m["spec"]
        if (
            not isinstance(spec, dict)
            or not (isinstance(spec.get("task"), str) or (spec.get("task") is None and "sha256" in spec))
            or not isinstance(spec.get("options", {}), dict)
        ):
            raise bad("has a malformed 'spec'")
        m.setdefault("task", spec["task"])
        m.setdefault("options", spec.get("options", {}))
        for key, low in (("seed", 0), ("chunk_size", 1), ("chunks", 0)):
            if not _is_int(m[key], low):
                raise bad(f"has {key} {m[key]!r}, expected an integer of at least {low}")
        if m["size"] is not None and not _is_int(m["size"], 1):
            raise bad(f"has size {m['size']!r}, expected a positive integer or null")
        pairs_from = m.get("pairs_from")
        if pairs_from is not None and not _is_int(pairs_from, 2):
            raise bad(f"has pairs_from {pairs_from!r}, expected an integer of at least 2 or null")
        kind = m.get("kind", "pairs_from" if pairs_from is not None else "independent")
        if kind not in ("independent", "pairs_from") or (kind == "pairs_from") != (pairs_from is not None):
            raise bad(f"has kind {kind!r} with pairs_from {pairs_from!r}")
        if not isinstance(m.get("complete", True), bool):
            raise bad("has a 'complete' that is not true or false")
        plan = None
        if kind == "independent" and "saved_rows" in m:
            kind = "saved"
            rows = m["saved_rows"]
            if not isinstance(rows, list) or not all(_is_int(r, 1) for r in rows):
                raise bad("has malformed saved_rows")
            if m["chunks"] != len(rows):
                raise bad(f"lists {m['chunks']} chunks but saved_rows has {len(rows)}")
        else:
            traj = m.get("trajectories") is True
            plan = PoolPlan(spec, m["size"], m["seed"], m["chunk_size"], pairs_from, traj)
            if plan.total is None:
                raise bad("has neither size nor pairs_from")
            if m["chunks"] != plan.num_chunks:
                what = f"pairs_from {pairs_from}" if pairs_from is not None else f"size {m['size']}"
                raise bad(
                    f"lists {m['chunks']} chunks, but its {what} and chunk size {m['chunk_size']} "
                    f"make {plan.num_chunks}"
                )
            rows = [plan.chunk_rows(i) for i in range(plan.num_chunks)]
        hashes = None
        info = m.get("chunk_info")
        if fmt >= 2 and info is not None:
            if not isinstance(info, list) or not all(
                isinstance(e, dict) and _is_int(e.get("rows"), 1) and isinstance(e.get("sha256"), str)
                for e in info
            ):
                raise bad("has malformed chunk_info (expected [{rows, sha256}, ...])")
            if len(info) != m["chunks"]:
                raise bad(f"lists {m['chunks']} chunks but describes {len(info)} in chunk_info")
            for i, (e, r) in enumerate(zip(info, rows)):
                if e["rows"] != r:
                    raise bad(f"says {_chunk_name(i)} has {e['rows']} rows, its sizes make {r}")
                if not _HEX64.match(e["sha256"]):
                    raise bad(f"has a malformed sha256 for {_chunk_name(i)}")
            hashes = [e["sha256"] for e in info]
        if fmt >= 2:
            if not _is_int(m["feature_dim"], 1) or not (m["input_dim"] is None or _is_int(m["input_dim"], 1)):
                raise bad("has a malformed input_dim or feature_dim")
            input_dim, feature_dim = m["input_dim"], m["feature_dim"]
            if kind != "saved" and input_dim is None and spec["task"] is not None:
                raise bad("has input_dim null for a built pool")
            if kind == "pairs_from" and not partial:
                p, dropped = m.get("pairs_info"), m.get("dropped_identical")
                if not (
                    isinstance(p, dict) and _is_int(p.get("rows")) and _HEX64.match(str(p.get("sha256")))
                ):
                    raise bad("lacks a well-formed 'pairs_info'")
                if not _is_int(dropped):
                    raise bad("lacks a well-formed 'dropped_identical'")
                drawn = m["size"] if m["size"] is not None else pairs_from * (pairs_from - 1) // 2
                if p["rows"] + dropped != drawn:
                    raise bad(f"lists {p['rows']} pairs and {dropped} dropped, not the {drawn} drawn")
        else:
            input_dim = len(spec["low"]) if isinstance(spec.get("low"), list) else -1
            feature_dim = len(spec["feature_names"]) if isinstance(spec.get("feature_names"), list) else -1
        names = spec.get("feature_names")
        if feature_dim != -1 and isinstance(names, list) and len(names) != feature_dim:
            raise bad(f"has feature_dim {feature_dim} but its spec names {len(names)} features")
        trajectories, shape = m.get("trajectories", False), m.get("trajectory_shape")
        if not isinstance(trajectories, bool) or (trajectories and fmt < 2):
            raise bad(f"has trajectories {trajectories!r}, expected true or false (format 2)")
        if trajectories and (shape is not None or not partial):
            a = shape.get("action_dim", "?") if isinstance(shape, dict) else "?"
            if not (
                isinstance(shape, dict)
                and set(shape) == {"steps", "state_dim", "action_dim"}
                and _is_int(shape["steps"], 1)
                and _is_int(shape["state_dim"], 1)
                and (a is None or _is_int(a, 1))
            ):
                raise bad("lacks a well-formed 'trajectory_shape' ({steps, state_dim, action_dim})")
        shape = shape if trajectories else None
        return cls(directory, m, fmt, kind, plan, rows, hashes, input_dim, feature_dim, trajectories, shape)

    def check_files(self) -> None:
        """The chunk files present are exactly ``chunk_00000`` to the last the manifest lists."""
        try:
            names = os.listdir(self.directory)
        except OSError as err:
            raise PoolError(f"pool {self.directory} cannot be listed ({err.strerror or err})") from None
        present = {int(mt.group(1)) for mt in map(_CHUNK_RE.match, names) if mt}
        missing = [i for i in range(self.chunks) if i not in present]
        if missing:
            raise self.damaged(f"{_chunk_name(missing[0])} is missing")
        extra = sorted(i for i in present if i >= self.chunks)
        if extra:
            raise self.damaged(
                f"it holds {_chunk_name(extra[0])}, beyond the {self.chunks} chunks its {MANIFEST} lists"
            )

    # -- the chunks -----------------------------------------------------------------------
    def _parse_chunk(self, index: int) -> _SafeTensors:
        """Chunk ``index`` read and checked but for its hash; raises ``_Damage``."""
        st = _read_safetensors(_chunk_path(self.directory, index))
        if self.fmt >= 2:
            md = st.metadata
            seed, want_seed = md.get("seed"), str(self.manifest["seed"])
            if seed != want_seed:
                raise _Damage(f"has seed {seed} in its metadata, the manifest says {want_seed}")
            if md.get("chunk") != str(index):
                raise _Damage(f"has chunk number {md.get('chunk')} in its metadata, expected {index}")
        keys = {"features"} if self.input_dim is None else {"features", "inputs"}
        if self.trajectories != ("states_varying" in st.entries):
            raise _Damage(
                "holds no trajectories (it was built without them)"
                if self.trajectories
                else "holds trajectories, but the manifest lists none"
            )
        if self.trajectories:
            keys |= set(TRAJECTORY_KEYS)
            shape = self.trajectory_shape
            if shape is None:  # a build in progress: the chunk decides whether it has actions
                keys |= {"actions"} & set(st.entries)
            elif shape["action_dim"] is not None:
                keys.add("actions")
        if set(st.entries) != keys:
            lacking, extra = sorted(keys - set(st.entries)), sorted(set(st.entries) - keys)
            raise _Damage(
                f"lacks the '{lacking[0]}' tensor" if lacking else f"holds an unexpected '{extra[0]}' tensor"
            )
        for key in sorted(keys & {"features", "inputs"}):
            code, shape, _, _ = st.entries[key]
            if code != "F32":
                raise _Damage(f"has {key} of dtype {_DTYPES[code][0]}, expected float32")
            dim = self.feature_dim if key == "features" else self.input_dim
            if len(shape) == 3 and shape[0] != self.rows[index] and shape[1] == self.sides:
                raise _Damage(f"holds {shape[0]} rows, the manifest says {self.rows[index]}")
            if dim == -1 and len(shape) == 3:  # format 1 without a spec: the first chunk decides
                dim = shape[2]
                if key == "features":
                    self.feature_dim = dim
                else:
                    self.input_dim = dim
            expected = (self.rows[index], self.sides, dim)
            if shape != expected:
                raise _Damage(f"has {key} of shape {shape}, expected {expected}")
        if self.trajectories:
            self._check_trajectory_entries(st, index)
        if self.fmt >= 2:
            md = st.metadata
            want = _file_metadata(self.manifest["seed"], index, self.kind, self.manifest["task"])
            want.update(rows=str(self.rows[index]), sha256=md.get("sha256", "?"))
            if md != want or not _HEX64.match(md["sha256"]):
                diff = sorted(k for k in set(md) | set(want) if md.get(k) != want.get(k)) or ["sha256"]
                shown = ", ".join(f"{k} {md.get(k)!r} (expected {want.get(k)!r})" for k in diff[:2])
                raise _Damage(f"has unexpected metadata: {shown}")
        return st

    def _check_trajectory_entries(self, st: _SafeTensors, index: int) -> None:
        """Dtypes and shapes of a chunk's trajectory tensors; raises ``_Damage``."""
        e = {k: st.entries[k][:2] for k in (*TRAJECTORY_KEYS, "actions") if k in st.entries}
        varying, columns = e["states_varying"][1], e["states_columns"][1]
        if len(varying) != 4 or len(columns) != 1:
            raise _Damage(f"has states_varying of shape {varying}, expected (rows, sides, steps, columns)")
        steps, v, s = varying[2], varying[3], columns[0]
        r, sides = self.rows[index], self.sides
        want = {
            "states_varying": ("F32", (r, sides, steps, v)),
            "states_constant": ("F32", (steps, s - v)),
            "states_columns": ("I64", (s,)),
            "lengths": ("I64", (r, sides)),
        }
        if "actions" in e:
            a = e["actions"][1][-1] if e["actions"][1] else 0
            want["actions"] = ("F32", (r, sides, steps, a))
        for key, (code, shape) in want.items():
            if e[key] != (code, shape):
                raise _Damage(
                    f"has {key} of dtype {_DTYPES[e[key][0]][0]} and shape {e[key][1]}, "
                    f"expected {_DTYPES[code][0]} {shape}"
                )
        if self.trajectory_shape is not None:
            a_dim = want["actions"][1][3] if "actions" in want else None
            got = {"steps": steps, "state_dim": s, "action_dim": a_dim}
            if got != self.trajectory_shape:
                raise _Damage(f"holds trajectories of shape {got}, the manifest says {self.trajectory_shape}")

    def verified(self, index: int, verify: bool = True) -> tuple[_SafeTensors, dict[str, Tensor]]:
        """Chunk ``index`` checked (its hash too if ``verify``): the file and its tensors."""
        name = _chunk_name(index)
        try:
            st = self._parse_chunk(index)
        except _Damage as err:
            raise self.damaged(f"{name} {err}") from None
        if self.hashes is not None:
            if st.metadata["sha256"] != self.hashes[index]:
                raise self.damaged(f"{name} has another content hash in its metadata than in the manifest")
            if verify and st.digest() != self.hashes[index]:
                raise self.damaged(f"{name} does not match its sha256 in the manifest (its tensors changed)")
        out = {key: st.tensor(key) for key in st.entries}
        for key, t in out.items():
            if not all_finite(t):
                if t.dim() < 3:  # states_constant: one table for the chunk
                    raise self.damaged(f"{name} has NaN or infinite {key}")
                row = int((~torch.isfinite(t.reshape(self.rows[index], -1)).all(1)).nonzero()[0, 0])
                raise self.damaged(f"{name} row {row} has NaN or infinite {key}")
        if "states_columns" in out:
            cols, v = out["states_columns"], out["states_varying"].shape[-1]
            where = torch.where(cols >= 0, cols, v - 1 - cols).sort().values
            steps = out["states_varying"].shape[2]
            if not torch.equal(where, torch.arange(cols.numel())):
                raise self.damaged(f"{name} has states_columns that do not map each state column once")
            if bool(((out["lengths"] < 0) | (out["lengths"] > steps)).any()):
                raise self.damaged(f"{name} has lengths outside 0..{steps}")
        return st, out

    def read_chunk(self, index: int, verify: bool = True) -> dict[str, Tensor]:
        """Chunk ``index``'s tensors, checked: ``features [r, sides, d]`` (and ``inputs``)."""
        return self.verified(index, verify)[1]

    def check_kept_chunk(self, index: int) -> dict[str, Any]:
        """A chunk file found by a resumed build, checked against itself; raises ``_Damage``.

        Returns:
            Its ``chunk_info`` entry ``{"rows", "sha256"}``.
        """
        st = self._parse_chunk(index)
        if st.digest() != st.metadata["sha256"]:
            raise _Damage("does not match the sha256 in its own metadata (its tensors changed)")
        return {"rows": self.rows[index], "sha256": st.metadata["sha256"]}

    def read_pairs(self, verify: bool = True) -> Tensor:
        """``pairs [K, 2]`` (int64) of a format 2 ``pairs_from`` pool, checked."""
        info = self.manifest["pairs_info"]
        try:
            st = _read_safetensors(self.directory / PAIRS_FILE)
        except _Damage as err:
            raise self.damaged(f"{PAIRS_FILE} {err}") from None
        want = _file_metadata(self.manifest["seed"], None, "pairs", self.manifest["task"])
        want.update(rows=str(info["rows"]), sha256=info["sha256"])
        if st.metadata != want:
            raise self.damaged(f"{PAIRS_FILE} has metadata that does not match the manifest")
        if set(st.entries) != {"pairs"} or st.entries["pairs"][:2] != ("I64", (info["rows"], 2)):
            raise self.damaged(f"{PAIRS_FILE} does not hold int64 pairs of shape ({info['rows']}, 2)")
        if verify and st.digest() != info["sha256"]:
            raise self.damaged(
                f"{PAIRS_FILE} does not match its sha256 in the manifest (its tensors changed)"
            )
        pairs = st.tensor("pairs")
        n = self.plan.total
        if pairs.numel() and (
            int(pairs.min()) < 0 or int(pairs.max()) >= n or bool((pairs[:, 0] == pairs[:, 1]).any())
        ):
            raise self.damaged(f"{PAIRS_FILE} holds indices outside 0..{n - 1} or pairs of one trajectory")
        return pairs


def read_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a complete pool, its structure checked (the chunks are not read).

    Raises:
        PoolNotFoundError: no pool there. PoolError: incomplete, or a damaged manifest (one line).
    """
    return _Layout.read(Path(directory)).manifest


def verify_pool(directory: str | os.PathLike) -> dict[str, Any]:
    """Check a pool directory completely without assembling it (one chunk in memory at a time).

    Checks the manifest, that the chunk files present are the ones it lists, and every chunk's
    content hash, metadata (format, seed, chunk number), rows, dtype, shapes and finiteness,
    and a ``pairs_from`` pool's pair indices.

    Args:
        directory: a pool directory.

    Returns:
        ``{"pool", "format", "kind", "chunks", "rows", "bytes", "seconds", "hashed",
        "trajectories", "trajectory_bytes"}``: rows over all chunks (pairs, or trajectories of a
        ``pairs_from`` pool), bytes of the files read, whether content hashes were checked
        (format 1 pools have none), whether the pool stores raw trajectories and the bytes of
        their tensors.

    Raises:
        PoolNotFoundError: no pool there. PoolError: incomplete or damaged (one line).

    >>> import tempfile; from torchpref import envs
    >>> with tempfile.TemporaryDirectory() as d:
    ...     _ = QueryPool.build(envs.make("lds", dim=2), d, 30, chunk_size=10, progress=False)
    ...     verify_pool(d)["chunks"]
    3
    """
    started = time.perf_counter()
    layout = _Layout.read(Path(directory))
    size = traj_bytes = 0
    for i in range(layout.chunks):
        st, _ = layout.verified(i)
        size += len(st.buf)
        traj_bytes += sum(e[3] - e[2] for k, e in st.entries.items() if k in (*TRAJECTORY_KEYS, "actions"))
        del st
    if layout.fmt >= 2 and layout.kind == "pairs_from":
        layout.read_pairs()
        size += (layout.directory / PAIRS_FILE).stat().st_size
    return {
        "pool": str(layout.directory),
        "format": layout.fmt,
        "kind": layout.kind,
        "chunks": layout.chunks,
        "rows": sum(layout.rows),
        "bytes": size,
        "seconds": round(time.perf_counter() - started, 4),
        "hashed": layout.fmt >= 2,
        "trajectories": layout.trajectories,
        "trajectory_bytes": traj_bytes,
    }


# ---- assembly -------------------------------------------------------------------------------
def _pair_indices(plan: PoolPlan) -> Tensor:
    """``[K, 2]`` int64: all pairs ``i < j`` of the plan's trajectories, or its seeded subsample."""
    n = plan.pairs_from
    i, j = torch.triu_indices(n, n, offset=1)
    if plan.size is not None:
        g = torch.Generator().manual_seed(chunk_seed(plan.seed, 0, "pairs"))
        keep = torch.randperm(i.numel(), generator=g)[: plan.size].sort().values
        i, j = i[keep], j[keep]
    return torch.stack([i, j], 1)


def _identical(psi: Tensor) -> Tensor:
    """``[K]`` bool: rows of ``psi [K, d]`` that are finite and (nearly) zero."""
    return torch.isfinite(psi).all(1) & (psi.norm(dim=1) <= MIN_PSI_NORM)


def _drop_identical(table: Tensor, pairs: Tensor) -> tuple[Tensor, int]:
    """``pairs [K, 2]`` without those whose sides' features in ``table [N, d]`` coincide."""
    same = _identical(table[pairs[:, 0]] - table[pairs[:, 1]])
    dropped = int(same.sum())
    return (pairs[~same] if dropped else pairs), dropped


def _assemble(
    plan: PoolPlan,
    chunks: list[dict[str, Tensor]],
    device,
    manifest=None,
    *,
    pairs: Tensor | None = None,
) -> QueryPool:
    """The pool from its chunks (a list this empties, to free them early).

    Args:
        plan: the pool's plan.
        chunks: ``{"inputs": [r, sides, z], "features": [r, sides, d]}`` per chunk, in order
            (and the :data:`TRAJECTORY_KEYS` tensors of a pool with trajectories).
        device: where the pool goes.
        manifest: the manifest to attach (default: the plan's).
        pairs: stored ``[K, 2]`` pair indices of a ``pairs_from`` pool (None: draw them).
    """
    manifest = dict(manifest or plan.manifest())
    has_inputs = all("inputs" in c for c in chunks)
    inputs = torch.cat([c["inputs"] for c in chunks]) if has_inputs else None
    features = torch.cat([c["features"] for c in chunks])
    raw = _raw_from_chunks(chunks)
    chunks.clear()
    if raw is not None:
        manifest["trajectory_shape"] = _trajectory_shape(raw)
    if plan.pairs_from is not None:
        table = Trajectories(features[:, 0], None if inputs is None else inputs[:, 0])
        if pairs is None:
            pairs, manifest["dropped_identical"] = _drop_identical(table.features, _pair_indices(plan))
        features = torch.stack([table.features[pairs[:, 0]], table.features[pairs[:, 1]]], 1)
        inputs = (
            None if inputs is None else torch.stack([table.inputs[pairs[:, 0]], table.inputs[pairs[:, 1]]], 1)
        )
        return QueryPool(
            None if inputs is None else inputs.to(device),
            features.to(device),
            manifest,
            pairs=pairs.to(device),
            trajectories=table.to(device),
            raw_trajectories=None if raw is None else raw.to(device),
        )
    same = _identical(features[:, 0] - features[:, 1])
    dropped = int(same.sum())
    if dropped:
        keep = ~same
        inputs = None if inputs is None else inputs[keep]
        features = features[keep]
        if raw is not None:  # a dropped pair drops its two rows
            raw = raw.select(keep.repeat_interleave(2).nonzero().flatten())
    manifest["dropped_identical"] = dropped
    return QueryPool(
        None if inputs is None else inputs.to(device),
        features.to(device),
        manifest,
        raw_trajectories=None if raw is None else raw.to(device),
    )


def _identity(manifest: dict) -> tuple:
    return (
        _spec_identity(manifest["spec"]),
        manifest["size"],
        manifest.get("pairs_from"),
        manifest["seed"],
        manifest["chunk_size"],
    )


def _spec_identity(spec: dict) -> str:
    return json.dumps(spec, sort_keys=True)


def _describe_spec(spec: dict) -> str:
    if spec.get("task") is None:
        return f"features from {spec.get('source', 'elsewhere')} (sha256 {str(spec.get('sha256'))[:12]})"
    opts = ", ".join(f"{k}={v}" for k, v in sorted(spec.get("options", {}).items()))
    return (
        f"task '{spec['task']}'"
        + (f" ({opts})" if opts else "")
        + f" features v{spec.get('features_version')}"
    )


def _describe(manifest: dict) -> str:
    what = (
        f"{manifest['size']} pairs"
        if manifest.get("pairs_from") is None
        else f"pairs of {manifest['pairs_from']} trajectories"
    )
    return f"{_describe_spec(manifest['spec'])}, {what}, seed {manifest['seed']}"


# ---- the cache used by `torchpref run` ------------------------------------------------------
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
    plan = _plan(task, size, seed, chunk_size, pairs_from, trajectories)
    directory = cache_dir() / cache_key(task.spec(), size, seed, chunk_size, pairs_from)
    directory.mkdir(parents=True, exist_ok=True)
    with _pool_lock(directory, progress):
        pool, reused = _build_locked(
            plan, task, directory, workers, "process", progress, device, replace_foreign=True, desc=desc
        )
    return pool, directory, reused


def cache_entry(
    task: Task, size: int | None, seed: int, *, pairs_from: int | None = None, chunk_size: int | None = None
) -> tuple[Path, bool]:
    """The cache folder ``cached_pool`` uses for these settings, and whether a complete pool is there."""
    chunk_size = chunk_size or default_chunk(task)
    directory = cache_dir() / cache_key(task.spec(), size, seed, chunk_size, pairs_from)
    try:
        complete = _read_manifest(directory).get("complete", True) is True
    except (PoolError, OSError, KeyError, TypeError):
        complete = False
    return directory, complete


def estimate_build_seconds(
    task: Task, size: int | None, *, pairs_from: int | None = None, sample: int = 8, seed: int = 0
) -> float:
    """Seconds one process would take to simulate a pool, timed on ``sample`` trajectories.

    Args:
        task: the task.
        size: K independent pairs (``2 K`` trajectories), ignored with ``pairs_from``.
        pairs_from: N trajectories whose pairs make the pool.
        sample: trajectories simulated first for the timing (thrown away); more, up to two
            chunks, while they take under 0.05 s.
        seed: the seed of the timed trajectories.

    Returns:
        The extrapolated time (an estimate; per-call overhead makes it high for fast tasks).
    """
    trajectories = pairs_from if pairs_from is not None else 2 * int(size or 0)
    most = max(1, min(trajectories, 2 * default_chunk(task)))
    sample = max(1, min(sample, most))
    while True:  # fast (vectorised) tasks: grow the sample until the per-call overhead is small
        start = time.perf_counter()
        simulate_chunk(task, seed, 0, sample, sides=1)
        seconds = time.perf_counter() - start
        if seconds >= 0.05 or sample >= most:
            return seconds / sample * trajectories
        sample = min(sample * 8, most)
