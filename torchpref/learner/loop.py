"""The loop every learner runs: ask a batch, have the user answer it, tell, record, call back."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..checks import check_positive
from ..errors import ValidationError
from .records import BatchRecord

if TYPE_CHECKING:
    from ..users import User
    from .protocol import Learner


def run_batches(learner: Learner, user: User, num_queries: int) -> list[BatchRecord]:
    """Ask ``num_queries`` queries of ``learner`` in batches, answering each with ``user``.

    The learner's callbacks see ``on_start(learner)``, ``on_batch(record)`` after each batch
    and ``on_end(records)``.

    Raises:
        ValueError: ``num_queries`` not positive, or not a multiple of the batch size.
    """
    check_positive(num_queries, "num_queries")
    if num_queries % learner.batch_size:
        raise ValidationError(
            f"num_queries {num_queries} is not a multiple of batch_size {learner.batch_size}"
        )
    records: list[BatchRecord] = []
    for cb in learner.callbacks:
        cb.on_start(learner)
    while learner.num_answered < num_queries:
        batch = learner.ask(learner.batch_size)  # sample the posterior, score the pool, select
        # the human (or a simulation) answers; a user with features of its own looks the queries up
        answers = user.answer_batch(batch) if hasattr(user, "answer_batch") else user.answer(batch.psi)
        learner.tell(batch.ids, answers)
        records.append(learner.record(answers.tolist()))  # alignment, timings, diagnostics
        for cb in learner.callbacks:
            cb.on_batch(records[-1])
    for cb in learner.callbacks:
        cb.on_end(records)
    return records
