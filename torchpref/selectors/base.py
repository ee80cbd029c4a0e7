"""What every selector shares: the registry, the input checks and the top-B shortlist.

Conventions (all selectors):

- ``psi`` is ``[K, d]`` (floating, finite); ``values`` is ``K`` (floating), higher is better.
  An entry of ``-inf`` in ``values`` marks an *excluded* query (already asked, or outside a
  two-stage shortlist): it is never selected. NaN or ``+inf`` in ``values`` is an error.
- ``b`` is a positive ``int`` no larger than the number of non-excluded queries.
- ``B = prefilter`` (default ``20 b``) is the size of the greedy shortlist the diversity
  selectors work on. ``B < b`` is an error; ``B`` larger than the number of non-excluded
  queries is clamped to that number, with a ``UserWarning`` when ``B`` was given explicitly
  (the default ``20 b`` clamps silently).
- The shortlist is ordered best first; equal values keep the lower pool index first, so every
  selector is a deterministic function of its inputs (and of the generator where one is used).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..checks import check_batch, check_integer, check_matrix
from ..errors import TorchprefTypeError, TorchprefWarning, ValidationError
from ..registry import Registry

SelectorFn = Callable[..., Tensor]

SELECTORS: Registry[SelectorFn] = Registry("selector")
"""The selectors by name; each maps ``(psi [K, d], values [K], b, *, prefilter, generator,
**options)`` to ``b`` distinct pool indices (``LongTensor [b]`` on ``psi.device``)."""

DEFAULT_PREFILTER_FACTOR = 20


def check_inputs(psi: Tensor, values: Tensor, b: int) -> int:
    """Validate a selector's inputs and return the number of non-excluded queries.

    Args:
        psi: ``[K, d]`` floating tensor, all finite.
        values: ``[K]`` floating tensor on ``psi``'s device; ``-inf`` marks an excluded query,
            NaN and ``+inf`` are errors.
        b: batch size, a positive ``int``.

    Returns:
        The number of queries whose value is not ``-inf``.
    """
    check_matrix(psi, "psi")
    if not isinstance(values, Tensor):
        raise TorchprefTypeError(f"values must be a torch.Tensor, got {type(values).__name__}")
    if values.dim() != 1 or values.shape[0] != psi.shape[0]:
        raise ValidationError(
            f"values must have shape ({psi.shape[0]},) to match psi {tuple(psi.shape)}, "
            f"got {tuple(values.shape)}"
        )
    if not values.is_floating_point():
        raise TorchprefTypeError(f"values must be a floating-point tensor, got {values.dtype}")
    if values.device != psi.device:
        raise ValidationError(f"values are on {values.device} but psi is on {psi.device}")
    num_nan = int(torch.isnan(values).sum())
    if num_nan:
        raise ValidationError(f"values hold {num_nan} NaN entries")
    num_posinf = int(torch.isposinf(values).sum())
    if num_posinf:
        raise ValidationError(
            f"values hold {num_posinf} +inf entries; only -inf is allowed (it marks excluded queries)"
        )
    K = psi.shape[0]
    check_batch(K, b)
    available = int(torch.isfinite(values).sum())
    if b > available:
        raise ValidationError(
            f"batch size b={b} is larger than the pool ({available} queries; "
            f"{K - available} of the {K} are excluded as -inf)"
        )
    return available


def check_prefilter(prefilter: int | None, b: int) -> None:
    """``prefilter`` is None or an ``int`` with ``B >= b`` (an error names both numbers)."""
    if prefilter is None:
        return
    check_integer(prefilter, "prefilter B (or None)")
    if prefilter < b:
        raise ValidationError(f"prefilter B={prefilter} is smaller than the batch size b={b}")


def resolve_prefilter(prefilter: int | None, b: int, available: int) -> int:
    """The shortlist size ``B``: ``prefilter`` (default ``20 b``), clamped to ``available``.

    Args:
        prefilter: requested ``B`` or None for ``20 b``.
        b: batch size (already checked).
        available: number of non-excluded queries (``>= b``).

    Returns:
        ``B`` with ``b <= B <= available``. An explicit ``prefilter`` larger than ``available``
        is clamped with a ``UserWarning``; the default clamps silently.
    """
    if prefilter is None:
        return min(DEFAULT_PREFILTER_FACTOR * b, available)
    check_prefilter(prefilter, b)
    if prefilter > available:
        warnings.warn(
            f"prefilter B={prefilter} is larger than the pool ({available} non-excluded queries); "
            f"using B={available}",
            TorchprefWarning,
            stacklevel=3,
        )
        return available
    return prefilter


def top_indices(values: Tensor, B: int) -> Tensor:
    """Pool indices of the ``B`` highest values, best first, ties broken by lower index.

    ``torch.topk`` finds the B-th value; everything strictly above it enters, then the lowest
    indices holding exactly that value fill up to ``B``; a stable sort orders the result.
    Excluded (``-inf``) entries never enter as long as ``B`` is at most the number of finite
    values.

    Args:
        values: ``[K]`` floating tensor.
        B: shortlist size, ``1 <= B <= K``.

    Returns:
        ``LongTensor [B]`` on ``values.device``.
    """
    threshold = torch.topk(values, B, sorted=False).values.min()
    above = torch.nonzero(values > threshold).squeeze(1)
    at = torch.nonzero(values == threshold).squeeze(1)[: B - above.shape[0]]
    index = torch.cat([above, at])  # each part ascending; no value is shared between the parts
    order = torch.sort(values[index], descending=True, stable=True).indices
    return index[order]


@dataclass(frozen=True)
class Shortlist:
    """The top-B candidates a diversity selector works on.

    Attributes:
        index: ``LongTensor [B]`` pool indices, best first (ties: lower pool index first).
        psi: ``[B, d]`` float64 copy of their feature differences.
        values: ``[B]`` float64 objective values (non-increasing).
    """

    index: Tensor
    psi: Tensor
    values: Tensor

    @property
    def size(self) -> int:
        """``B``, the shortlist's length."""
        return int(self.index.shape[0])


def shortlist(psi: Tensor, values: Tensor, b: int, prefilter: int | None) -> Shortlist:
    """Check the inputs and take the top-B shortlist (see :func:`top_indices`).

    Args:
        psi: ``[K, d]`` feature differences.
        values: ``[K]`` objective values (``-inf`` = excluded).
        b: batch size.
        prefilter: ``B`` or None for ``20 b``.

    Returns:
        The :class:`Shortlist` of ``B`` candidates.
    """
    available = check_inputs(psi, values, b)
    B = resolve_prefilter(prefilter, b, available)
    index = top_indices(values, B)
    return Shortlist(index=index, psi=psi[index].double(), values=values[index].double())


def pairwise_distances(x: Tensor) -> Tensor:
    """Exact Euclidean distances between the rows of ``x`` (no matmul shortcut).

    Args:
        x: ``[B, d]`` floating tensor.

    Returns:
        ``[B, B]`` tensor in ``x``'s dtype, symmetric, with an exact zero diagonal (and exact
        zeros between duplicate rows).
    """
    return torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist")


def as_pool_index(positions: Tensor, short: Shortlist) -> Tensor:
    """Map shortlist positions (``LongTensor [b]``) to pool indices on the shortlist's device."""
    return short.index[positions.to(short.index.device)]
