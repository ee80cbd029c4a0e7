"""DPP batch selection (Biyik, Wang, Anari & Sadigh 2019): greedy MAP of an L-ensemble.

Over the top-B shortlist the kernel is

    L_ij = q_i q_j exp(-|psi_i - psi_j|^2 / (2 R^2)),   q_i = max(value_i, min_quality) ** gamma,

a quality term (q, from the objective) times an RBF similarity (diversity). ``gamma`` trades
the two: 0 ignores the values (pure diversity), larger values weigh quality more. The
values are clamped at ``min_quality`` because a quality must be positive (objectives such
as volume removal or information gain are non-negative, and may be exactly 0).
``R`` (``bandwidth``) defaults to the median nearest-neighbour distance within the
shortlist, so that typical neighbours are about ``exp(-1/2)`` similar; when that median is 0
(many duplicates) the median of the positive nearest-neighbour distances is used, and 1 when
all points coincide.

The batch is the greedy MAP: start from the empty set and repeatedly add the item that
maximises ``log det L_S``, computed by the incremental Cholesky algorithm of Chen, Zhang &
Zhou (2018, "Fast greedy MAP inference for determinantal point processes") in O(B b^2):
``d_i^2`` holds ``det L_{S+i} / det L_S``, each pick updates it with one new Cholesky row.
The first pick maximises ``d_i^2 = L_ii = q_i^2``, i.e. the largest ``q``; for ``gamma > 0``
``q`` is non-decreasing in the value, and argmax ties go to the lower shortlist position, so
the first pick is the top query (shortlist position 0; with ``gamma = 0`` all q are equal and
the tie rule picks it too). Once the remaining gains fall below ``tol`` times the largest
``L_ii`` (every candidate is numerically in the span of the chosen ones, e.g. duplicates),
the batch is filled up with the best remaining shortlist queries in order.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..checks import check_number
from .base import SELECTORS, as_pool_index, pairwise_distances, shortlist

DEFAULT_MIN_QUALITY = 1e-12
DEFAULT_TOL = 1e-10


def median_nn_distance(distances: Tensor) -> float:
    """Median distance of each point to its nearest other point (0-free, see module docs).

    Args:
        distances: ``[B, B]`` distances with a zero diagonal, ``B >= 1``.

    Returns:
        The bandwidth as a positive float.
    """
    B = distances.shape[0]
    if B < 2:
        return 1.0
    off = distances.clone()
    off.fill_diagonal_(float("inf"))
    nn = off.min(dim=1).values
    median = float(torch.quantile(nn, 0.5))  # the mean of the two middle values for even B
    if median > 0:
        return median
    positive = nn[nn > 0]
    return float(torch.quantile(positive, 0.5)) if positive.numel() else 1.0


def dpp_kernel(
    psi: Tensor,
    values: Tensor,
    *,
    gamma: float = 1.0,
    bandwidth: float | None = None,
    min_quality: float = DEFAULT_MIN_QUALITY,
) -> Tensor:
    """The L-ensemble kernel ``L = diag(q) S diag(q)`` over a shortlist.

    Args:
        psi: ``[B, d]`` feature differences.
        values: ``[B]`` objective values.
        gamma: quality exponent, ``>= 0``.
        bandwidth: RBF length scale R ``> 0``; None: :func:`median_nn_distance`.
        min_quality: values are clamped at this positive number before the power.

    Returns:
        ``[B, B]`` float64 positive semi-definite kernel on ``psi.device``.
    """
    distances = pairwise_distances(psi.to(torch.float64))
    if bandwidth is None:
        bandwidth = median_nn_distance(distances)
    q = values.to(torch.float64).clamp_min(min_quality).pow(gamma)
    similarity = torch.exp(-distances.pow(2) / (2.0 * bandwidth**2))
    return q.unsqueeze(1) * similarity * q.unsqueeze(0)


def greedy_map(kernel: Tensor, b: int, *, tol: float = DEFAULT_TOL) -> Tensor:
    """Greedy MAP of a DPP by incremental Cholesky updates (Chen et al. 2018).

    Args:
        kernel: ``[B, B]`` positive semi-definite matrix (float64 recommended).
        b: number of items, ``1 <= b <= B``.
        tol: stop the updates once the best gain ``d_j^2`` is at most ``tol * max_i L_ii``;
            the rest of the batch is then the lowest remaining positions in order.

    Returns:
        ``LongTensor [b]`` distinct positions in pick order on ``kernel.device``.
    """
    B = kernel.shape[0]
    device = kernel.device
    gains = torch.diagonal(kernel).clone()  # d_i^2
    floor = tol * float(gains.max()) if B else 0.0
    rows = torch.zeros(b, B, dtype=kernel.dtype, device=device)  # Cholesky rows c_i, one per pick
    chosen = torch.zeros(B, dtype=torch.bool, device=device)
    picks: list[Tensor] = []
    for step in range(b):
        gains = gains.masked_fill(chosen, -float("inf"))
        j = torch.argmax(gains)
        if float(gains[j]) <= floor:
            break
        picks.append(j)
        chosen[j] = True
        e = (kernel[j] - rows[:step, j] @ rows[:step]) / gains[j].sqrt()
        rows[step] = e
        gains = gains - e.pow(2)
    if len(picks) < b:
        rest = torch.nonzero(~chosen).squeeze(1)[: b - len(picks)]
        return torch.cat([torch.stack(picks), rest]) if picks else rest
    return torch.stack(picks)


@SELECTORS.register("dpp")
def dpp_selection(
    psi: Tensor,
    values: Tensor,
    b: int,
    *,
    prefilter: int | None = None,
    generator: torch.Generator | None = None,
    gamma: float = 1.0,
    bandwidth: float | None = None,
    min_quality: float = DEFAULT_MIN_QUALITY,
    tol: float = DEFAULT_TOL,
) -> Tensor:
    """DPP selection: the greedy MAP batch of a quality-times-RBF L-ensemble over the top B.

    See :mod:`torchpref.selectors.dpp` for the kernel, the bandwidth rule, the first pick
    (the top query for ``gamma >= 0``) and the fill-up for singular kernels. Deterministic;
    ``generator`` is unused.

    Args:
        psi: ``[K, d]`` feature differences (floating, finite).
        values: ``[K]`` objective values, higher is better; ``-inf`` entries are excluded.
        b: batch size, ``1 <= b <=`` number of non-excluded queries.
        prefilter: ``B`` (default ``20 b``), see :mod:`torchpref.selectors.base`.
        generator: unused.
        gamma: quality exponent, ``>= 0`` (0: diversity only).
        bandwidth: RBF length scale R ``> 0``; None: the median nearest-neighbour distance.
        min_quality: positive floor applied to the values before ``** gamma``.
        tol: relative gain below which the greedy stops and fills up (see :func:`greedy_map`).

    Returns:
        ``LongTensor [b]`` of distinct pool indices on ``psi.device``, in pick order.
    """
    _check_number(gamma, "gamma", allow_zero=True)
    _check_number(min_quality, "min_quality")
    _check_number(tol, "tol", allow_zero=True)
    if bandwidth is not None:
        _check_number(bandwidth, "bandwidth")
    short = shortlist(psi, values, b, prefilter)
    kernel = dpp_kernel(short.psi, short.values, gamma=gamma, bandwidth=bandwidth, min_quality=min_quality)
    return as_pool_index(greedy_map(kernel, b, tol=tol), short)


_check_number = check_number
