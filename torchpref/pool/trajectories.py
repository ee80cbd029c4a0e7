"""Trajectory tables of a pool: the ``pairs_from`` table and recorded rollouts split by chunk."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from ..features.trajectories import RawTrajectories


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


def raw_from_chunks(chunks: list[dict[str, Tensor]]) -> RawTrajectories | None:
    """The chunks' trajectories as one table (rows in chunk order, then side), or None.

    A state column is kept once in ``constant`` only if every chunk found it constant with the
    same values; elsewhere it is folded into ``varying``.
    """
    if not chunks or "states_varying" not in chunks[0]:
        return None
    from ..features.trajectories import RawTrajectories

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


def raw_chunk(raw: RawTrajectories, rows: Tensor, sides: int) -> dict[str, Tensor]:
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


def trajectory_shape(raw: RawTrajectories) -> dict[str, int | None]:
    """``{"steps": T, "state_dim": s, "action_dim": a or None}`` of a table, for the manifest."""
    return {
        "steps": int(raw.varying.shape[1]),
        "state_dim": raw.state_dim,
        "action_dim": None if raw.actions is None else int(raw.actions.shape[2]),
    }
