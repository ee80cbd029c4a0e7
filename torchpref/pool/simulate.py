"""Chunk simulation: the inputs, features and (optionally) rollouts of one chunk of a pool.

Chunk ``c`` of the pool with seed ``s`` draws its inputs from a generator seeded with
:func:`chunk_seed` ``(s, c)``, so a chunk is the same whichever process simulates it.
:func:`worker_chunk` is what a worker process runs (it makes the task from its registry name once
per process); :func:`estimate_build_seconds` times a small chunk to extrapolate a build.
"""

from __future__ import annotations

import json
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from ..checks import all_finite
from ..errors import PoolError, UnsupportedError, UnsupportedOperationError
from .format import DEFAULT_CHUNK

if TYPE_CHECKING:
    from ..envs import Rollout, Task


def chunk_seed(seed: int, index: int, stream: str = "pool") -> int:
    """A 63-bit seed for chunk ``index`` of the pool with seed ``seed``."""
    words = [int(seed), int(index), *stream.encode()]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint64)[0] >> np.uint64(1))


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
    from ..features.trajectories import RawTrajectories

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


_WORKER_TASKS: dict[str, Any] = {}  # per worker process: its tasks by name and options


def worker_chunk(
    name: str, options: dict, seed: int, index: int, rows: int, sides: int, trajectories: bool = False
) -> dict[str, Tensor]:
    """:func:`simulate_chunk` of the task ``envs.make(name, **options)``, made once per process."""
    key = json.dumps([name, options], sort_keys=True)
    if key not in _WORKER_TASKS:
        from torchpref import envs

        _WORKER_TASKS[key] = envs.make(name, **options)
    return simulate_chunk(_WORKER_TASKS[key], seed, index, rows, sides, trajectories)


def default_chunk(task: Task) -> int:
    """Pairs per chunk for ``task``: large for torch tasks, small for slow simulators."""
    return int(getattr(task, "pool_chunk", DEFAULT_CHUNK))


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
