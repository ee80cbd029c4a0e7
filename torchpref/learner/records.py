"""What a learner hands out and what it reports: a :class:`Batch` of queries and a :class:`BatchRecord`.

Both learners (the task's features and learned ones) hand out the same ``Batch`` and emit the
same ``BatchRecord``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from torch import Tensor


@dataclass(frozen=True)
class Batch:
    """Queries handed to a user.

    Attributes:
        ids: ``[b]`` int64 query ids (unique within a learner; pass them back to ``tell``).
        indices: ``[b]`` int64 pool indices (``-1`` for synthesised queries).
        inputs: ``[b, 2, z]`` both sides' inputs.
        psi: ``[b, d]`` feature differences.
        values: ``[b]`` objective values (NaN for the random first batch).
    """

    ids: Tensor
    indices: Tensor
    inputs: Tensor
    psi: Tensor
    values: Tensor

    def __len__(self) -> int:
        return self.ids.numel()


@dataclass(frozen=True)
class BatchRecord:
    """What happened in one batch, emitted to callbacks after its answers.

    Attributes:
        queries: queries answered so far.
        alignment: ``w_true . w_hat / |w_hat|`` (None without ``w_true``).
        w_hat: ``[d]`` posterior mean of the unit samples.
        diagnostics: the sampler's (acceptance rate, ESS, R-hat, ...).
        indices: pool indices of the batch (``-1`` where synthesised).
        answers: the batch's answers.
        objective: objective values of the chosen queries (NaN for a random batch).
        sample_seconds: seconds to draw the posterior after this batch's answers.
        select_seconds: seconds to score and select this batch (0 for the random first batch).
        holdout_accuracy: share of held-out pairs whose true answer ``w_hat`` predicts.
        beta_mean: the posterior mean of the person's rationality, where it is inferred.
        beta_interval: its central 90% posterior interval ``[5%, 95%]``, where it is inferred.
        extra: method-specific fields (e.g. synthesised inputs and psi).
    """

    queries: int
    alignment: float | None
    w_hat: list[float]
    diagnostics: dict[str, float]
    indices: list[int]
    answers: list[int]
    objective: list[float]
    sample_seconds: float
    select_seconds: float
    holdout_accuracy: float | None = None
    beta_mean: float | None = None
    beta_interval: list[float] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The record as a flat JSON-able dict (the ``extra`` fields merged in)."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "extra"}
        out.update(self.extra)
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> BatchRecord:
        """The record :meth:`to_json` wrote (fields it does not know go back into ``extra``)."""
        names = [k for k in cls.__dataclass_fields__ if k != "extra"]
        known = {k: data[k] for k in names if k in data}
        return cls(**known, extra={k: v for k, v in data.items() if k not in names})
