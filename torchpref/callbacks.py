"""Monitoring as callbacks: TensorBoard and a progress bar. Never imported by the core math."""

from __future__ import annotations

import time
from pathlib import Path

import torch

from .learner import BatchRecord


class TensorBoardCallback:
    """Writes each batch record to TensorBoard event files in ``logdir``.

    Scalars: ``alignment/by_queries`` (step = queries answered), ``alignment/by_milliseconds``
    (step = milliseconds of wall time since the start), ``holdout/accuracy``,
    ``time/sample_seconds``, ``time/select_seconds``, ``w_hat/<feature>``, ``diagnostics/<name>``,
    ``objective/mean`` and ``objective/max`` of the chosen batch; histogram ``objective/batch``.
    """

    def __init__(self, logdir: str | Path, feature_names: list[str] | None = None):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # pragma: no cover - tensorboard is a core dependency
            raise ImportError("TensorBoard logging needs tensorboard; pip install tensorboard") from None
        self.writer = SummaryWriter(log_dir=str(logdir))
        self.feature_names = feature_names
        self.start = time.time()

    def on_start(self, learner) -> None:
        self.start = time.time()

    def on_batch(self, record: BatchRecord) -> None:
        step, w = record.queries, self.writer
        now = time.time()
        if record.alignment is not None:
            w.add_scalar("alignment/by_queries", record.alignment, step, walltime=now)
            w.add_scalar(
                "alignment/by_milliseconds", record.alignment, int(1000 * (now - self.start)), walltime=now
            )
        if record.holdout_accuracy is not None:
            w.add_scalar("holdout/accuracy", record.holdout_accuracy, step, walltime=now)
        w.add_scalar("time/sample_seconds", record.sample_seconds, step, walltime=now)
        w.add_scalar("time/select_seconds", record.select_seconds, step, walltime=now)
        names = self.feature_names or [f"w{i}" for i in range(len(record.w_hat))]
        for name, value in zip(names, record.w_hat):
            w.add_scalar(f"w_hat/{name}", value, step, walltime=now)
        for name, value in record.diagnostics.items():
            w.add_scalar(f"diagnostics/{name}", value, step, walltime=now)
        values = torch.tensor(record.objective, dtype=torch.float32)
        values = values[values.isfinite()]
        if values.numel():
            w.add_scalar("objective/mean", float(values.mean()), step, walltime=now)
            w.add_scalar("objective/max", float(values.max()), step, walltime=now)
            w.add_histogram("objective/batch", values, step, walltime=now)
        w.flush()

    def on_end(self, records) -> None:
        self.writer.close()


class ProgressCallback:
    """A tqdm progress bar over queries, showing the latest alignment."""

    def __init__(self, total: int, desc: str = "queries", disable: bool | None = None):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="q", disable=disable, leave=False)

    def on_batch(self, record: BatchRecord) -> None:
        self.bar.update(record.queries - self.bar.n)
        if record.alignment is not None:
            self.bar.set_postfix(alignment=f"{record.alignment:.3f}")

    def on_end(self, records) -> None:
        self.bar.close()
