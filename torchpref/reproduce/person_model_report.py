"""The person-model experiment's report: the table of every cell, the paired checks and the plots.

The runs are those :func:`torchpref.reproduce.person_model.sweep` writes under ``<out>/runs``;
:func:`write_report` writes ``table.md`` and ``summary.json`` beside them, :func:`plot_report`
one figure per task and the calibration figure.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .person_model import CHECKPOINTS, LEARNERS, SCREENS, USERS


def _screen_order(name: str) -> tuple[str, float]:
    kind, value = name.split("_")[:2]
    return kind, float(value)


def load_runs(out: Path) -> list[dict[str, Any]]:
    """Every finished run under ``out/runs``."""
    return [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/*/*/seed_*.json"))]


def at(run: dict[str, Any], n: int, key: str = "alignment"):
    """``run[key]`` after ``n`` queries (None where the run is shorter)."""
    return dict(zip(run["queries"], run[key])).get(n)


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and standard error (0 for a single value): ``torchpref.reproduce.mean_se`` without the count."""
    from .curves import mean_se as mean_se_count

    return mean_se_count(values)[:2]


def summarise(runs: list[dict[str, Any]], checkpoints=CHECKPOINTS) -> dict[str, Any]:
    """Per cell (task, user): each learner's alignment at the checkpoints, and paired checks.

    The paired differences are taken at the first two checkpoints (``early``, ``late``: 50 and
    100); the oracle's informed beta is chosen, and the true beta's coverage counted, at ``late``.
    """
    early, late = checkpoints[0], checkpoints[1]
    by_cell: dict[tuple[str, str], dict[str, dict[int, dict]]] = {}
    for run in runs:
        by_cell.setdefault((run["task"], run["user"]), {}).setdefault(run["learner"], {})[run["seed"]] = run
    table = []
    for (task, user), learners in sorted(by_cell.items()):
        informed = [name for name in learners if name.startswith("informed_")]
        best_beta = None
        if informed:  # the oracle: the best fixed beta
            best = max(informed, key=lambda name: mean_se([at(r, late) for r in learners[name].values()])[0])
            learners = {**learners, "informed": learners[best]}
            best_beta = best.split("_")[1]
        row: dict[str, Any] = {"task": task, "user": user, "informed_beta": best_beta}
        priors = sorted(name for name in learners if name.startswith("prior_"))
        row["priors"] = priors
        knowledge = (name for name in learners if name.startswith(("told_", "centred_")))
        row["knowledge"] = sorted(knowledge, key=_screen_order)
        for name in row["knowledge"]:
            seeds = sorted(set(learners[name]) & set(learners.get("informed", {})))
            diffs = [at(learners[name][s], late) - at(learners["informed"][s], late) for s in seeds]
            if diffs:
                row[f"{name}-informed@late"] = mean_se(diffs)
        row["seeds"] = len(learners.get("default", {}))
        for name in (*LEARNERS, *SCREENS, *priors, *row["knowledge"]):
            for n in checkpoints:
                values = [at(r, n) for r in learners.get(name, {}).values() if at(r, n) is not None]
                if values:
                    row[f"{name}@{n}"] = mean_se(values)
        for name in ("informed", "fixed1", "paper", "default_vr", "default_joint"):
            seeds = sorted(set(learners.get("default", {})) & set(learners.get(name, {})))
            for n, label in ((early, "early"), (late, "late")):
                pairs = [(at(learners["default"][s], n), at(learners[name][s], n)) for s in seeds]
                diffs = [a - b for a, b in pairs if a is not None and b is not None]
                if diffs:
                    row[f"default-{name}@{label}"] = mean_se(diffs)
        for name in ("default", "informed", "paper"):  # the direction-aware prior against them
            seeds = sorted(set(learners.get("default_metric", {})) & set(learners.get(name, {})))
            diffs = [at(learners["default_metric"][s], late) - at(learners[name][s], late) for s in seeds]
            if len(diffs) > 1:
                row[f"default_metric-{name}@late"] = mean_se(diffs)
        if user != "oracle" and "default_metric" in learners:
            found = [
                (at(r, late, "beta_interval"), r["user_beta"]) for r in learners["default_metric"].values()
            ]
            row["coverage_metric"] = (sum(low <= b <= high for (low, high), b in found), len(found))
        if user != "oracle" and "default" in learners:
            found = [(at(r, late, "beta_interval"), r["user_beta"]) for r in learners["default"].values()]
            covered = [low <= beta <= high for (low, high), beta in (f for f in found if f[0] is not None)]
            row["coverage"] = (sum(covered), len(covered))
        table.append(row)
    return {"checkpoints": list(checkpoints), "cells": table}


