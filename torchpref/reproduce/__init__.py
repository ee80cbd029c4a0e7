"""Reproduce the paper's results in one command: configs, paired runs, tables, plots, tests.

An experiment is a TOML file in ``torchpref/reproduce/configs/`` (``lds``, ``tasks``, ``batch_size``,
``query_times``, ``same_work``), read into the dataclasses below and validated with one-line
errors. A curves experiment is a grid of ``torchpref run`` invocations (task x method x seed);
each finished run is written atomically as ``<out>/<name>/[<task>/]<method>/seed_<s>.json`` in
the ``torchpref run --out`` format (``config``, ``w_true``, ``batches``, ...) plus a
``reproduce`` entry holding the exact ``torchpref run`` command line that reruns it alone, and
is skipped when the sweep runs again.

Pairing: under seed s every method runs with ``--seed s`` on the same cached pool (the
config's pool seed), so it sees the same ``w_true`` (drawn from the seed), the same random first
batch (for the same b) and the same stream of user noise (``derive_seed(s, "user")``).

    torchpref reproduce lds --workers 2
    torchpref reproduce tasks --quick --out /tmp/results
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from .config import (
    CONFIG_DIR,
    EXPERIMENTS,
    KINDS,
    NONBATCH,
    SCRIPTED,
    ConfigError,
    Experiment,
    MethodSpec,
    TaskSpec,
    config_path,
    load_config,
    merge_quick,
    method_for,
    parse_config,
)
from .curves import (
    Curve,
    alignment_table,
    band,
    by_label,
    curve_from_run,
    default_label,
    group_labels,
    load_curves,
    mean_se,
    ordering,
    paired_differences,
    query_times_table,
    ranked_checkpoints,
    seconds_per_query,
    value_at,
    wilcoxon_p,
    wilcoxon_table,
)
from .plots import AXIS_LABELS, LINESTYLES, METHOD_COLOURS, OKABE_ITO, method_style, plot_curves, plot_title
from .report import report
from .runs import (
    RunSpec,
    execute_run,
    pending_runs,
    plan_runs,
    prebuild_pools,
    run_flags,
    sweep,
    write_json_atomic,
)

__all__ = [
    "AXIS_LABELS", "CONFIG_DIR", "EXPERIMENTS", "KINDS", "LINESTYLES", "METHOD_COLOURS", "NONBATCH",
    "OKABE_ITO", "SCRIPTED", "ConfigError", "Curve", "Experiment", "MethodSpec", "RunSpec",
    "TaskSpec", "alignment_table", "band", "by_label", "config_path", "curve_from_run", "default_label",
    "execute_run", "group_labels", "load_config", "load_curves", "mean_se", "merge_quick", "method_for",
    "method_style", "ordering", "paired_differences", "parse_config", "pending_runs", "plan_runs",
    "plot_curves", "plot_title", "prebuild_pools", "query_times_table", "ranked_checkpoints", "report",
    "reproduce", "run_flags", "run_person_model", "run_same_work", "seconds_per_query", "sweep",
    "value_at", "wilcoxon_p", "wilcoxon_table", "write_json_atomic",
]  # fmt: skip


def run_person_model(
    exp: Experiment, out: str | os.PathLike, *, seeds: int | None, workers: int, report_only: bool
) -> dict[str, Any]:
    """The person-model grid and report (:mod:`.person_model`) with the config's tasks, users and learners."""
    from . import person_model as pm
    from . import person_model_report as report

    cfg = dict(exp.person_model)
    unknown = sorted(set(cfg) - {"tasks", "users", "learners", "checkpoints", "quick"})
    if unknown:
        raise ConfigError(
            f"person_model: unknown setting '{unknown[0]}'; known: checkpoints, learners, quick, tasks, users"
        )
    folder = Path(out) / exp.name
    names = {}
    for key, known in (("tasks", pm.TASKS), ("users", pm.USERS), ("learners", pm.LEARNERS)):
        values = cfg.get(key, list(known))
        bad = [v for v in values if v not in known]
        if bad:
            raise ConfigError(f"person_model: unknown {key[:-1]} '{bad[0]}'; known: {', '.join(known)}")
        names[key] = list(values)
    quick = bool(cfg.get("quick"))

    def finished() -> int:
        return len(list((folder / "runs").glob("*/*/*/seed_*.json")))

    before = finished()
    if not report_only:
        count = seeds if seeds is not None else exp.seeds
        grid = (names["tasks"], names["users"], names["learners"])
        pm.sweep(*grid, count, folder, quick=quick, workers=workers)
    default = (10, 20) if quick else pm.CHECKPOINTS
    checkpoints = tuple(int(n) for n in cfg["checkpoints"]) if "checkpoints" in cfg else default
    print(report.write_report(folder, checkpoints))
    if not quick:
        for path in report.plot_report(folder):
            print(f"wrote {path}", file=sys.stderr)
    return {"ran": finished() - before, "existing": before, "failed": [], "report": folder / "table.md"}


