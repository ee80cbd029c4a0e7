"""The README, tables and plots of a curves or query-times experiment."""

from __future__ import annotations

import os
from pathlib import Path

from .config import Experiment
from .curves import (
    alignment_table,
    by_label,
    load_curves,
    ordering,
    query_times_table,
    ranked_checkpoints,
    wilcoxon_table,
)
from .plots import plot_curves, plot_title
from .runs import RunSpec

# ---- reports ----------------------------------------------------------------------------------


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def report(exp: Experiment, runs: list[RunSpec], out: str | os.PathLike, command: str) -> Path:
    """Tables (``README.md``) and plots of a curves or query-times experiment under ``out/name``."""
    out = Path(out)
    folder = out / exp.name
    folder.mkdir(parents=True, exist_ok=True)
    curves = load_curves(out, runs)
    order = [m.label for m in exp.methods]
    checkpoints = list(exp.checkpoints) or sorted({n for c in curves for n in c.queries})
    lines = [f"# {exp.title or exp.name}", "", "Made with:", "", "```", command, "```", ""]
    layout = "<task>/<method>" if len(exp.tasks) > 1 else "<method>"
    lines += [
        f"Each run is `{layout}/seed_<s>.json` (the `torchpref run --out` format; its",
        "`reproduce.command` reruns it alone). Under one seed every method sees the same pool,",
        "`w_true`, first batch and user noise. Alignment is mean ± standard error over seeds;",
        "s/query is the sampling and selection time per actively chosen query; `-`: no batch of",
        "that method ends at that N (b does not divide it, or the method stops earlier).",
        "",
    ]
    for task in exp.tasks:
        name = task.label or task.name
        tcurves = [c for c in curves if c.task == name]
        if not tcurves:
            continue
        groups = by_label(tcurves, order)
        prefix = f"{name}_" if len(exp.tasks) > 1 else ""
        lines += [f"## {name}", ""] if len(exp.tasks) > 1 else []
        lines += [alignment_table(groups, checkpoints), ""]
        for x in exp.x:
            stem = folder / f"{prefix}alignment_vs_{x}"
            plot_curves(tcurves, stem.with_suffix(".png"), x=x, title=plot_title(task, x), order=order)
            lines += [f"![{name}: alignment against {x}]({stem.name}.png)", ""]
        if exp.wilcoxon:
            used, left_out = ranked_checkpoints(groups, checkpoints)
            worst_to_best = ordering({k: v for k, v in groups.items() if k not in left_out}, used)
            table = wilcoxon_table(groups, checkpoints)
            _write_text(folder / f"{prefix}wilcoxon.md", table + "\n")
            lines += [
                "Methods from worst to best (mean alignment over seeds and N = "
                f"{', '.join(map(str, used))}, after the first batch): "
                + " < ".join(f"{label} ({score:.4f})" for label, score in worst_to_best)
                + "."
                + (
                    f" Not ranked (their runs stop before N = {used[0]}): {', '.join(left_out)}."
                    if left_out and used
                    else ""
                ),
                "",
                "Two-sided Wilcoxon signed-rank p-values over the paired (seed, N) differences of",
                "row minus column (+: the row is ahead on average):",
                "",
                table,
                "",
            ]
    if exp.kind == "query_times":
        table = query_times_table(curves, exp, order)
        _write_text(folder / "query_times.md", table + "\n")
        lines += [
            "## Seconds per query (Table 1)",
            "",
            "Ours: the mean over seeds of the sampling and selection time per actively chosen query",
            "(on this machine, one thread per run); paper: Table 1 of Biyik & Sadigh (2018), whose",
            "text does not say whether a batch method's figure is per query or per batch of b = "
            f"{exp.batch_size}",
            f"(ours per batch: {exp.batch_size} times ours per query).",
            "",
            table,
            "",
        ]
    md = folder / "README.md"
    _write_text(md, "\n".join(lines))
    return md
