"""The two baselines: uniform random queries and the b best queries (greedy selection)."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import SELECTORS, check_inputs, check_prefilter, top_indices

DEFAULT_RANDOM_SEED = 0


@SELECTORS.register("random")
def random_selection(
    psi: Tensor,
    values: Tensor,
    b: int,
    *,
    prefilter: int | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """``b`` queries drawn uniformly without replacement among the non-excluded ones.

    The values only decide which queries are excluded (``-inf``); ``prefilter`` is checked
    (``B >= b``) but not used.

    Args:
        psi: ``[K, d]`` feature differences (floating, finite).
        values: ``[K]`` objective values; ``-inf`` entries are never drawn.
        b: batch size, ``1 <= b <=`` number of non-excluded queries.
        prefilter: checked, unused.
        generator: the source of randomness (the draw happens on the generator's device,
            normally the CPU); None uses a fresh generator seeded with 0, so the call is still
            reproducible. The same seed gives the same indices.

    Returns:
        ``LongTensor [b]`` of distinct pool indices on ``psi.device``, in draw order.
    """
    check_inputs(psi, values, b)
    check_prefilter(prefilter, b)
    if generator is None:
        generator = torch.Generator().manual_seed(DEFAULT_RANDOM_SEED)
    # The b largest of K i.i.d. uniform keys form a uniform random b-subset in random order;
    # excluded queries get key -1 so they never rank. float64 keys make ties negligible.
    keys = torch.rand(values.shape[0], generator=generator, device=generator.device, dtype=torch.float64)
    keys = keys.masked_fill(~torch.isfinite(values).to(keys.device), -1.0)
    return torch.topk(keys, b).indices.to(psi.device)


@SELECTORS.register("greedy")
def greedy_selection(
    psi: Tensor,
    values: Tensor,
    b: int,
    *,
    prefilter: int | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """The ``b`` highest-valued queries (the paper's greedy selection), best first.

    Equal values are ordered by lower pool index first. ``prefilter`` is checked (``B >= b``)
    but not used; ``generator`` is unused.

    Args:
        psi: ``[K, d]`` feature differences (floating, finite).
        values: ``[K]`` objective values, higher is better; ``-inf`` entries are excluded.
        b: batch size, ``1 <= b <=`` number of non-excluded queries.
        prefilter: checked, unused.
        generator: unused.

    Returns:
        ``LongTensor [b]`` of distinct pool indices on ``psi.device``, best first.
    """
    check_inputs(psi, values, b)
    check_prefilter(prefilter, b)
    return top_indices(values, b)
