"""The person-model experiment: a grid of tasks x simulated users x learners x w_true draws.

Every cell compares, paired (same pool, same ``w_true``, same first batch, same user noise):

* ``default``: the learner's default, the rationality inferred with the weights (information
  gain, every sampled direction scored at the posterior median of beta), ``default_joint``: the
  same scoring each sample at its own beta, and ``default_vr``: the default with volume removal;
* ``informed``: told the user's true beta (prior ``sphere``); for the oracle the best of
  ``beta = 10, 30, 100`` (``informed_10`` ...), chosen per cell on the mean at N = 100;
* ``fixed1``: the old default, ``beta = 1`` fixed, prior ``ball``, information gain;
* ``paper``: the paper's configuration (volume removal, its likelihood, ``beta = 1``, ball);
* ``prior_<median>_<sigma>``: the default with another prior on beta (a sensitivity screen).
* ``default_metric``: the default with the prior median of beta set per direction (the
  sampler's ``beta_metric`` from :func:`torchpref.likelihood.reference_metric`, so that the prior
  expects one agreement with the oracle on every direction; a screen, run by name).

Users: the oracle, softmax users agreeing with the oracle on 95%, 85% and 70% of the pool's
pairs (their beta from :func:`torchpref.users.beta_for_agreement`, so they are alike across
tasks), and a weak user (ties, ``delta = 1``, the 85% user's beta) whose learners use the weak
likelihood (the paper's configuration has no form for ties and is left out there).

``w_true`` is drawn per seed from one of two generators, alternating: uniform on the sphere
(even seeds) and "one feature dominates" (odd seeds: a random axis plus N(0, 0.3^2) noise).

Each run writes ``<out>/runs/<task>/<user>/<learner>/seed_<s>.json`` atomically and a stopped
sweep resumes (finished files are kept); :func:`sweep` runs the grid, :func:`write_report` and
:func:`plot_report` write the table and plots. ``experiments/person_model.py`` is its command
line, and ``torchpref reproduce person-model`` runs it from its config::

    python experiments/person_model.py --out docs/results/person_model --seeds 3 --workers 2
    python experiments/person_model.py --out docs/results/person_model --report
    python experiments/person_model.py --quick --out /tmp/pm          # smoke run, seconds
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

# tasks: name -> (envs.make kwargs, pool: ("independent", K) or ("pairs_from", N), max N)
TASKS: dict[str, dict[str, Any]] = {
    "lds4": {"env": "lds", "options": {"dim": 4}, "pool": ("independent", 20_000), "queries": 200},
    "lds6": {"env": "lds", "options": {"dim": 6}, "pool": ("independent", 20_000), "queries": 200},
    "driver": {"env": "driver", "options": {}, "pool": ("independent", 20_000), "queries": 100},
    "mountain_car": {"env": "mountain_car", "options": {}, "pool": ("pairs_from", 200), "queries": 100},
    "lunar_lander": {"env": "lunar_lander", "options": {}, "pool": ("pairs_from", 200), "queries": 100},
    "tosser": {"env": "tosser", "options": {}, "pool": ("pairs_from", 200), "queries": 100},
    "arm": {"env": "arm", "options": {}, "pool": ("pairs_from", 200), "queries": 100},
}
USERS = ("oracle", "agree95", "agree85", "agree70", "weak")
LEARNERS = ("default", "default_joint", "default_vr", "informed", "fixed1", "paper")
SCREENS = ("default_metric",)  # learners run by name only (--learners default_metric)
ORACLE_BETAS = (10.0, 30.0, 100.0)
BATCH, SAMPLES = 10, 1000
CHECKPOINTS = (50, 100, 200)


def user_beta(user: str, w_true, psi) -> float | None:
    """The simulated user's rationality on this pool (None for the oracle)."""
    from torchpref.users import beta_for_agreement

    if user == "oracle":
        return None
    agreement = {"agree95": 0.95, "agree85": 0.85, "agree70": 0.70, "weak": 0.85}[user]
    return beta_for_agreement(w_true, psi, agreement)


