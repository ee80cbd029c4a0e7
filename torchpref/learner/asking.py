"""An :class:`~torchpref.ActiveLearner` asked on its own: ``ask``, ``score`` and the non-batch synthesis.

A learner asked alone is a population of one: :meth:`Asking.ask` and :meth:`Asking.score` run
:func:`~torchpref.learner.batched.ask_together` and ``score_together``, which draw, score and
choose through the learner's own hooks (``excluded_for``, ``choose``, ``note_batch``, ... in
:mod:`.active`), the same path a study's many participants take together. The non-batch
method's query is synthesised here instead, and handed out through the learner's ledger.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from torch import Tensor

from ..checks import check_integer
from ..parallel import single_threaded
from .records import Batch


class Asking:
    """The asking-alone half of :class:`~torchpref.ActiveLearner`: ``ask``, ``score``, synthesis.

    It reads the learner's pool, selector, ledger, streams, batch size and objective.
    """

    @single_threaded
    def ask(self, b: int | None = None) -> Batch:
        """The next ``b`` queries (default the batch size); never one still awaiting its answer.

        The first batch of a run is random, as in the paper; later ones come from the method.

        Raises:
            TypeError: ``b`` is not an integer (e.g. ``"3"`` or ``2.5``).
            ValueError: ``b`` is not positive, or more than the queries left in the pool.
        """
        b = self.batch_size if b is None else check_integer(b, "b")
        if self.selector is None and self.num_answered + self.num_pending > 0:
            start = time.perf_counter()
            batch, info = self._ask_synthesised(b)
            extra = {"inputs": batch.inputs.tolist(), "psi": batch.psi.tolist(), **info}
            self.note_batch(batch, time.perf_counter() - start, extra)
            return batch
        from .batched import ask_together

        return ask_together([self], [b])[0]  # the single learner is the population of one

    @single_threaded
    def score(self, excluded: Tensor | None = None) -> Tensor:
        """Objective values ``[K]`` of every pool query under the current posterior.

        ``-inf`` for excluded queries, and outside the shortlist in two-stage scoring.
        """
        from .batched import score_together

        self.posterior()
        return score_together([self], [excluded])[0]

    @property
    def two_stage_keep(self) -> int:
        """The shortlist of two-stage scoring: ``max(50 B, K / 10)`` (B the prefilter)."""
        prefilter = self.prefilter or 20 * self.batch_size
        return max(50 * prefilter, len(self.pool) // 10)  # measured: 99%+ of top-B sets exact

    def _ask_synthesised(self, b: int) -> tuple[Batch, dict[str, Any]]:
        """The non-batch method's query, synthesised by L-BFGS, and what its search reports."""
        from ..optim import synthesize_query

        objective = self.make_objective(self.scoring_samples())
        result = synthesize_query(
            self.task,
            objective,
            pool=self.pool,
            exclude=self.ledger.excluded(self.allow_repeats),
            generator=self.streams.synth,
            gradient=self.synthesis,
        )
        info = {
            "synthesis": {
                "value": result.value,
                "pool_value": result.pool_value,
                "iterations": result.iterations,
                "status": result.status,
                "evaluations": result.evaluations,
                "source": result.source,
                "seconds": result.seconds,
                "gradient": result.gradient,
                "starts": result.starts,
            }
        }
        idx = torch.full((1,), -1, dtype=torch.long, device=self.device)
        values = torch.tensor([result.value], device=self.device)
        psi = result.psi.reshape(1, -1).to(self.device, torch.float32)
        inputs = result.inputs.reshape(1, 2, -1).to(self.device)
        return Batch(self.ledger.hand_out(idx, psi, inputs), idx, inputs, psi, values), info
