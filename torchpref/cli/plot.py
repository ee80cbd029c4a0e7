"""``torchpref plot``: learning curves of any runs' JSON, one line per method with SE bands."""

from __future__ import annotations

import json
from pathlib import Path

from .common import UsageError

NAME = "plot"


def add_parser(sub) -> None:
    """Add ``plot`` and its options to the ``subparsers`` object ``sub``."""
    p = sub.add_parser(
        NAME,
        help="plot runs' learning curves (PNG and SVG)",
        description="One line per method (the run config's method and objective, with b where it "
        "differs) with its mean and standard-error band over seeds.",
    )
    p.add_argument(
        "runs", nargs="+", metavar="RUN_JSON", help="torchpref run --out files (or folders of them)"
    )
    p.add_argument("--out", required=True, help="the PNG to write (the SVG gets the same stem)")
    p.add_argument("--x", default="queries", choices=("queries", "seconds"), help="x axis")
    p.add_argument("--y", default="alignment", choices=("alignment", "holdout"), help="y axis")
    p.add_argument("--title", default=None, help="the plot's title")
    p.set_defaults(func=execute)


def _files(paths: list[str]) -> list[Path]:
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(p.rglob("*.json"))
        elif p.exists():
            files.append(p)
        else:
            raise UsageError(f"{p}: no such run JSON")
    if not files:
        raise UsageError("no run JSON files found in " + ", ".join(paths))
    return files


def execute(args) -> int:
    """Read the runs, plot them and print the files written."""
    from torchpref.reproduce import curve_from_run, group_labels, plot_curves

    runs = []
    for path in _files(args.runs):
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise UsageError(f"{path}: not JSON ({err.msg} at line {err.lineno})") from None
        except UnicodeDecodeError:
            raise UsageError(f"{path}: not JSON (not UTF-8 text)") from None
        if not isinstance(data, dict) or "config" not in data or "batches" not in data:
            raise UsageError(f"{path}: not a torchpref run --out file (no config and batches)")
        _check_batches(path, data["batches"], args.y)
        runs.append(data)
    curves = [curve_from_run(r, label) for r, label in zip(runs, group_labels(runs))]
    if args.y == "holdout" and all(h is None for c in curves for h in c.holdout):
        raise UsageError("--y holdout: these runs measured no holdout accuracy (run with --holdout N)")
    written = plot_curves(curves, args.out, x=args.x, y=args.y, title=args.title)
    print("wrote " + " and ".join(map(str, written)))
    return 0


def _check_batches(path: Path, batches, y: str) -> None:
    """Refuse a run with nothing to draw, or with values that are not finite numbers."""
    import math

    if not isinstance(batches, list) or not batches:
        raise UsageError(f"{path}: the run has no batches to plot")
    key = "alignment" if y == "alignment" else "holdout_accuracy"
    for i, batch in enumerate(batches):
        if not isinstance(batch, dict):
            raise UsageError(f"{path}: batch {i} is not a JSON object")
        for name in ("queries", key):
            value = batch.get(name)
            if value is None and name == key:
                continue  # not measured in this batch (a run without w_true or holdout)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise UsageError(f"{path}: batch {i}'s {name} is {value!r}, not a number")
            if not math.isfinite(value):
                raise UsageError(f"{path}: batch {i}'s {name} is {value}; only finite values can be plotted")
    if y == "alignment" and all(b.get(key) is None for b in batches):
        raise UsageError(f"{path}: the run measured no alignment (it had no w_true)")
