"""Raw trajectories for learned features: the table a pool's pairs index, stored or re-simulated.

A ``pairs_from`` pool has ``N`` trajectories and ``pairs [K, 2]`` into them; an independent
pool's ``K`` pairs are read as ``2 K`` trajectories with pairs ``[[0, 1], [2, 3], ...]``. The
raw states of those trajectories come either from a stored :class:`RawTrajectories` table
(``pool.raw_trajectories``, see ``torchpref pool --trajectories``) or from re-simulating the
pool's inputs with ``task.rollout`` in chunks (the fast differentiable tasks: Driver, LDS, the
MountainCar twin, Arm), on the device that asks for them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from torchpref.errors import UnsupportedError, ValidationError

if TYPE_CHECKING:
    from torchpref.envs import Task
    from torchpref.pool import QueryPool

TrajectoryBatch = tuple[
    Tensor, Tensor | None, Tensor
]  # states [n, T, s], actions [n, T, a] | None, lengths [n]


@dataclass(frozen=True)
class RawTrajectories:
    """N recorded trajectories, float32, with the columns identical in every one stored once.

    Attributes:
        varying: ``[N, T, v]`` float32 the state columns that differ between trajectories.
        constant: ``[T, c]`` float32 the state columns that are the same in every trajectory
            (Driver's other car follows one fixed plan).
        columns: ``[s]`` int64: column ``j`` of a full state is ``varying[..., columns[j]]`` for
            ``columns[j] >= 0``, else ``constant[..., -1 - columns[j]]``.
        lengths: ``[N]`` int64 recorded steps.
        actions: ``[N, T, a]`` float32 actions, or None.
    """

    varying: Tensor
    constant: Tensor
    columns: Tensor
    lengths: Tensor
    actions: Tensor | None = None

    def __len__(self) -> int:
        return self.varying.shape[0]

    @property
    def state_dim(self) -> int:
        """``s``, the width of a full state."""
        return self.columns.numel()

    @property
    def nbytes(self) -> int:
        """Bytes held by the table's tensors."""
        parts = [self.varying, self.constant, self.columns, self.lengths]
        parts += [] if self.actions is None else [self.actions]
        return sum(p.numel() * p.element_size() for p in parts)

    @classmethod
    def from_rollout(cls, states: Tensor, lengths: Tensor, actions: Tensor | None = None) -> RawTrajectories:
        """The table of ``states [N, T, s]`` (float32), finding the columns shared by all rows."""
        states = states.float()
        same = (
            (states == states[:1]).all(0).all(0)
            if states.shape[0]
            else torch.zeros(states.shape[2], dtype=bool)
        )
        columns = torch.empty(states.shape[2], dtype=torch.int64)
        vary_idx = (~same).nonzero().flatten().cpu()
        const_idx = same.nonzero().flatten().cpu()
        columns[vary_idx] = torch.arange(vary_idx.numel())
        columns[const_idx] = -1 - torch.arange(const_idx.numel())
        return cls(
            states[:, :, vary_idx.to(states.device)].contiguous(),
            states[0][:, const_idx.to(states.device)].contiguous(),
            columns.to(states.device),
            lengths.to(torch.int64),
            None if actions is None else actions.float().contiguous(),
        )

    def take(self, rows: Tensor, device=None) -> TrajectoryBatch:
        """Full ``states [n, T, s]``, ``actions`` and ``lengths`` of ``rows [n]``, on ``device``."""
        device = self.varying.device if device is None else torch.device(device)
        rows_here = rows.to(self.varying.device)
        varying = self.varying[rows_here].to(device)
        constant = self.constant.to(device).expand(varying.shape[0], -1, -1)
        cols = self.columns.to(device)
        full = torch.cat([varying, constant], -1)
        index = torch.where(cols >= 0, cols, varying.shape[2] - 1 - cols)
        states = full[:, :, index]
        actions = None if self.actions is None else self.actions[rows_here].to(device)
        return states, actions, self.lengths[rows_here].to(device)

    def select(self, rows: Tensor) -> RawTrajectories:
        """The table of ``rows [n]`` (int64 indices) only, in that order."""
        rows = rows.to(self.varying.device)
        actions = None if self.actions is None else self.actions[rows]
        return RawTrajectories(self.varying[rows], self.constant, self.columns, self.lengths[rows], actions)

    def to_tensors(self) -> dict[str, Tensor]:
        """The table as named CPU tensors (for safetensors)."""
        out = {
            "varying": self.varying.cpu(),
            "constant": self.constant.cpu(),
            "columns": self.columns.cpu(),
            "lengths": self.lengths.cpu(),
        }
        if self.actions is not None:
            out["actions"] = self.actions.cpu()
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor]) -> RawTrajectories:
        """The table :meth:`to_tensors` wrote."""
        return cls(
            tensors["varying"],
            tensors["constant"],
            tensors["columns"],
            tensors["lengths"],
            tensors.get("actions"),
        )

    def to(self, device) -> RawTrajectories:
        """The table on ``device``."""
        move = lambda t: None if t is None else t.to(device)  # noqa: E731
        return RawTrajectories(
            *(move(t) for t in (self.varying, self.constant, self.columns, self.lengths, self.actions))
        )


