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

    On the CPU it sorts the pairs once (NumPy) and walks them in order, dropping the later
    point of each pair whose points both remain (the same choices; about half the time of a
    full search per step at B = 200); elsewhere it is a torch loop of one argmin and two fills
    per step, with no host synchronisation until the end.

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
        return torch.from_numpy(_eliminate_numpy(distances, b)).to(device=distances.device, dtype=torch.long)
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


def _eliminate_numpy(distances: Tensor, b: int) -> np.ndarray:
    """:func:`eliminate` on the host, from the pairs sorted once instead of a search per step.

    Dropping a point only removes pairs, so each step's closest remaining pair (first in
    row-major order among equals) is the next pair, in the order of (distance, first
    position, second position), whose points both remain: one stable sort of the ``B (B - 1)
    / 2`` pairs and a walk along it make the very same choices as searching the masked
    matrix at every step.
    """
    work = distances.detach().to("cpu", torch.float64).numpy()
    B = work.shape[0]
    first, second = np.triu_indices(B, 1)  # row-major order of the upper triangle
    pairs = work[first, second]
    order = np.argsort(pairs)  # the fast sort; equal distances need the stable one
    ranked = pairs[order]
    if (ranked[1:] == ranked[:-1]).any():
        order = np.argsort(pairs, kind="stable")
    alive = [True] * B
    drops = B - b
    for start in range(0, len(order) if drops else 0, _WALK):  # a block at a time: most walks end early
        block = order[start : start + _WALK]
        for i, j in zip(first[block].tolist(), second[block].tolist()):
            if alive[i] and alive[j]:
                alive[j] = False  # the later position of the pair
                drops -= 1
                if drops == 0:
                    return np.flatnonzero(alive)
    return np.flatnonzero(alive)


_WALK = 2048  # pairs converted to Python integers at a time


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
