"""``torchpref run``'s output: the table, the run JSON and the partial run of an interrupt.

The run JSON goes to ``--out``, else to the first fallback place that works (it is never lost);
Ctrl-C writes the batches done so far the same way.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from . import preflight


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` (creating its folder): the one place a run's JSON is written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def save_result(out: str, text: str) -> Path | None:
    """Write the run to ``out``; if that fails, to the first fallback place that works.

    Returns:
        None when ``out`` was written, else the fallback path (the run is printed on stdout if
        even the fallbacks fail, so it is never lost).
    """
    try:
        write_text(out, text)
        return None
    except OSError as err:
        reason = err.strerror or str(err) or type(err).__name__
    for place in preflight.fallback_path():
        try:
            write_text(place, text)
        except OSError:
            continue
        print(f"error: could not write --out {out} ({reason}); the run is saved in {place}", file=sys.stderr)
        return place
    print(
        f"error: could not write --out {out} ({reason}) nor a fallback file; the run follows", file=sys.stderr
    )
    print(text)
    return Path("-")


def collector():
    """A callback that keeps every batch record, for the partial run of an interrupted ``run``."""
    from torchpref.callbacks import Callback

    class Collect(Callback):
        def __init__(self):
            self.records = []

        def on_batch(self, record) -> None:
            self.records.append(record)

    return Collect()


def write_interrupted(args, records, seconds: float) -> None:
    """Write the batches done before Ctrl-C as a run JSON (``--out``, else a fallback file)."""
    config = {k: v for k, v in vars(args).items() if k not in ("command", "func")}
    result = {"config": config, "interrupted": True, "run_seconds": seconds,
              "batches": [r.to_json() for r in records]}  # fmt: skip
    done = f"{records[-1].queries} queries" if records else "no batch"
    resume = f"; continue it with --resume {args.save}" if args.save and records else ""
    text = json.dumps(result, indent=1)
    if args.out:
        place = save_result(args.out, text)
        where = args.out if place is None else place
    else:
        where = next((f for f in preflight.fallback_path() if _try_write(f, text)), None)
    if where is None:
        print(f"interrupted after {done}; the partial run could not be written", file=sys.stderr)
    else:
        print(f"interrupted after {done}; the partial run is in {where}{resume}", file=sys.stderr)


def _try_write(path: Path, text: str) -> bool:
    try:
        write_text(path, text)
    except OSError:
        return False
    return True


def summary_table(records) -> str:
    """One line per batch: queries, alignment, holdout accuracy, timings (and inferred beta)."""
    inferred = any(r.beta_mean is not None for r in records)
    rows = ["queries  alignment  holdout  sample_s  select_s" + "  beta (90% interval)" * inferred]
    for r in records:
        align = f"{r.alignment:9.3f}" if r.alignment is not None else "        -"
        hold = f"{r.holdout_accuracy:7.3f}" if r.holdout_accuracy is not None else "      -"
        row = f"{r.queries:7d}  {align}  {hold}  {r.sample_seconds:8.3f}  {r.select_seconds:8.3f}"
        if inferred and r.beta_mean is not None:
            low, high = r.beta_interval
            row += f"  {r.beta_mean:.3g} ({low:.3g} to {high:.3g})"
        rows.append(row)
    return "\n".join(rows)