def simulate_raw(task: Task, inputs: Tensor, chunk: int = 4096, device=None) -> RawTrajectories:
    """Roll out ``inputs [N, z]`` in chunks and keep the states as a :class:`RawTrajectories`."""
    device = inputs.device if device is None else torch.device(device)
    states, lengths, actions = [], [], []
    for part in inputs.split(chunk):
        r = task.rollout(part.to(device))
        states.append(r.states.float())
        lengths.append(r.lengths)
        actions.append(None if r.actions is None else r.actions.float())
    if not states:
        raise ValidationError("simulate_raw needs at least one input")
    acts = None if actions[0] is None else torch.cat(actions)
    return RawTrajectories.from_rollout(torch.cat(states), torch.cat(lengths), acts)


class TrajectorySource:
    """The trajectories a pool's pairs index, read from a stored table or re-simulated.

    Args:
        inputs: ``[N, z]`` float inputs of the trajectories (None when only a stored table exists).
        pairs: ``[K, 2]`` int64 rows of each pair's two sides.
        task: the task that re-simulates ``inputs`` (needed without ``raw``).
        raw: a stored :class:`RawTrajectories` of the N trajectories, or None (re-simulate).
        chunk: trajectories simulated or embedded at once.
    """

    def __init__(
        self,
        inputs: Tensor | None,
        pairs: Tensor,
        task: Task | None = None,
        raw: RawTrajectories | None = None,
        chunk: int = 8192,
    ):
        if raw is None and (task is None or inputs is None):
            raise UnsupportedError(
                "learned features need the pool's raw trajectories: build the pool with "
                "--trajectories, or give the task so that they can be re-simulated"
            )
        self.inputs, self.pairs, self.task, self.raw, self.chunk = inputs, pairs, task, raw, int(chunk)

    @classmethod
    def from_pool(cls, pool: QueryPool, task: Task | None = None, store: str = "auto", chunk: int = 8192):
        """The pool's trajectory table (``store``: ``"auto"``, ``"stored"`` or ``"simulate"``).

        ``"auto"`` uses the pool's stored table (``pool.raw_trajectories``) when it has one,
        else re-simulates with ``task`` (default ``pool.make_task()``).

        Raises:
            UnsupportedError: ``"stored"`` for a pool that stores no trajectories.
            ValidationError: an unknown ``store``.
        """
        if pool.pairs is not None and pool.trajectories is not None:
            inputs, pairs = pool.trajectories.inputs, pool.pairs
        else:
            k = len(pool)
            inputs = None if pool.inputs is None else pool.inputs.reshape(2 * k, -1)
            pairs = torch.arange(2 * k, device=pool.device).reshape(k, 2)
        raw = pool.raw_trajectories
        if store == "simulate":
            raw = None
        elif store == "stored" and raw is None:
            raise UnsupportedError("the pool stores no raw trajectories; build it with --trajectories")
        elif store not in ("auto", "stored", "simulate"):
            raise ValidationError(f"unknown trajectory store '{store}'; known: auto, simulate, stored")
        if raw is None and task is None:
            task = pool.make_task("re-simulate its trajectories for learned features")
        return cls(inputs, pairs, task, raw, chunk)

    def __len__(self) -> int:
        return len(self.raw) if self.raw is not None else self.inputs.shape[0]

    @property
    def stored(self) -> bool:
        """Whether the trajectories come from a stored table (else re-simulation)."""
        return self.raw is not None

    def take(self, rows: Tensor, device=None) -> TrajectoryBatch:
        """``states [n, T, s]``, ``actions [n, T, a] | None``, ``lengths [n]`` of ``rows [n]``."""
        if self.raw is not None:
            return self.raw.take(rows, device)
        x = self.inputs[rows.to(self.inputs.device)]
        device = x.device if device is None else torch.device(device)
        r = self.task.rollout(x.to(device))
        return r.states.float(), None if r.actions is None else r.actions.float(), r.lengths.to(device)

    def chunks(self, device=None, chunk: int | None = None) -> Iterator[tuple[int, TrajectoryBatch]]:
        """``(start, trajectories)`` for consecutive chunks of all N trajectories."""
        step = chunk or self.chunk
        for start in range(0, len(self), step):
            rows = torch.arange(start, min(len(self), start + step))
            yield start, self.take(rows, device)
