"""What every learner is: the interface the loop, populations, studies and the command line drive."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from torch import Tensor

from .records import Batch, BatchRecord

if TYPE_CHECKING:
    from ..pool import QueryPool
    from ..spec import LearnerSpec
    from ..users import User


@runtime_checkable
class Learner(Protocol):
    """A preference learner over a query pool.

    :class:`~torchpref.ActiveLearner` (the task's features) and
    :class:`~torchpref.features.NeuralActiveLearner` (learned features) both satisfy it.

    Attributes:
        pool: the candidate queries. batch_size: ``b``, queries per :meth:`ask` by default.
        callbacks: what :meth:`run` calls back.
    """

    pool: QueryPool
    batch_size: int
    callbacks: list

    @property
    def num_answered(self) -> int:
        """``n``, the queries answered so far."""

    @property
    def num_pending(self) -> int:
        """Queries handed out by :meth:`ask` and not yet answered."""

    @property
    def pending_ids(self) -> list[int]:
        """The ids of the queries awaiting answers, in the order they were handed out."""

    def ask(self, b: int | None = None) -> Batch:
        """The next ``b`` queries (default the batch size)."""

    def tell(self, ids: Tensor | Sequence[int], answers: Tensor | Sequence[int]) -> None:
        """Record answers (+1, -1, 0 for a tie where the noise model has them) for pending ids."""

    def record(self, answers: Sequence[int] = ()) -> BatchRecord:
        """A record of the state after the latest answers."""

    def run(self, user: User, num_queries: int) -> list[BatchRecord]:
        """Ask ``num_queries`` queries in batches, answering each batch with ``user``."""

    def state_dict(self) -> dict[str, Any]:
        """The whole state: tensors by name and JSON-able entries."""

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Take a state :meth:`state_dict` returned (same configuration and pool)."""

    def save(self, path: str | os.PathLike, **kwargs: Any) -> None:
        """Write the learner to one self-checking file (see :mod:`torchpref.learner.files`)."""

    def spec(self) -> LearnerSpec:
        """The learner's recipe (:func:`~torchpref.learner.make_learner` builds one from it)."""