def draw_w_true(dim: int, seed: int):
    """``w_true [d]`` for seed ``seed``: uniform on the sphere (even) or one axis dominating (odd)."""
    import numpy as np
    import torch

    rng = np.random.default_rng(1000 + seed)
    w = rng.normal(size=dim)
    if seed % 2:
        w = 0.3 * w
        w[rng.integers(dim)] += 1.0 if rng.random() < 0.5 else -1.0
    return torch.tensor(w / np.linalg.norm(w), dtype=torch.float32)


def learner_options(learner: str, user: str, beta: float | None) -> dict[str, Any]:
    """The :class:`~torchpref.spec.LearnerSpec` fields of one learner against one user.

    Against the weak user every learner models ties (``weak``, ``delta = 1``) with information
    gain, unless the learner names its own objective; the spec refuses what has no form for
    ties (volume removal, the paper's likelihood).
    """
    weak = {"weak": True, "objective": "information_gain", "delta": 1.0} if user == "weak" else {}
    if learner in ("default", "default_metric"):
        return {**weak}
    if learner.startswith("prior_"):  # prior_<median>_<sigma>: the default with another beta prior
        median, sigma = (float(v) for v in learner.split("_")[1:])
        return {**weak, "beta_prior": (median, sigma)}
    if learner == "default_joint":
        return {**weak, "beta_scoring": "joint"}
    if learner == "default_vr":
        return {**weak, "objective": "volume_removal"}
    if learner.startswith("informed"):
        fixed = float(learner.split("_")[1]) if "_" in learner else beta
        return {**weak, "beta": fixed, "prior": "sphere"}
    if learner == "fixed1":
        return {**weak, "beta": 1.0, "prior": "ball"}
    if learner == "paper":
        return {**weak, "objective": "volume_removal", "likelihood": "paper", "beta": 1.0, "prior": "ball"}
    raise ValueError(f"unknown learner {learner!r}")


def learner_spec(learner: str, user: str, beta: float | None, quick: bool = False):
    """The :class:`~torchpref.spec.LearnerSpec` of one learner against one user, checked.

    Raises:
        SpecError: the learner has no form for the user's answers.
    """
    from torchpref.spec import LearnerSpec

    size = {"batch_size": 5, "samples": 100} if quick else {"batch_size": BATCH, "samples": SAMPLES}
    return LearnerSpec(**size, **learner_options(learner, user, beta))


def applies(learner: str, user: str) -> bool:
    """Whether ``learner`` has a form for ``user``'s answers (the spec's rules decide)."""
    from torchpref.spec import SpecError

    try:
        learner_spec(learner, user, 1.0)
    except SpecError:
        return False
    return True


def metric_sampler(default):
    """The sampler of learner ``default`` with the prior median of beta set per direction.

    The same sampler class, noise model and prior of beta, plus ``beta_metric`` from the pool
    (:func:`torchpref.likelihood.reference_metric`).
    """
    from torchpref.likelihood import reference_metric
    from torchpref.posterior import make_sampler

    given = default.sampler
    return make_sampler(
        given.name,
        given.dim,
        likelihood=given.noise,
        prior=given.prior,
        beta_median=given.beta_median,
        beta_sigma=given.beta_sigma,
        beta_metric=reference_metric(default.pool.psi),
    )


def _is_prior(name: str) -> bool:
    parts = name.split("_")
    try:
        return parts[0] == "prior" and len(parts) == 3 and all(float(v) > 0 for v in parts[1:])
    except ValueError:
        return False


def cells(tasks, users, learners, seeds: int) -> list[tuple[str, str, str, int]]:
    """Every (task, user, learner, seed) the sweep runs, oracle-informed expanded and n/a dropped."""
    out = []
    for task in tasks:
        for user in users:
            for learner in learners:
                if not applies(learner, user):
                    continue  # e.g. volume removal has no form for ties
                names = [learner]
                if learner == "informed" and user == "oracle":
                    names = [f"informed_{b:g}" for b in ORACLE_BETAS]
                out += [(task, user, name, seed) for name in names for seed in range(seeds)]
    return out


_POOLS: dict[tuple, Any] = {}


