"""K-medoids over a shortlist, and the paper's medoid selection built on it.

K-medoids here is the BUILD initialisation of PAM (Kaufman & Rousseeuw) followed by
alternating (Voronoi-iteration) updates (as in Bauckhage 2015): assign every point to its
nearest medoid, move each medoid to the member of its cluster with the least summed distance
to the other members, repeat until no medoid moves or ``max_iter`` rounds have run. It is
deterministic and works on the ``[n, n]`` distance matrix only (loops over rounds and over
the b clusters, never over points).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..checks import check_integer
from ..errors import ValidationError
from .base import SELECTORS, as_pool_index, pairwise_distances, shortlist

DEFAULT_MAX_ITER = 100


def kmedoids(distances: Tensor, k: int, *, max_iter: int = DEFAULT_MAX_ITER) -> tuple[Tensor, Tensor]:
    """K-medoids clustering of ``n`` points given their distance matrix.

    BUILD: the first medoid is the point with the least summed distance to all points; each
    next one is the non-medoid that lowers the total distance-to-nearest-medoid the most.
    Ties go to the lower position (callers pass points best first, so ties favour better
    queries). Then alternate: assign each point to its nearest medoid (ties: the earlier
    medoid; a medoid always belongs to its own cluster, so no cluster is ever empty, even
    with duplicate points), then replace a medoid by the member with the least summed distance
    to its cluster, only if strictly better (so the loop cannot cycle).

    Args:
        distances: ``[n, n]`` symmetric non-negative distances with a zero diagonal (any float
            dtype, any device).
        k: number of clusters, ``1 <= k <= n``.
        max_iter: cap on the alternating rounds.

    Returns:
        ``(medoids, labels)``: ``LongTensor [k]`` distinct positions of the medoids (in
        cluster order) and ``LongTensor [n]`` the cluster of each point (``labels[medoids[c]]
        == c``), both on ``distances.device``. At convergence each medoid minimises the summed
        distance to the members of its cluster.
    """
    n = distances.shape[0]
    if distances.dim() != 2 or distances.shape[1] != n:
        raise ValidationError(f"distances must be a square n x n matrix, got shape {tuple(distances.shape)}")
    check_integer(k, "number of clusters k", high=n)
    check_integer(max_iter, "max_iter", low=0)
    device = distances.device
    medoids = torch.empty(k, dtype=torch.long, device=device)
    is_medoid = torch.zeros(n, dtype=torch.bool, device=device)
    first = torch.argmin(distances.sum(0))
    medoids[0] = first
    is_medoid[first] = True
    nearest = distances[first].clone()  # [n] distance of each point to its nearest medoid
    for c in range(1, k):
        gain = (nearest.unsqueeze(0) - distances).clamp_min(0).sum(1)  # [n] drop in total cost
        gain = gain.masked_fill(is_medoid, -1.0)
        pick = torch.argmax(gain)
        medoids[c] = pick
        is_medoid[pick] = True
        nearest = torch.minimum(nearest, distances[pick])

    arange_k = torch.arange(k, device=device)
    labels = _assign(distances, medoids, arange_k)
    for _ in range(max_iter):
        members = labels.unsqueeze(1) == arange_k.unsqueeze(0)  # [n, k]
        cost = distances @ members.to(distances.dtype)  # [n, k] summed distance to each cluster
        cost = cost.masked_fill(~members, float("inf"))
        best_cost, best = cost.min(0)
        current_cost = cost.gather(0, medoids.unsqueeze(0)).squeeze(0)
        moved = best_cost < current_cost
        if not bool(moved.any()):
            break
        medoids = torch.where(moved, best, medoids)
        labels = _assign(distances, medoids, arange_k)
    return medoids, labels


def _assign(distances: Tensor, medoids: Tensor, arange_k: Tensor) -> Tensor:
    """Nearest medoid of every point (``LongTensor [n]``); each medoid keeps its own cluster."""
    labels = torch.argmin(distances[:, medoids], dim=1)
    labels[medoids] = arange_k
    return labels


@SELECTORS.register("medoids")
def medoid_selection(
    psi: Tensor,
    values: Tensor,
    b: int,
    *,
    prefilter: int | None = None,
    generator: torch.Generator | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
) -> Tensor:
    """Medoid selection: the medoids of ``b`` K-medoids clusters of the top-B queries.

    The top ``B`` queries by value (ties: lower pool index first) are clustered into ``b``
    clusters by Euclidean distance between their ``psi`` (see :func:`kmedoids`); the medoids
    are returned. Deterministic; ``generator`` is unused.

    Args:
        psi: ``[K, d]`` feature differences (floating, finite).
        values: ``[K]`` objective values, higher is better; ``-inf`` entries are excluded.
        b: batch size, ``1 <= b <=`` number of non-excluded queries.
        prefilter: ``B`` (default ``20 b``), see :mod:`torchpref.selectors.base`.
        generator: unused.
        max_iter: cap on the alternating K-medoids rounds.

    Returns:
        ``LongTensor [b]`` of distinct pool indices on ``psi.device``, in cluster order (the
        first is the BUILD step's most central point).
    """
    short = shortlist(psi, values, b, prefilter)
    medoids, _ = kmedoids(pairwise_distances(short.psi), b, max_iter=max_iter)
    return as_pool_index(medoids, short)
