"""Batch selectors: choose b queries from a scored pool (Biyik & Sadigh, CoRL 2018).

Every selector is a pure function of tensors registered in :data:`SELECTORS`::

    fn(psi [K, d], values [K], b, *, prefilter=None, generator=None, **options) -> LongTensor [b]

returning ``b`` distinct pool indices on ``psi.device``. ``values`` are objective values
(higher is better, ``-inf`` = excluded); the diversity selectors work on the top
``B = prefilter`` (default ``20 b``) queries. Conventions, checks and tie rules are in
:mod:`torchpref.selectors.base`; the methods are ``boundary_medoids``, ``dpp``, ``greedy``,
``medoids``, ``random`` and ``successive_elimination`` (docs/selectors.md compares them).
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import boundary, clustering, dpp, elimination, greedy  # noqa: F401  (register the selectors)
from .base import SELECTORS

__all__ = ["SELECTORS", "select"]


def select(
    method: str,
    psi: Tensor,
    values: Tensor,
    b: int,
    *,
    prefilter: int | None = None,
    generator: torch.Generator | None = None,
    **options,
) -> Tensor:
    """Choose ``b`` queries with the selector registered as ``method``.

    Args:
        method: a name in :data:`SELECTORS` (an unknown name raises ``ValueError`` listing
            the known ones).
        psi: ``[K, d]`` feature differences (floating, finite).
        values: ``[K]`` objective values, higher is better; ``-inf`` marks excluded queries.
        b: batch size, ``1 <= b <=`` number of non-excluded queries.
        prefilter: shortlist size ``B >= b`` for the diversity selectors (default ``20 b``).
        generator: randomness for the selectors that use any (``random``; the support-point
            directions of ``boundary_medoids`` in d >= 6).
        **options: the selector's own keyword options (e.g. ``gamma`` for ``dpp``).

    Returns:
        ``LongTensor [b]`` of distinct pool indices on ``psi.device``.

    >>> psi = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [-1.0, 0.0]])
    >>> values = torch.tensor([0.9, 0.8, 0.7, -float("inf")])  # the last one is excluded
    >>> select("greedy", psi, values, 2)
    tensor([0, 1])
    >>> select("successive_elimination", psi, values, 2)  # drops the near-duplicate of row 0
    tensor([0, 2])
    """
    return SELECTORS.get(method)(psi, values, b, prefilter=prefilter, generator=generator, **options)
