"""How an :class:`~torchpref.ActiveLearner` asks: choose pool queries (or synthesise one) and hand them out.

The first batch of a run is random, as in the paper; later ones are chosen by the selector from
the objective's values (:func:`~torchpref.learner.batched.ask_together` scores and chooses for
many learners at once through these methods), or synthesised by the non-batch method. Every
query handed out goes through the learner's :class:`~torchpref.learner.ledger.Ledger`.
"""

from __future__ import annotations

import math
import time

import torch
from torch import Tensor

from .. import selectors
from ..checks import check_integer
from ..errors import ValidationError
from ..parallel import single_threaded
from .records import Batch


class Asking:
    """The asking half of :class:`~torchpref.ActiveLearner`: ``ask``, ``choose``, ``score``.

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
            batch = self._ask_synthesised(b)
            self.note_batch(batch, time.perf_counter() - start)
            self._last_batch["inputs"] = batch.inputs.tolist()
            self._last_batch["psi"] = batch.psi.tolist()
            self._last_batch.update(self._synthesis_info)
            return batch
        from .batched import ask_together

        return ask_together([self], [b])[0]  # the single learner is the population of one

    def note_batch(self, batch: Batch, seconds: float) -> None:
        """Record the batch just handed out (for :meth:`record`): its indices, values, time."""
        self._last_batch = {
            "select_seconds": seconds if batch.values.isfinite().any() else 0.0,
            "indices": batch.indices.tolist(),
            "objective": batch.values.tolist(),
        }

    def excluded_for(self, b: int) -> Tensor:
        """``[K]`` bool: the pool queries a batch of ``b`` may not take (asked, or pending).

        Raises:
            ValidationError: fewer than ``b`` queries are left.
        """
        excluded = self.ledger.excluded(self.allow_repeats)
        available = len(self.pool) - int(excluded.sum())
        if b > available:
            raise ValidationError(
                f"batch size b={b} is larger than the queries left in the pool ({available})"
            )
        return excluded

    @property
    def asks_at_random(self) -> bool:
        """Whether the next pool batch is random (the first batch, or the random method)."""
        first = self.num_answered + self.num_pending == 0
        return first or self.selector is None or self.selector.fn is selectors.SELECTORS.get("random")

    def choose(self, values: Tensor | None, excluded: Tensor, b: int) -> Batch:
        """Select ``b`` pool queries from ``values [K]`` (None: at random) and hand them out."""
        if values is None:
            values = torch.zeros(len(self.pool), device=self.device).masked_fill_(excluded, -math.inf)
            idx = selectors.select("random", self.pool.psi, values, b, generator=self.streams.selector)
            chosen = torch.full((b,), math.nan, device=self.device)
        else:
            idx = self.selector(self.pool.psi, values, b, generator=self.streams.selector)
            chosen = values[idx]
        # a pool of features alone has no inputs: its queries carry `[b, 2, 0]`
        pool_inputs = self.pool.inputs
        inputs = pool_inputs[idx] if pool_inputs is not None else self.pool.psi.new_zeros(len(idx), 2, 0)
        return self._hand_out(idx, self.pool.psi[idx], inputs, chosen)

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

    def _ask_synthesised(self, b: int) -> Batch:
        from ..optim import synthesize_query

        objective = self.make_objective(self.scoring_samples())
        result = synthesize_query(
            self.task,
            objective,
            pool=self.pool,
            exclude=self.ledger.excluded(self.allow_repeats),
            generator=self.streams.synth,
        )
        self._synthesis_info = {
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
        return self._hand_out(
            idx,
            result.psi.reshape(1, -1).to(self.device, torch.float32),
            result.inputs.reshape(1, 2, -1).to(self.device),
            values,
        )

    def _hand_out(self, idx: Tensor, psi: Tensor, inputs: Tensor, values: Tensor) -> Batch:
        return Batch(self.ledger.hand_out(idx, psi, inputs), idx, inputs, psi, values)
