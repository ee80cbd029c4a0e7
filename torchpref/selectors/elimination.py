"""Successive elimination (Biyik & Sadigh 2018): drop the worse of the closest pair until b remain."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..errors import UnknownNameError
from .base import SELECTORS, as_pool_index, pairwise_distances, shortlist


def eliminate(distances: Tensor, b: int, *, backend: str = "auto") -> Tensor:
    """Run successive elimination on points sorted best first.

    Positions are shortlist positions, ordered by value (non-increasing; equal values by
    lower pool index). Each step takes the closest remaining pair (the first minimum of the
    masked ``[B, B]`` matrix in row-major order, so equal distances go to the pair with the
    lower first position, then the lower second position) and drops the point with the lower
    value. Because the positions are sorted, that is always the later position of the pair:
    with equal values the one later in the shortlist (the higher pool index) goes. The dropped
    point's row and column are masked to ``+inf``; nothing is recomputed. Position 0 (the top
    query) is never the later one of a pair, so it always survives.

    On the CPU the loop runs in NumPy (several times faster than the same loop in torch ops
    for shortlists of a few hundred; timings in ``docs/results.md``); elsewhere it is a torch loop
    of one argmin and two fills per step, with no host synchronisation until the end.

    Args:
        distances: ``[B, B]`` symmetric distances (a zero or any diagonal; it is ignored).
        b: number of points to keep, ``1 <= b <= B``.
        backend: ``"auto"`` (NumPy on the CPU, torch elsewhere), ``"numpy"`` (copies to the
            host) or ``"torch"``; all give the same result.

    Returns:
        ``LongTensor [b]`` ascending surviving positions (best first) on ``distances.device``.
    """
    B = distances.shape[0]
    if backend not in ("auto", "numpy", "torch"):
        raise UnknownNameError(f"unknown elimination backend {backend!r}; known: auto, numpy, torch")
    if backend == "numpy" or (backend == "auto" and distances.device.type == "cpu"):
        work = distances.detach().to("cpu", torch.float64).numpy().copy()
        np.fill_diagonal(work, np.inf)
        flat = work.reshape(-1)
        alive = np.ones(B, dtype=bool)
        for _ in range(B - b):
            drop = int(np.argmin(flat)) % B  # column of the first minimum: the later position
            work[drop, :] = np.inf
            work[:, drop] = np.inf
            alive[drop] = False
        return torch.from_numpy(np.flatnonzero(alive)).to(device=distances.device, dtype=torch.long)
    work = distances.detach().to(torch.float64).clone()
    work.fill_diagonal_(float("inf"))
    flat = work.view(-1)
    alive = torch.ones(B, dtype=torch.bool, device=work.device)
    for _ in range(B - b):
        drop = torch.argmin(flat).remainder(B).view(1)
        work.index_fill_(0, drop, float("inf"))
        work.index_fill_(1, drop, float("inf"))
        alive.index_fill_(0, drop, False)
    return torch.nonzero(alive).squeeze(1)


@SELECTORS.register("successive_elimination")
def successive_elimination(
    psi: Tensor,
    values: Tensor,
    b: int,
    *,
    prefilter: int | None = None,
    generator: torch.Generator | None = None,
    backend: str = "auto",
) -> Tensor:
    """Successive elimination: from the top B, drop the lower-valued query of the closest pair.

    Repeats until ``b`` queries remain (distances are Euclidean between ``psi`` rows, in
    float64). Ties: equal values drop the query later in the shortlist order (keeping the
    lower pool index); equal distances take the first pair in row-major order of the
    shortlist positions. The highest-valued query is never dropped (the paper's convergence
    guarantee rests on it). Deterministic; ``generator`` is unused.

    Args:
        psi: ``[K, d]`` feature differences (floating, finite).
        values: ``[K]`` objective values, higher is better; ``-inf`` entries are excluded.
        b: batch size, ``1 <= b <=`` number of non-excluded queries.
        prefilter: ``B`` (default ``20 b``), see :mod:`torchpref.selectors.base`.
        generator: unused.
        backend: the elimination loop's backend, see :func:`eliminate`.

    Returns:
        ``LongTensor [b]`` of distinct pool indices on ``psi.device``, best first.
    """
    short = shortlist(psi, values, b, prefilter)
    keep = eliminate(pairwise_distances(short.psi), b, backend=backend)
    return as_pool_index(keep, short)
