"""Assembly: a pool's tensors from its chunks, its pairs drawn or read, identical pairs dropped."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .plan import PoolPlan
from .simulate import chunk_seed
from .trajectories import Trajectories, raw_from_chunks, trajectory_shape

MIN_PSI_NORM = 1e-6  # pairs whose feature difference is this short are dropped as identical


def pair_indices(plan: PoolPlan) -> Tensor:
    """``[K, 2]`` int64: all pairs ``i < j`` of the plan's trajectories, or its seeded subsample."""
    n = plan.pairs_from
    i, j = torch.triu_indices(n, n, offset=1)
    if plan.size is not None:
        g = torch.Generator().manual_seed(chunk_seed(plan.seed, 0, "pairs"))
        keep = torch.randperm(i.numel(), generator=g)[: plan.size].sort().values
        i, j = i[keep], j[keep]
    return torch.stack([i, j], 1)


def identical_rows(psi: Tensor) -> Tensor:
    """``[K]`` bool: rows of ``psi [K, d]`` that are finite and (nearly) zero."""
    return torch.isfinite(psi).all(1) & (psi.norm(dim=1) <= MIN_PSI_NORM)


def drop_identical(table: Tensor, pairs: Tensor) -> tuple[Tensor, int]:
    """``pairs [K, 2]`` without those whose sides' features in ``table [N, d]`` coincide."""
    same = identical_rows(table[pairs[:, 0]] - table[pairs[:, 1]])
    dropped = int(same.sum())
    return (pairs[~same] if dropped else pairs), dropped


def assemble(
    plan: PoolPlan,
    chunks: list[dict[str, Tensor]],
    device,
    manifest=None,
    *,
    pairs: Tensor | None = None,
) -> dict[str, Any]:
    """The pool's tensors from its chunks (a list this empties, to free them early).

    Args:
        plan: the pool's plan.
        chunks: ``{"inputs": [r, sides, z], "features": [r, sides, d]}`` per chunk, in order
            (and the :data:`TRAJECTORY_KEYS` tensors of a pool with trajectories).
        device: where the pool goes.
        manifest: the manifest to attach (default: the plan's).
        pairs: stored ``[K, 2]`` pair indices of a ``pairs_from`` pool (None: draw them).

    Returns:
        The keyword arguments of :class:`~torchpref.pool.QueryPool`: ``inputs``, ``features``,
        ``manifest``, ``pairs``, ``trajectories`` and ``raw_trajectories``, on ``device``.
    """
    manifest = dict(manifest or plan.manifest())
    has_inputs = all("inputs" in c for c in chunks)
    inputs = torch.cat([c["inputs"] for c in chunks]) if has_inputs else None
    features = torch.cat([c["features"] for c in chunks])
    raw = raw_from_chunks(chunks)
    chunks.clear()
    if raw is not None:
        manifest["trajectory_shape"] = trajectory_shape(raw)
    if plan.pairs_from is not None:
        table = Trajectories(features[:, 0], None if inputs is None else inputs[:, 0])
        if pairs is None:
            pairs, manifest["dropped_identical"] = drop_identical(table.features, pair_indices(plan))
        features = torch.stack([table.features[pairs[:, 0]], table.features[pairs[:, 1]]], 1)
        inputs = (
            None if inputs is None else torch.stack([table.inputs[pairs[:, 0]], table.inputs[pairs[:, 1]]], 1)
        )
        return {
            "inputs": None if inputs is None else inputs.to(device),
            "features": features.to(device),
            "manifest": manifest,
            "pairs": pairs.to(device),
            "trajectories": table.to(device),
            "raw_trajectories": None if raw is None else raw.to(device),
        }
    same = identical_rows(features[:, 0] - features[:, 1])
    dropped = int(same.sum())
    if dropped:
        keep = ~same
        inputs = None if inputs is None else inputs[keep]
        features = features[keep]
        if raw is not None:  # a dropped pair drops its two rows
            raw = raw.select(keep.repeat_interleave(2).nonzero().flatten())
    manifest["dropped_identical"] = dropped
    return {
        "inputs": None if inputs is None else inputs.to(device),
        "features": features.to(device),
        "manifest": manifest,
        "raw_trajectories": None if raw is None else raw.to(device),
    }