def pool_for(task: str, quick: bool):
    """The task and its pool (cached per process and on disk)."""
    from torchpref import envs
    from torchpref.pool import QueryPool, cached_pool

    key = (task, quick)
    if key not in _POOLS:
        spec = TASKS[task]
        made = envs.make(spec["env"], **spec["options"])
        kind, size = spec["pool"]
        if quick:
            pool = QueryPool.sample(made, 300, seed=0)
        elif kind == "independent":
            pool = cached_pool(made, size, 0, progress=False)[0]
        else:
            pool = cached_pool(made, None, 0, pairs_from=size, progress=False)[0]
        _POOLS[key] = (made, pool)
    return _POOLS[key]


def run_one(job: tuple[str, str, str, int, str, bool]) -> str:
    """Run one (task, user, learner, seed) and write its JSON; returns the path."""
    import torch

    from torchpref import ActiveLearner, SimulatedUser
    from torchpref.learner import derive_seed

    from .runs import write_json_atomic

    task, user, learner, seed, out, quick = job
    path = Path(out) / "runs" / task / user / learner / f"seed_{seed}.json"
    if path.exists():
        return str(path)
    torch.set_num_threads(1)
    made, pool = pool_for(task, quick)
    w_true = draw_w_true(pool.dim, seed)
    beta = user_beta(user, w_true, pool.psi)
    kind = {"oracle": "oracle", "weak": "weak"}.get(user, "softmax")
    simulated = SimulatedUser(
        w_true,
        kind=kind,
        beta=1.0 if beta is None else beta,
        seed=derive_seed(seed, "user"),
        delta=1.0 if kind == "weak" else None,
    )
    queries = 20 if quick else TASKS[task]["queries"]
    options = learner_options(learner, user, beta)
    spec = learner_spec(learner, user, beta, quick)
    kwargs = dict(spec.learner_kwargs(), w_true=simulated.w_true, seed=seed)
    active = ActiveLearner(pool, **kwargs, task=made)
    if learner == "default_metric":  # the same learner, its sampler given the per-direction prior
        active = ActiveLearner(pool, **{**kwargs, "sampler": metric_sampler(active)}, task=made)
    start = time.perf_counter()
    records = active.run(simulated, queries)
    result = {
        "task": task,
        "user": user,
        "learner": learner,
        "seed": seed,
        "user_beta": beta,
        "w_true": w_true.tolist(),
        "options": options,
        "seconds": time.perf_counter() - start,
        "queries": [r.queries for r in records],
        "alignment": [r.alignment for r in records],
        "beta_mean": [r.beta_mean for r in records],
        "beta_interval": [r.beta_interval for r in records],
        "acceptance": [r.diagnostics.get("acceptance_rate") for r in records],
        "ess_beta": [r.diagnostics.get("ess_beta") for r in records],
    }
    write_json_atomic(path, result)  # a stopped sweep never leaves half a file
    return str(path)


# ---- the report --------------------------------------------------------------------------------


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
        row["seeds"] = len(learners.get("default", {}))
        for name in (*LEARNERS, *SCREENS, *priors):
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


def unknown_name(tasks, users, learners) -> str | None:
    """What is wrong with these names of tasks, users and learners (None: all known)."""
    kinds = zip((tasks, users, learners), (TASKS, USERS, LEARNERS + SCREENS), ("task", "user", "learner"))
    for values, known, what in kinds:
        unknown = [v for v in values if v not in known and not (what == "learner" and _is_prior(v))]
        if unknown:
            return f"unknown {what} {unknown[0]!r}; known: {', '.join(known)}"
    return None


def sweep(tasks, users, learners, seeds: int, out, *, quick: bool = False, workers: int = 1) -> int:
    """Run every missing cell of the grid (finished runs are kept); returns how many it planned.

    Each run's path is printed as it finishes (``[k/n] PATH``); ``workers > 1`` runs them in
    worker processes (:func:`torchpref.workers.run_processes`).
    """
    jobs = [(*cell, str(out), quick) for cell in cells(tasks, users, learners, seeds)]
    start = time.perf_counter()
    done = 0

    def finish(_, path: str) -> None:
        nonlocal done
        done += 1
        print(f"[{done}/{len(jobs)}] {path}", flush=True)

    if workers > 1:
        from ..workers import run_processes

        run_processes(run_one, [(job,) for job in jobs], workers, finish)
    else:
        for k, job in enumerate(jobs):
            finish(k, run_one(job))
    print(f"{len(jobs)} runs in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return len(jobs)
