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

One module per job, each importing only those before it: ``format`` (file names, the content
hash, strict reads, atomic writes), ``simulate`` (one chunk; what a worker process runs; the
build-time estimate), ``trajectories`` (trajectory tables), ``plan`` (sizes, the memory check,
the spec identity), ``layout`` (verification), ``assemble`` (a pool's tensors from its chunks),
``build`` (the locked, resumable build, its chunks simulated by :mod:`torchpref.workers`),
``feature_files`` (features computed elsewhere), ``query_pool`` (the :class:`QueryPool` API) and
``cache`` (the pools of ``torchpref run``). Import the names below from ``torchpref.pool``.
"""

from __future__ import annotations

from .assemble import MIN_PSI_NORM
from .cache import cache_dir, cache_entry, cache_key, cached_pool
from .feature_files import FEATURE_FILE_KEYS, read_feature_file
from .format import (
    DEFAULT_CHUNK,
    FORMAT_VERSION,
    LOCK_FILE,
    MANIFEST,
    PAIRS_FILE,
    TRAJECTORY_KEYS,
    content_hash,
)
from .layout import read_manifest, verify_pool
from .plan import PoolPlan, describe_spec, spec_identity, versions
from .query_pool import QueryPool, no_task_message
from .simulate import (
    chunk_seed,
    default_chunk,
    estimate_build_seconds,
    record_trajectories,
    simulate_chunk,
    trajectory_bytes,
)
from .trajectories import Trajectories

__all__ = [
    "DEFAULT_CHUNK",
    "FEATURE_FILE_KEYS",
    "FORMAT_VERSION",
    "LOCK_FILE",
    "MANIFEST",
    "MIN_PSI_NORM",
    "PAIRS_FILE",
    "TRAJECTORY_KEYS",
    "PoolPlan",
    "QueryPool",
    "Trajectories",
    "cache_dir",
    "cache_entry",
    "cache_key",
    "cached_pool",
    "chunk_seed",
    "content_hash",
    "default_chunk",
    "describe_spec",
    "estimate_build_seconds",
    "no_task_message",
    "read_feature_file",
    "read_manifest",
    "record_trajectories",
    "simulate_chunk",
    "spec_identity",
    "trajectory_bytes",
    "verify_pool",
    "versions",
]