def run_same_work(
    exp: Experiment, out: str | os.PathLike, *, seeds: int | None, workers: int, progress: bool, command: str
) -> dict[str, Any]:
    """The same-work sweep and report (:mod:`.same_work`) with the config's settings and variants."""
    from . import same_work as sw
    from .same_work_report import load_runs, write_report

    cfg = dict(exp.same_work)
    names = cfg.get("settings", list(sw.SETTINGS))
    patch = cfg.get("setting_overrides", {})
    unknown = [s for s in names if s not in sw.SETTINGS]
    if unknown:
        raise ConfigError(f"same_work: unknown setting '{unknown[0]}'; known: {', '.join(sw.SETTINGS)}")
    settings = {s: {**sw.SETTINGS[s], **patch} for s in names}
    variants = cfg.get("variants", list(sw.VARIANTS))
    bad = [v for v in variants if v not in sw.VARIANTS]
    if bad:
        raise ConfigError(f"same_work: unknown variant '{bad[0]}'; known: {', '.join(sw.VARIANTS)}")
    folder = Path(out) / exp.name
    runs_dir = folder / "runs"
    result = sw.sweep(
        settings,
        {v: sw.VARIANTS[v] for v in variants},
        list(range(seeds if seeds is not None else exp.seeds)),
        runs_dir,
        workers=workers,
        progress=progress,
        command=command,
    )
    baseline = cfg.get("baseline", "se")
    write_report(runs_dir, folder, baseline=baseline, command=command)
    # the same curves as SVG + PNG through the shared plotting function
    for sname, per in load_runs(runs_dir).items():
        curves = [
            Curve(
                v,
                int(seed),
                r["queries"],
                r["alignment"],
                [None] * len(r["queries"]),
                [0.0] * len(r["queries"]),
            )
            for v, by_seed in per.items()
            for seed, r in by_seed.items()
        ]
        plot_curves(
            curves, folder / f"alignment_vs_queries_{sname}.png", title=f"same work: {sname}", order=variants
        )
    return result


def reproduce(
    name: str,
    *,
    quick: bool = False,
    seeds: int | None = None,
    out: str | os.PathLike = "results",
    workers: int = 1,
    backend: str = "process",
    address: str | None = None,
    progress: bool = True,
    command: str | None = None,
    report_only: bool = False,
) -> dict[str, Any]:
    """Run experiment ``name`` (missing runs only), then write its tables and plots.

    ``report_only`` runs nothing: the report covers the runs already finished.

    Returns:
        ``{"ran", "existing", "failed", "report"}``.
    """
    exp = load_config(name, quick=quick)
    command = command or f"torchpref reproduce {name}" + (" --quick" if quick else "")
    if exp.kind == "person_model":
        return run_person_model(exp, out, seeds=seeds, workers=workers, report_only=report_only)
    if exp.kind == "same_work":
        if report_only:
            from .same_work_report import write_report

            folder = Path(out) / exp.name
            baseline = exp.same_work.get("baseline", "se")
            md = write_report(folder / "runs", folder, baseline=baseline, command=command)
            return {"ran": 0, "existing": 0, "failed": [], "report": md}
        if backend != "process":
            print("note: same-work runs through its own process pool, not Ray", file=sys.stderr)
        result = run_same_work(exp, out, seeds=seeds, workers=workers, progress=progress, command=command)
        result["report"] = Path(out) / exp.name / "same_work.md"
        return result
    runs = plan_runs(exp, seeds)
    todo, existing = pending_runs(runs, Path(out))
    if report_only:
        return {"ran": 0, "existing": existing, "failed": [], "report": report(exp, runs, out, command)}
    if todo and not address:
        prebuild_pools(exp, workers=workers, progress=progress)
    result = sweep(runs, out, workers=workers, backend=backend, address=address, progress=progress)
    result["report"] = report(exp, runs, out, command)
    return result
