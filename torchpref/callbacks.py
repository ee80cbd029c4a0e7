"""Monitoring as callbacks: a base class, TensorBoard and a progress bar.

:class:`Callback` is the contract :meth:`torchpref.ActiveLearner.run` drives: ``on_start``
once before the first batch, ``on_batch`` after each batch's answers, ``on_end`` once after
the last. Every hook does nothing by default, so a subclass overrides only the ones it needs.
Never imported by the core math; TensorBoard and tqdm load only when their callback is built.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from .learner import ActiveLearner, BatchRecord


class Callback:
    """Hooks into :meth:`torchpref.ActiveLearner.run`; each one does nothing by default.

    The learner refuses callbacks that are not instances of this class (a ``TypeError`` naming
    ``callbacks``), so a misspelt hook cannot be skipped silently by duck typing.

    Example:
        >>> import torch
        >>> from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
        >>> class CountAnswers(Callback):
        ...     def __init__(self):
        ...         self.answered = []
        ...
        ...     def on_batch(self, record):
        ...         self.answered.append(record.queries)
        >>> task = envs.make("lds", dim=2)
        >>> pool = QueryPool.sample(task, 40, seed=0)
        >>> counter = CountAnswers()
        >>> learner = ActiveLearner(pool, batch_size=2, num_samples=50, callbacks=[counter])
        >>> _ = learner.run(SimulatedUser(torch.tensor([1.0, 0.0]), seed=0), 4)
        >>> counter.answered
        [2, 4]
    """

    def on_start(self, learner: ActiveLearner) -> None:
        """Called once before the first batch, with the learner about to run."""

    def on_batch(self, record: BatchRecord) -> None:
        """Called after each batch has been answered, with that batch's record."""

    def on_end(self, records: Sequence[BatchRecord]) -> None:
        """Called once after the last batch, with every batch's record."""


def check_callbacks(callbacks: Iterable[Callback]) -> list[Callback]:
    """The callbacks as a list, refusing anything that is not a :class:`Callback`.

    Raises:
        TypeError: ``callbacks`` is a single object or a string rather than a collection, or
            holds an object that is not a ``Callback`` instance (duck-typed objects are refused,
            so a misspelt hook cannot be skipped silently).

    >>> check_callbacks([object()])
    Traceback (most recent call last):
    ...
    TypeError: callbacks[0] is a object, not a torchpref.callbacks.Callback; ...
    """
    if isinstance(callbacks, (Callback, str, bytes)) or not isinstance(callbacks, Iterable):
        raise TypeError(
            "callbacks must be a list of torchpref.callbacks.Callback instances, "
            f"got {type(callbacks).__name__}"
        )
    callbacks = list(callbacks)
    for i, cb in enumerate(callbacks):
        if not isinstance(cb, Callback):
            raise TypeError(
                f"callbacks[{i}] is a {type(cb).__name__}, not a torchpref.callbacks.Callback; "
                "subclass Callback and override the hooks you need (on_start, on_batch, on_end)"
            )
    return callbacks


class TensorBoardCallback(Callback):
    """Writes each batch record to TensorBoard event files in ``logdir``.

    Scalars: ``alignment/by_queries`` (step = queries answered), ``alignment/by_milliseconds``
    (step = milliseconds of wall time since the start), ``holdout/accuracy``,
    ``time/sample_seconds``, ``time/select_seconds``, ``w_hat/<feature>``, ``diagnostics/<name>``,
    ``objective/mean`` and ``objective/max`` of the chosen batch; where the rationality is
    inferred, ``beta/mean`` with its 90% interval ``beta/low_5`` and ``beta/high_95``;
    histogram ``objective/batch``;
    and every entry of ``record.extra["scalars"]`` under its own name (learned features:
    ``features/train_loss``, ``features/val_accuracy``, ``features/spearman``).
    """

    def __init__(self, logdir: str | Path, feature_names: list[str] | None = None):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # pragma: no cover - tensorboard is a core dependency
            from .errors import MissingDependencyError

            raise MissingDependencyError(
                "TensorBoard logging needs tensorboard; install it with: pip install tensorboard"
            ) from None
        self.writer = SummaryWriter(log_dir=str(logdir))
        self.feature_names = feature_names
        self.start = time.time()

    def on_start(self, learner: ActiveLearner) -> None:
        """Restart the wall-time clock of ``alignment/by_milliseconds``."""
        self.start = time.time()

    def on_batch(self, record: BatchRecord) -> None:
        """Write the record's scalars and the objective histogram, then flush."""
        step, w = record.queries, self.writer
        now = time.time()
        if record.alignment is not None:
            w.add_scalar("alignment/by_queries", record.alignment, step, walltime=now)
            w.add_scalar(
                "alignment/by_milliseconds", record.alignment, int(1000 * (now - self.start)), walltime=now
            )
        if record.holdout_accuracy is not None:
            w.add_scalar("holdout/accuracy", record.holdout_accuracy, step, walltime=now)
        if record.beta_mean is not None:  # the person's inferred rationality and its 90% interval
            w.add_scalar("beta/mean", record.beta_mean, step, walltime=now)
            w.add_scalar("beta/low_5", record.beta_interval[0], step, walltime=now)
            w.add_scalar("beta/high_95", record.beta_interval[1], step, walltime=now)
        w.add_scalar("time/sample_seconds", record.sample_seconds, step, walltime=now)
        w.add_scalar("time/select_seconds", record.select_seconds, step, walltime=now)
        names = self.feature_names or [f"w{i}" for i in range(len(record.w_hat))]
        for name, value in zip(names, record.w_hat):
            w.add_scalar(f"w_hat/{name}", value, step, walltime=now)
        for name, value in record.diagnostics.items():
            w.add_scalar(f"diagnostics/{name}", value, step, walltime=now)
        for name, value in record.extra.get("scalars", {}).items():  # e.g. features/train_loss
            if value is not None and math.isfinite(value):
                w.add_scalar(name, value, step, walltime=now)
        values = torch.tensor(record.objective, dtype=torch.float32)
        values = values[values.isfinite()]
        if values.numel():
            w.add_scalar("objective/mean", float(values.mean()), step, walltime=now)
            w.add_scalar("objective/max", float(values.max()), step, walltime=now)
            w.add_histogram("objective/batch", values, step, walltime=now)
        w.flush()

    def on_end(self, records: Sequence[BatchRecord]) -> None:
        """Close the event file."""
        self.writer.close()


class ProgressCallback(Callback):
    """A tqdm progress bar over queries, showing the latest alignment."""

    def __init__(self, total: int, desc: str = "queries", disable: bool | None = None):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="q", disable=disable, leave=False)

    def on_batch(self, record: BatchRecord) -> None:
        """Advance the bar to ``record.queries`` and show the alignment."""
        self.bar.update(record.queries - self.bar.n)
        if record.alignment is not None:
            self.bar.set_postfix(alignment=f"{record.alignment:.3f}")

    def on_end(self, records: Sequence[BatchRecord]) -> None:
        """Close the bar."""
        self.bar.close()
