"""The ``QueryPool`` API: K query pairs of one task as tensors, and its constructors.

:class:`QueryPool` holds the tensors; its class methods build (``sample``, ``build``), read
(``load``) and import (``from_features``) pools through the job modules of this package, and
``save`` writes one.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from ..checks import check_finite
from ..errors import PoolError, TorchprefError, UnsupportedError
from .assemble import assemble
from .build import build_locked, pool_lock, run_chunks
from .feature_files import feature_pool, save_feature_pairs
from .format import (
    DEFAULT_CHUNK,
    FORMAT_VERSION,
    MANIFEST,
    remove_chunks_beyond,
    write_chunk,
    write_json,
)
from .layout import Layout
from .plan import describe_spec, make_plan, spec_identity
from .simulate import default_chunk
from .trajectories import Trajectories, raw_chunk, raw_from_chunks, trajectory_shape

if TYPE_CHECKING:
    from ..envs import Task
    from ..features.trajectories import RawTrajectories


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
        plan = make_plan(task, size, seed, chunk_size or default_chunk(task), None, trajectories)
        chunks = run_chunks(plan, task, range(plan.num_chunks), progress=progress)
        return cls(**assemble(plan, [chunks.pop(i) for i in range(plan.num_chunks)], device))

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
        plan = make_plan(task, size, seed, chunk_size or default_chunk(task), pairs_from, trajectories)
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        with pool_lock(directory, progress):
            return build_locked(plan, task, directory, workers, backend, progress, device, cls.load)[0]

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
            return save_feature_pairs(self, directory)
        manifest = dict(self.manifest, kind="independent", pairs_from=None, complete=True)
        manifest.pop("pairs_info", None)
        manifest.pop("dropped_identical", None)
        manifest.pop("trajectory_shape", None)
        raw = self.raw_trajectories
        order = None
        if raw is not None:  # row 2k + j of the saved table is side j of pair k
            order = self.pairs.reshape(-1) if self.pairs is not None else torch.arange(2 * len(self))
            manifest["trajectory_shape"] = trajectory_shape(raw)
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
                part.update(raw_chunk(raw, order[2 * s : 2 * (s + chunk)], 2))
            infos.append(write_chunk(directory, i, part, seed=seed, kind="saved", task=self.task_name))
        remove_chunks_beyond(directory, len(starts))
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
        write_json(directory / MANIFEST, manifest)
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
        layout = Layout.read(Path(directory))
        if spec is not None and spec_identity(layout.manifest["spec"]) != spec_identity(spec):
            raise PoolError(
                f"the pool in {layout.directory} was built for {describe_spec(layout.manifest['spec'])}, "
                f"not for {describe_spec(spec)}"
            )
        chunks = [layout.read_chunk(i, verify) for i in range(layout.chunks)]
        manifest = layout.manifest
        if layout.kind == "saved":
            features = torch.cat([c["features"] for c in chunks])
            inputs = torch.cat([c["inputs"] for c in chunks]) if layout.input_dim is not None else None
            raw = raw_from_chunks(chunks)
            del chunks
            return cls(
                None if inputs is None else inputs.to(device),
                features.to(device),
                manifest,
                raw_trajectories=None if raw is None else raw.to(device),
            )
        pairs = layout.read_pairs(verify) if layout.fmt >= 2 and layout.kind == "pairs_from" else None
        return cls(**assemble(layout.plan, chunks, device, manifest, pairs=pairs))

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
        parts = feature_pool(phi_a, phi_b, psi=psi, phi=phi, pairs=pairs, inputs=inputs, ids=ids, meta=meta)
        pool = cls(**parts)
        return pool.to(device) if torch.device(device) != torch.device("cpu") else pool


def no_task_message(manifest: dict[str, Any], purpose: str) -> str:
    """Why a pool made from features alone cannot ``purpose`` (one line)."""
    source = manifest.get("source") or manifest.get("spec", {}).get("source") or "elsewhere"
    return (
        f"this pool has no task (its features come from {source}), so it cannot {purpose}; "
        "only pool methods (e.g. successive_elimination) work on it"
    )