def fmt(pair) -> str:
    """A (mean, standard error) pair as ``m ± se`` (``-`` for None)."""
    return "-" if pair is None else f"{pair[0]:.3f} ± {pair[1]:.3f}"


def write_report(out: Path, checkpoints=CHECKPOINTS) -> str:
    """The markdown table of every cell (mean ± s.e. over seeds), and ``summary.json``."""
    summary = summarise(load_runs(out), checkpoints)
    e, n = checkpoints[0], checkpoints[1]
    head = [
        "task", "user", f"default @{e}", f"default @{n}", f"informed @{n}", f"fixed β=1 @{n}",
        f"paper @{n}", f"default − informed @{n}", f"default − fixed β=1 @{e} / @{n}",
        f"default − paper @{e} / @{n}", f"default − default_vr @{n}", f"default − default_joint @{e} / @{n}",
        f"β 90% covers true @{n}", "seeds",
    ]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in summary["cells"]:
        cov = row.get("coverage")
        beta = f" (β={row['informed_beta']})" if row["informed_beta"] else ""
        cols = [
            row["task"],
            row["user"],
            fmt(row.get(f"default@{e}")),
            fmt(row.get(f"default@{n}")),
            fmt(row.get(f"informed@{n}")) + beta,
            fmt(row.get(f"fixed1@{n}")),
            fmt(row.get(f"paper@{n}")),
            fmt(row.get("default-informed@late")),
            f"{fmt(row.get('default-fixed1@early'))} / {fmt(row.get('default-fixed1@late'))}",
            f"{fmt(row.get('default-paper@early'))} / {fmt(row.get('default-paper@late'))}",
            fmt(row.get("default-default_vr@late")),
            f"{fmt(row.get('default-default_joint@early'))} / {fmt(row.get('default-default_joint@late'))}",
            "-" if not cov else f"{cov[0]}/{cov[1]}",
            str(row.get("seeds", "-")),
        ]
        lines.append("| " + " | ".join(cols) + " |")
    screened = [row for row in summary["cells"] if row["priors"]]
    if screened:  # the prior sensitivity screen: the default's prior against others, same runs
        names = sorted({p for row in screened for p in row["priors"]})
        from torchpref.learner import DEFAULT_BETA_PRIOR

        head = ["task", "user", f"default {DEFAULT_BETA_PRIOR} @{e} / @{n}"]
        head += [f"{p.split('_', 1)[1].replace('_', ', ')} @{e} / @{n}" for p in names]
        lines += ["", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
        for row in screened:
            cols = [row["task"], row["user"]]
            for name in ("default", *names):
                cols.append(f"{fmt(row.get(f'{name}@{e}'))} / {fmt(row.get(f'{name}@{n}'))}")
            lines.append("| " + " | ".join(cols) + " |")
    metric = [row for row in summary["cells"] if row.get(f"default_metric@{n}")]
    if metric:  # the prior median of beta per direction (beta_metric), against the default
        head = [
            "task", "user", f"β per direction @{e} / @{n}", f"− default @{n}", f"− informed @{n}",
            f"− paper @{n}", f"β 90% covers true @{n}",
        ]  # fmt: skip
        lines += ["", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
        for row in metric:
            cov = row.get("coverage_metric")
            cols = [row["task"], row["user"]]
            cols.append(f"{fmt(row.get(f'default_metric@{e}'))} / {fmt(row.get(f'default_metric@{n}'))}")
            cols += [fmt(row.get(f"default_metric-{name}@late")) for name in ("default", "informed", "paper")]
            cols.append("-" if not cov else f"{cov[0]}/{cov[1]}")
            lines.append("| " + " | ".join(cols) + " |")
    known = [row for row in summary["cells"] if row["knowledge"]]
    if known:  # what knowing beta (told it scaled, or a prior centred on it) is worth at N = late
        names = sorted({k for row in known for k in row["knowledge"]}, key=_screen_order)
        head = ["task", "user", f"informed @{n}", "default − informed"]
        head += [f"{k.replace('_', ' ')} − informed" for k in names]
        lines += ["", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
        for row in known:
            cols = [row["task"], row["user"], fmt(row.get(f"informed@{n}"))]
            cols.append(fmt(row.get("default-informed@late")))
            cols += [fmt(row.get(f"{k}-informed@late")) for k in names]
            lines.append("| " + " | ".join(cols) + " |")
    text = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(text)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return text


LABELS = {
    "default": "default (β inferred, information gain)",
    "default_joint": "β inferred, each sample scored at its own β",
    "default_vr": "β inferred, volume removal",
    "informed": "told the true β",
    "fixed1": "old default (β = 1 fixed)",
    "paper": "the paper's configuration",
    "default_metric": "β inferred, prior median per direction",
}


def plot_report(out: Path) -> list[Path]:
    """The report's figures: one per task, and the calibration figure.

    Each task's figure has a panel per user (alignment against N, mean ± s.e. over seeds); the
    calibration figure plots the inferred β against the user's true β at the second checkpoint.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    runs = load_runs(out)
    written = []
    for task in sorted({r["task"] for r in runs}):
        users = [u for u in USERS if any(r["task"] == task and r["user"] == u for r in runs)]
        fig, axes = plt.subplots(1, len(users), figsize=(3.2 * len(users), 3.0), squeeze=False, sharey=True)
        for ax, user in zip(axes[0], users):
            cell = [r for r in runs if r["task"] == task and r["user"] == user]
            informed = [r for r in cell if r["learner"].startswith("informed_")]
            if informed:  # the oracle: the best fixed beta at the last N, as in the table
                best = max(
                    {r["learner"] for r in informed},
                    key=lambda n: mean_se([r["alignment"][-1] for r in informed if r["learner"] == n])[0],
                )
                cell = [r for r in cell if not r["learner"].startswith("informed_")]
                cell += [{**r, "learner": "informed"} for r in informed if r["learner"] == best]
            for k, name in enumerate(LABELS):
                mine = [r for r in cell if r["learner"] == name]
                if not mine:
                    continue
                qs = mine[0]["queries"]
                stats = [mean_se([r["alignment"][i] for r in mine]) for i in range(len(qs))]
                mean = [m for m, _ in stats]
                se = [e for _, e in stats]
                ax.plot(qs, mean, color=f"C{k}", label=LABELS[name], lw=1.4)
                ax.fill_between(qs, [m - e for m, e in zip(mean, se)], [m + e for m, e in zip(mean, se)],
                                color=f"C{k}", alpha=0.2, lw=0)  # fmt: skip
            ax.set_title(f"{task}, user {user}", fontsize=9)
            ax.set_xlabel("queries answered (N)")
            ax.xaxis.set_major_locator(MaxNLocator(nbins=5, integer=True))
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("alignment (mean ± s.e. over seeds)")
        handles, labels = axes[0][0].get_legend_handles_labels()
        if labels:
            fig.legend(
                handles, labels, loc="upper center", ncol=len(labels), fontsize=8, bbox_to_anchor=(0.5, -0.02)
            )
        path = out / f"alignment_{task}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    softmax = [r for r in runs if r["learner"] == "default" and r["user_beta"] is not None]
    if softmax:
        fig, ax = plt.subplots(figsize=(4.6, 4.0))
        for k, task in enumerate(sorted({r["task"] for r in softmax})):
            mine = [r for r in softmax if r["task"] == task]
            late = [min(100, r["queries"][-1]) for r in mine]
            means = [at(r, n, "beta_mean") for r, n in zip(mine, late)]
            low = [m - at(r, n, "beta_interval")[0] for m, r, n in zip(means, mine, late)]
            high = [at(r, n, "beta_interval")[1] - m for m, r, n in zip(means, mine, late)]
            ax.errorbar([r["user_beta"] for r in mine], means, yerr=[low, high], fmt="o", ms=3, capsize=2,
                        color=f"C{k}", label=task)  # fmt: skip
        lims = [min(r["user_beta"] for r in softmax) / 2, max(r["user_beta"] for r in softmax) * 2]
        ax.plot(lims, lims, color="grey", ls="--", lw=0.8, label="inferred = true")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("the simulated user's true β")
        ax.set_ylabel("inferred β at N = 100 (mean, 90% interval)")
        ax.set_title("Calibration of the inferred rationality", fontsize=10)
        ax.legend(fontsize=7)
        path = out / "calibration.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    return written
