"""Finished runs read back as learning curves, their statistics and their Markdown tables."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .config import Experiment
    from .runs import RunSpec

# ---- reading runs -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Curve:
    """One run's learning curve.

    Attributes:
        label: the line it belongs to (method, objective, options).
        seed: the run's seed.
        queries: ``[batches]`` queries answered after each batch.
        alignment: ``[batches]`` alignment after each batch.
        holdout: ``[batches]`` holdout accuracy (None where not measured).
        seconds: ``[batches]`` cumulative seconds of sampling and selection.
        task: the task's name.
        per_query: seconds per actively chosen query (the user's wait; see :func:`seconds_per_query`).
    """

    label: str
    seed: int
    queries: list[int]
    alignment: list[float | None]
    holdout: list[float | None]
    seconds: list[float]
    task: str = ""
    per_query: float = math.nan


def seconds_per_query(batches: list[dict]) -> float:
    """Seconds the user waits per actively chosen query.

    The posterior after each batch but the last plus the selection of every batch but the random
    first one, over the queries of those batches.
    """
    if len(batches) < 2:
        return math.nan
    waited = sum(b["sample_seconds"] for b in batches[:-1]) + sum(b["select_seconds"] for b in batches[1:])
    asked = batches[-1]["queries"] - batches[0]["queries"]
    return waited / asked if asked else math.nan


def default_label(config: dict) -> str:
    """A run's line label from its config: method and objective."""
    return f"{config.get('method')} ({config.get('objective')})"


def curve_from_run(data: dict, label: str | None = None) -> Curve:
    """The :class:`Curve` of a ``torchpref run --out`` JSON (``label``: default its method)."""
    config, batches = data["config"], data["batches"]
    seconds, total = [], 0.0
    for b in batches:
        total += b["sample_seconds"] + b["select_seconds"]
        seconds.append(total)
    rep = data.get("reproduce") or {}
    return Curve(
        label=label or rep.get("method") or default_label(config),
        seed=int(config.get("seed", 0)),
        queries=[b["queries"] for b in batches],
        alignment=[b["alignment"] for b in batches],
        holdout=[b.get("holdout_accuracy") for b in batches],
        seconds=seconds,
        task=rep.get("task") or config.get("task") or "",
        per_query=seconds_per_query(batches),
    )


def group_labels(runs: list[dict]) -> list[str]:
    """Line labels for runs of any origin: method + objective, with b where it tells them apart."""
    keys = [(r["config"].get("method"), r["config"].get("objective")) for r in runs]
    sizes: dict[tuple, set] = {}
    for k, r in zip(keys, runs):
        sizes.setdefault(k, set()).add(r["config"].get("batch_size"))
    tasks = {r["config"].get("task") for r in runs}
    labels = []
    for k, r in zip(keys, runs):
        # a reproduce run keeps its experiment's name for the method, as in that experiment's figures
        label = (r.get("reproduce") or {}).get("method") or default_label(r["config"])
        if len(sizes[k]) > 1:
            label += f", b = {r['config'].get('batch_size')}"
        if len(tasks) > 1:
            label = f"{r['config'].get('task')}: {label}"
        labels.append(label)
    return labels


def load_curves(out: Path, runs: list[RunSpec]) -> list[Curve]:
    """The curves of the planned ``runs`` finished under ``out``."""
    curves = []
    for run in runs:
        path = out / run.path
        if path.exists():
            curves.append(dataclasses.replace(curve_from_run(json.loads(path.read_text())), task=run.task))
    return curves


# ---- statistics -------------------------------------------------------------------------------


def mean_se(values: Iterable[float | None]) -> tuple[float, float, int]:
    """Mean, standard error of the mean (0 for one value) and count, ignoring None and NaN."""
    v = [float(x) for x in values if x is not None and not math.isnan(x)]
    if not v:
        return math.nan, math.nan, 0
    mean = sum(v) / len(v)
    if len(v) < 2:
        return mean, 0.0, 1
    sd = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1))
    return mean, sd / math.sqrt(len(v)), len(v)


def value_at(curve: Curve, n: int, y: str = "alignment") -> float | None:
    """The curve's ``y`` after ``n`` queries (None if it has no batch ending at ``n``)."""
    if n not in curve.queries:
        return None
    return getattr(curve, y)[curve.queries.index(n)]


def band(curves: list[Curve], x: str = "queries", y: str = "alignment"):
    """Mean line and standard-error band over seeds at each N the curves share.

    Returns:
        ``(xs, means, ses)``: with ``x="seconds"``, ``xs`` is the mean time to reach each N.
    """
    ns = sorted(set.intersection(*(set(c.queries) for c in curves))) if curves else []
    xs, means, ses = [], [], []
    for n in ns:
        vals = [value_at(c, n, y) for c in curves]
        m, se, count = mean_se(vals)
        if count == 0:
            continue
        xs.append(n if x == "queries" else mean_se([c.seconds[c.queries.index(n)] for c in curves])[0])
        means.append(m)
        ses.append(se)
    return xs, means, ses


def wilcoxon_p(diffs: Sequence[float]) -> float:
    """Two-sided Wilcoxon signed-rank p-value of paired differences (scipy).

    1 when every difference is 0, NaN without differences; zero differences are dropped.
    """
    from scipy.stats import wilcoxon

    d = [x for x in diffs if x is not None and not math.isnan(x)]
    if not d:
        return math.nan
    if all(x == 0 for x in d):
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(wilcoxon(d, zero_method="wilcox", alternative="two-sided").pvalue)


