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

import inspect

import torch
from torch import Tensor

from ..checks import check_integer
from ..errors import TorchprefTypeError, UnknownNameError
from . import boundary, clustering, dpp, elimination, greedy  # noqa: F401  (register the selectors)
from .base import SELECTORS, SelectorFn

__all__ = ["SELECTORS", "Selector", "select"]


class Selector:
    """A batch selector with its options, ready to call: what ``ActiveLearner(selector=...)`` takes.

    Args:
        method: a name in :data:`SELECTORS`, or a function with the selector signature
            ``fn(psi [K, d], values [K], b, *, prefilter, generator, **options) -> [b]``.
        prefilter: ``B``, the shortlist the diversity selectors work on (default ``20 b``).
        **options (Any): the selector's own keyword options (e.g. ``gamma`` for ``dpp``), checked
            against its signature here, not at the first batch.

    >>> psi = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [-1.0, 0.0]])
    >>> values = torch.tensor([0.9, 0.8, 0.7, 0.1])
    >>> chooser = Selector("successive_elimination", prefilter=3)
    >>> chooser, chooser(psi, values, 2)
    (Selector('successive_elimination', prefilter=3), tensor([0, 2]))
    >>> Selector("dpp", sharpness=2.0)
    Traceback (most recent call last):
    ...
    torchpref.errors.UnknownNameError: unknown option(s) sharpness for selector 'dpp'; valid: gamma, ...tol
    """

    def __init__(self, method: str | SelectorFn, *, prefilter: int | None = None, **options):
        if isinstance(method, str):
            fn, name = SELECTORS.get(method), method
        elif callable(method):  # a registered function keeps its registry name
            names = [n for n in SELECTORS.names() if SELECTORS.get(n) is method]
            fn, name = method, names[0] if names else getattr(method, "__name__", type(method).__name__)
        else:
            raise TorchprefTypeError(
                f"a selector is a registry name or a selector function, got {type(method).__name__}"
            )
        if prefilter is not None:
            check_integer(prefilter, "prefilter")
        params = inspect.signature(fn).parameters
        if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
            valid = [
                n
                for n, p in params.items()
                if p.kind is p.KEYWORD_ONLY and n not in ("prefilter", "generator")
            ]
            unknown = sorted(set(options) - set(valid))
            if unknown:
                raise UnknownNameError(
                    f"unknown option(s) {', '.join(unknown)} for selector '{name}'; "
                    f"valid: {', '.join(valid) or 'none'}"
                )
        self.fn, self.name, self.prefilter, self.options = fn, name, prefilter, dict(options)

    def __call__(
        self, psi: Tensor, values: Tensor, b: int, *, generator: torch.Generator | None = None
    ) -> Tensor:
        """``LongTensor [b]`` of distinct indices into ``psi [K, d]``, chosen with ``values [K]``."""
        return self.fn(psi, values, b, prefilter=self.prefilter, generator=generator, **self.options)

    def __repr__(self) -> str:
        extra = ([f"prefilter={self.prefilter}"] if self.prefilter is not None else []) + [
            f"{k}={v!r}" for k, v in self.options.items()
        ]
        return f"Selector({', '.join([repr(self.name), *extra])})"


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
        **options (Any): the selector's own keyword options (e.g. ``gamma`` for ``dpp``).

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
