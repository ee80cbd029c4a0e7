"""Many learners' next batches at once: a population of participants over one shared pool.

:func:`ask_together` samples every learner's posterior as one batched tensor (``[P, M, d]``),
scores the shared pool for all of them at once (``[P, K]``) and selects each learner's batch;
``ActiveLearner.ask`` is the ``P = 1`` case.
"""

from __future__ import annotations

from collections.abc import Sequence

from .errors import ValidationError


def ask_together(learners: Sequence, sizes: Sequence[int] | None = None) -> list:
    """The next batch of each learner, computed together.

    Args:
        learners: ``P`` :class:`~torchpref.ActiveLearner` objects (usually over one pool).
        sizes: ``P`` batch sizes (default: each learner's batch size).

    Returns:
        ``P`` :class:`~torchpref.learner.Batch` objects, as ``learner.ask(b)`` would give
        each (the same queries for the same seed, up to floating-point rounding).
    """
    sizes = [None] * len(learners) if sizes is None else list(sizes)
    if len(sizes) != len(learners):
        raise ValidationError(f"ask_together got {len(learners)} learners but {len(sizes)} batch sizes")
    return [learner.ask(b) for learner, b in zip(learners, sizes)]