def paired_differences(a: list[Curve], b: list[Curve], checkpoints: Sequence[int]) -> list[float]:
    """``a - b`` alignment over the seeds both have and the ``checkpoints`` both reached."""
    by_seed = {c.seed: c for c in b}
    diffs = []
    for ca in a:
        cb = by_seed.get(ca.seed)
        if cb is None:
            continue
        for n in checkpoints:
            va, vb = value_at(ca, n), value_at(cb, n)
            if va is not None and vb is not None:
                diffs.append(va - vb)
    return diffs


def by_label(curves: list[Curve], order: Sequence[str] | None = None) -> dict[str, list[Curve]]:
    """Curves grouped by label, in ``order`` (then first seen)."""
    groups: dict[str, list[Curve]] = {label: [] for label in order or ()}
    for c in curves:
        groups.setdefault(c.label, []).append(c)
    return {k: v for k, v in groups.items() if v}


def ranked_checkpoints(
    groups: dict[str, list[Curve]], checkpoints: Sequence[int]
) -> tuple[list[int], list[str]]:
    """The checkpoints a ranking uses, and the methods it leaves out.

    Checkpoints within the first batch (up to the largest first N of any run) are left out:
    every method's first batch is a random one, so they say little about the methods. A method
    that stops before the first checkpoint after it (the non-batch method's shorter run, say)
    is left out of the ranking rather than cutting it down to the first batch.

    Returns:
        ``(used, left_out)``: the N values, and the labels of the methods not ranked.
    """
    first = max((c.queries[0] for g in groups.values() for c in g if c.queries), default=0)
    later = [n for n in checkpoints if n > first]
    reaches = {label: [n for n in later if all(n in c.queries for c in g)] for label, g in groups.items()}
    used = [n for n in later if all(n in r for r in reaches.values())]
    if used or not later:
        return used or list(checkpoints), []
    ranked = {label for label, r in reaches.items() if r}
    used = [n for n in later if all(n in reaches[label] for label in ranked)]
    return used, [label for label in groups if label not in ranked]


def ordering(groups: dict[str, list[Curve]], checkpoints: Sequence[int]) -> list[tuple[str, float]]:
    """Methods from worst to best by mean alignment over seeds at the ``checkpoints``."""
    scores = {}
    for label, curves in groups.items():
        vals = [value_at(c, n) for c in curves for n in checkpoints]
        scores[label] = mean_se(vals)[0]
    return sorted(scores.items(), key=lambda kv: (math.isnan(kv[1]), kv[1]))


# ---- tables -----------------------------------------------------------------------------------


def _f(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _p(p: float) -> str:
    if math.isnan(p):
        return "n/a"
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def alignment_table(groups: dict[str, list[Curve]], checkpoints: Sequence[int]) -> str:
    """Markdown: alignment mean ± SE at each checkpoint, seeds and seconds per query per method."""
    lines = [
        "| method | seeds | " + " | ".join(f"N = {n}" for n in checkpoints) + " | s/query |",
        "| --- | --- | " + " | ".join("---" for _ in checkpoints) + " | --- |",
    ]
    for label, curves in groups.items():
        cells = []
        for n in checkpoints:
            m, se, count = mean_se(value_at(c, n) for c in curves)
            cells.append(f"{_f(m)} ± {_f(se)}" if count else "-")
        spq = mean_se(c.per_query for c in curves)[0]
        lines.append(f"| {label} | {len(curves)} | " + " | ".join(cells) + f" | {_f(spq, 3)} |")
    return "\n".join(lines)


def wilcoxon_table(groups: dict[str, list[Curve]], checkpoints: Sequence[int]) -> str:
    """Markdown: two-sided Wilcoxon p-values between every pair of methods (paired seeds x N).

    The cell of row A, column B also says which is ahead: ``+`` when A's mean paired difference
    is above 0.
    """
    labels = list(groups)
    lines = ["| | " + " | ".join(labels) + " |", "| --- | " + " | ".join("---" for _ in labels) + " |"]
    for a in labels:
        cells = []
        for b in labels:
            if a == b:
                cells.append("-")
                continue
            d = paired_differences(groups[a], groups[b], checkpoints)
            sign = "" if not d else ("+" if sum(d) > 0 else "−")
            cells.append(f"{_p(wilcoxon_p(d))} {sign}".strip())
        lines.append(f"| **{a}** | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def query_times_table(curves: list[Curve], exp: Experiment, labels: Sequence[str]) -> str:
    """Markdown: seconds per query for each task and method, ours beside the paper's."""
    head = " | ".join(f"{m} (ours / paper)" for m in labels)
    lines = [f"| task | {head} |", "| --- | " + " | ".join("---" for _ in labels) + " |"]
    for task in exp.tasks:
        name = task.label or task.name
        cells = []
        for m in labels:
            ours = mean_se(c.per_query for c in curves if c.task == name and c.label == m)
            paper = exp.paper.get(name, {}).get(m)
            cells.append(f"{_f(ours[0], 3)} / {_f(paper, 1) if paper is not None else '-'}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
