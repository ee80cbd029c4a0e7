"""Learned features that repair hand-crafted ones, on Driver (``experiments/neural_features.py``).

Two parts:

- :func:`training_check`: with the task's own features in place of the net, how close a
  member's training comes to the maximum-likelihood fit and the Bayesian posterior mean, on
  the same random answers.
- the experiment (:func:`run_one`, :func:`sweep`, :func:`summarise`, :func:`write_report`):
  hand-crafted (Bayesian), residual and purely learned features, each with active and random
  querying, on targets the task's features can express (T1) or cannot (T2, T3).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

# ---- true rewards the task's features cannot express ----------------------------------------------


def lane_position(states: Tensor, actions: Tensor | None, lengths: Tensor | None) -> Tensor:
    """``[N, 1]`` the robot car's mean lateral position (Driver states ``[N, T, 8]``, x first).

    A preference for one side of the road: Driver's lane feature is symmetric about the
    lanes, so no weight on it expresses this.
    """
    return states[..., 0].float().mean(1, keepdim=True)


def side_gap(states: Tensor, actions: Tensor | None, lengths: Tensor | None) -> Tensor:
    """``[N, 1]`` the mean lateral distance between the robot car and the other car.

    Keeping clear of the other car sideways whatever the distance ahead: Driver's collision
    feature is a Gaussian of both distances, and its lane feature ignores the other car.
    """
    return (states[..., 0] - states[..., 4]).float().abs().mean(1, keepdim=True)


# name -> (function of (states, actions, lengths), its spread as a multiple of the features')
EXTRA_TERMS: dict[str, tuple[Callable[..., Tensor], float]] = {
    "lane_position": (lane_position, 1.0),
    "side_gap": (side_gap, 3.0),
}
TARGETS = {"T1": (), "T2": ("lane_position",), "T3": ("side_gap",)}


class TrueFeatures:
    """The task's features plus extra terms, each scaled to the features' spread.

    ``f_true(xi) = [phi(xi), c_1 g_1(xi), ...]`` with ``c_j`` such that ``c_j g_j`` has the mean
    standard deviation of the task's features over ``reference`` trajectories, times the
    term's multiple in :data:`EXTRA_TERMS` (chosen so that the best linear reward over the
    task's features orders about 0.9 of held-out pairs: 0.89 for ``lane_position`` at 1x, 0.92
    for ``side_gap`` at 3x, over 20 directions ``w_true``).

    Args:
        task: the Driver task.
        terms: names in :data:`EXTRA_TERMS`.
        reference: ``(states [N, T, s], actions, lengths)`` of trajectories to measure spreads on.
    """

    def __init__(self, task, terms: Sequence[str], reference):
        from torchpref.features import TaskFeatures

        self.task_map = TaskFeatures(task)
        self.terms = [EXTRA_TERMS[t][0] for t in terms]
        states, actions, lengths = reference
        phi = self.task_map(states, actions, lengths).float()
        spread = float(phi.std(0).mean())
        self.scales = [
            EXTRA_TERMS[t][1] * spread / float(g(states, actions, lengths).std().clamp_min(1e-9))
            for t, g in zip(terms, self.terms)
        ]
        self.dim = phi.shape[1] + len(self.terms)

    def __call__(
        self, states: Tensor, actions: Tensor | None = None, lengths: Tensor | None = None
    ) -> Tensor:
        """``[N, d']`` float32 true features."""
        parts = [self.task_map(states, actions, lengths).float()]
        parts += [c * g(states, actions, lengths) for c, g in zip(self.scales, self.terms)]
        return torch.cat(parts, -1)


def features_of(source, fn, chunk: int | None = None) -> Tensor:
    """``[N, d']`` ``fn`` over every trajectory of a :class:`~torchpref.features.TrajectorySource`."""
    return torch.cat([fn(*batch).float() for _, batch in source.chunks("cpu", chunk)])


# ---- point 2's check: training with the task's features in place of the net -----------------------


def training_check(
    answers: Sequence[int] = (100, 300, 1000),
    seeds: int = 5,
    beta: float = 10.0,
    holdout: int = 2000,
    samples: int = 1000,
    configs: dict[str, Any] | None = None,
) -> dict[str, dict[str, list[float]]]:
    """Held-out accuracy of ``train_member`` configs, the MLE and the posterior mean on one task's features.

    A softmax user (``beta``, ``w_true`` uniform on the sphere, one per seed) answers random
    pairs of Driver trajectories; the member's net is the task's features (``TaskFeatures``),
    so only its head is fitted. Accuracy is against the noiseless true preference on
    ``holdout`` independent pairs.

    Returns:
        ``{name: {"answers": [...], "mean": [...], "se": [...]}}`` for every config in
        ``configs`` (default: ``"legacy"`` and ``"default"``), ``"mle"`` and ``"posterior_mean"``.
    """
    from torchpref import envs
    from torchpref.features import TaskFeatures
    from torchpref.features.training import Member, TrainConfig, fit_head, train_member
    from torchpref.features.trajectories import RawTrajectories, TrajectorySource
    from torchpref.likelihood import make_noise_model
    from torchpref.posterior import make_sampler
    from torchpref.users import random_w_true

    from .curves import mean_se

    task = envs.make("driver")
    configs = configs or {"legacy": TrainConfig.legacy(), "default": TrainConfig()}
    results: dict[str, list[list[float]]] = {k: [] for k in [*configs, "mle", "posterior_mean"]}
    most = max(answers)
    for seed in range(seeds):
        g = torch.Generator().manual_seed(1000 + seed)
        w_true = random_w_true(4, seed)
        inputs = task.sample_inputs(2 * most, generator=g)
        rollout = task.rollout(inputs)
        raw = RawTrajectories.from_rollout(rollout.states, rollout.lengths, rollout.actions)
        source = TrajectorySource(None, torch.zeros(0, 2, dtype=torch.long), raw=raw)
        phi = task.features(inputs).float()
        pairs = torch.arange(2 * most).reshape(most, 2)
        psi = phi[0::2] - phi[1::2]
        p = torch.sigmoid(beta * psi @ w_true)
        y = torch.where(torch.rand(most, generator=g) < p, 1, -1)
        hg = torch.Generator().manual_seed(5000 + seed)
        h_inputs = task.sample_inputs(2 * holdout, generator=hg)
        h_phi = task.features(h_inputs).float()
        h_psi = h_phi[0::2] - h_phi[1::2]
        truth = h_psi @ w_true >= 0

        def accuracy(w: Tensor, h_psi=h_psi, truth=truth) -> float:
            return float(((h_psi @ w.float() >= 0) == truth).float().mean())

        rows = {k: [] for k in results}
        for n in answers:
            for name, config in configs.items():
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(seed)
                    member = Member(TaskFeatures(task))
                stream = torch.Generator().manual_seed(seed)
                train_member(member, source, pairs[:n], y[:n], config, stream)
                rows[name].append(accuracy(member.weight))
            with torch.random.fork_rng(devices=[]):
                member = Member(TaskFeatures(task))
            fit_head(member, psi[:n], y[:n].float(), torch.ones(n), torch.full((4,), 1e-8))
            rows["mle"].append(accuracy(member.weight))
            sampler = make_sampler("adaptive_metropolis", 4, likelihood=make_noise_model("softmax", beta))
            drawn = sampler.sample(psi[:n], y[:n], samples, generator=torch.Generator().manual_seed(seed))
            rows["posterior_mean"].append(accuracy(drawn.samples.mean(0)))
        for k in results:
            results[k].append(rows[k])
    out = {}
    for k, per_seed in results.items():
        stats = [mean_se(s[i] for s in per_seed) for i in range(len(answers))]
        out[k] = {"answers": list(answers), "mean": [m for m, _, _ in stats], "se": [s for _, s, _ in stats]}
    return out


# ---- the experiment ----------------------------------------------------------------------------

FULL = {
    "trajectories": 1000, "pool_size": 20000, "holdout": 1000, "queries": 300, "batch": 10,
    "seeds": 10, "ensemble": 3, "samples": 500, "beta": 10.0,
}  # fmt: skip
QUICK = {
    "trajectories": 120, "pool_size": 600, "holdout": 100, "queries": 20, "batch": 10,
    "seeds": 1, "ensemble": 2, "samples": 50, "beta": 10.0,
}  # fmt: skip
LEARNERS = ("hand", "residual", "learned")  # hand-crafted (Bayesian), residual, purely learned
QUERIES = {"active": "successive_elimination", "random": "random"}
# ablations of the residual learner with active querying (name -> its learner spec's options)
ABLATIONS: dict[str, dict[str, Any]] = {
    "legacy_training": {"train": "legacy"},
    "no_disagreement": {"disagreement": False},
    "no_bayesian_head": {"bayesian_head": False},
}


def _pool(cfg: dict):
    from torchpref import envs
    from torchpref.pool import cached_pool

    task = envs.make("driver")
    pool = cached_pool(task, cfg["pool_size"], 0, pairs_from=cfg["trajectories"], progress=False)[0]
    return task, pool


def run_one(target: str, learner: str, query: str, seed: int, cfg: dict, variant: str | None = None) -> dict:
    """One run: after each batch, the three measures of the learned reward.

    Args:
        target: a :data:`TARGETS` name (``"T1"``: the task's features; ``"T2"``, ``"T3"``: plus
            a term they cannot express).
        learner: ``"hand"``, ``"residual"`` or ``"learned"``.
        query: ``"active"`` (successive elimination over information gain) or ``"random"``.
        seed: the seed of ``w_true`` (uniform on the sphere), the user, the held-out pairs and
            the learner.
        cfg: sizes (:data:`FULL`, :data:`QUICK`).
        variant: an :data:`ABLATIONS` name, or None.

    Returns:
        ``{"queries", "accuracy", "spearman", "best", "learned_share", "seconds", ...}``: held-out
        accuracy against the noiseless true preference, Spearman correlation with the true reward
        over the held-out trajectories, and the normalised true reward of the pool trajectory the
        learned reward ranks first (``(R(best) - mean R) / (max R - mean R)`` over the pool's
        trajectories; 1: the true best).
    """
    torch.set_num_threads(1)
    from torchpref import SimulatedUser
    from torchpref.features import HeldOut, TaskFeatures, spearman
    from torchpref.features.trajectories import TrajectorySource
    from torchpref.learner import make_learner
    from torchpref.spec import LearnerSpec
    from torchpref.users import random_w_true

    start = time.perf_counter()
    task, pool = _pool(cfg)
    source = TrajectorySource.from_pool(pool, task)
    reference = source.take(torch.arange(min(len(source), 2000)))
    true = TrueFeatures(task, TARGETS[target], reference)
    w_true = random_w_true(true.dim, seed)
    phi_pool = features_of(source, true)  # [N, d'] true features of the pool's trajectories
    pairs = source.pairs
    psi_true = phi_pool[pairs[:, 0]] - phi_pool[pairs[:, 1]]  # [K, d']
    holdout = HeldOut.sample(task, cfg["holdout"], seed=10_000 + seed, true_features=true)
    truth = holdout.psi @ w_true >= 0
    r_true_hold, r_true_pool = holdout.phi @ w_true, phi_pool @ w_true
    user = SimulatedUser(w_true, beta=cfg["beta"], seed=seed)
    ablation = ABLATIONS[variant] if variant else {}
    learned = {} if learner == "hand" else {"ensemble": cfg["ensemble"], **ablation}
    spec = LearnerSpec(
        method=QUERIES[query], objective="information_gain", beta=cfg["beta"], batch_size=cfg["batch"],
        samples=cfg["samples"], features="task" if learner == "hand" else learner, **learned,
    )  # fmt: skip
    model = make_learner(spec, pool, task=None if learner == "hand" else task, seed=seed)
    if learner == "hand":
        task_map = TaskFeatures(task)
        phi_hold = features_of(holdout.source, task_map)
        phi_task_pool = features_of(source, task_map)

        def rewards():
            w = model.w_hat().float()
            return phi_hold @ w, phi_task_pool @ w

    else:

        def rewards():
            return model.reward(holdout.source).cpu(), model.reward(model.source).cpu()

    out: dict[str, list] = {"queries": [], "accuracy": [], "spearman": [], "best": [], "learned_share": []}
    while model.num_answered < cfg["queries"]:
        batch = model.ask()
        model.tell(batch.ids, user.answer(psi_true[batch.indices.cpu()]))
        r_hold, r_pool = rewards()
        pick = int(r_pool.argmax())
        spread = float(r_true_pool.max() - r_true_pool.mean())
        out["queries"].append(model.num_answered)
        out["accuracy"].append(float(((r_hold[0::2] - r_hold[1::2] >= 0) == truth).float().mean()))
        out["spearman"].append(spearman(r_hold.double(), r_true_hold.double()))
        out["best"].append(float(r_true_pool[pick] - r_true_pool.mean()) / spread)
        out["learned_share"].append(getattr(model, "learned_share", None))
    return {
        "target": target, "learner": learner, "query": query, "seed": seed, "variant": variant,
        **out, "w_true": w_true.tolist(), "seconds": time.perf_counter() - start,
    }  # fmt: skip


def run_path(folder: Path, job: tuple) -> Path:
    """Where one run's JSON is kept: ``<target>_<learner>_<query>[_<variant>]/seed_<s>.json``."""
    target, learner, query, seed, _, variant = job
    tag = "_".join([target, learner, query, *([variant] if variant else [])])
    return folder / tag / f"seed_{seed}.json"


def _run_job(job: tuple) -> dict:
    target, learner, query, seed, cfg, variant = job
    return run_one(target, learner, query, seed, cfg, variant)


def sweep(jobs: list[tuple], folder: Path, workers: int = 1, log=None) -> list[dict]:
    """Every job's run, in job order: finished ones read back (same config), the rest run and kept.

    Each run is written as it finishes, so a sweep that was stopped resumes where it stopped.
    Jobs are ``(target, learner, query, seed, cfg, variant)``.
    """
    from torchpref.workers import run_processes

    from . import write_json_atomic

    results: dict[int, dict] = {}
    todo = []
    for i, job in enumerate(jobs):
        path = run_path(folder, job)
        if path.exists():
            data = json.loads(path.read_text())
            if data.get("config") == job[4]:
                results[i] = data
                continue
        todo.append(i)

    def keep(k: int, run: dict) -> None:
        i = todo[k]
        path = run_path(folder, jobs[i])
        write_json_atomic(path, dict(run, config=jobs[i][4]))
        results[i] = run
        if log is not None:
            log(f"{path.parent.name} seed {jobs[i][3]}: {run['seconds']:.0f} s")

    if workers > 1 and len(todo) > 1:
        run_processes(_run_job, [(jobs[i],) for i in todo], workers, keep)
    else:
        for k, i in enumerate(todo):
            keep(k, _run_job(jobs[i]))
    return [{k: v for k, v in results[i].items() if k != "config"} for i in range(len(jobs))]


def jobs_for(cfg: dict, targets=tuple(TARGETS), learners=LEARNERS, ablations: bool = False,
             learned_targets=("T1",), ablation_target: str = "T2") -> list[tuple]:  # fmt: skip
    """The sweep's jobs, two seeds at a time (so that a stopped sweep has whole pairs of seeds).

    Each job carries ``cfg`` without ``seeds``, so that a sweep asked for more seeds keeps the
    runs it has.
    """
    sizes = run_config(cfg)
    jobs = []
    for seed in range(cfg["seeds"]):
        for target in targets:
            for learner in learners:
                if learner == "learned" and target not in learned_targets:
                    continue
                for query in QUERIES:
                    jobs.append((target, learner, query, seed, sizes, None))
        if ablations:
            jobs += [(ablation_target, "residual", "active", seed, sizes, v) for v in ABLATIONS]
    return sorted(jobs, key=_priority)


def _priority(job: tuple) -> tuple:
    """Seeds in pairs; within a pair, T2 first, then T1, the purely learned runs, T3, ablations."""
    target, learner, _, seed, _, variant = job
    rank = 4 if variant else 2 if learner == "learned" else {"T2": 0, "T1": 1}.get(target, 3)
    return (seed // 2, rank, seed)


def run_config(cfg: dict) -> dict:
    """What a kept run must match to be read back: ``cfg`` without ``seeds``."""
    return {k: v for k, v in cfg.items() if k != "seeds"}


def name_of(run: dict) -> str:
    """``<target> <learner> <query>[ <variant>]``."""
    return " ".join(
        [run["target"], run["learner"], run["query"], *([run["variant"]] if run["variant"] else [])]
    )


def summarise(runs: list[dict], keys=("accuracy", "spearman", "best", "learned_share")) -> dict:
    """Per condition and measure: queries, mean and standard error over seeds, and the seeds."""
    from .curves import mean_se

    out: dict[str, dict] = {}
    for name in dict.fromkeys(name_of(r) for r in runs):
        rows = [r for r in runs if name_of(r) == name]
        qs = rows[0]["queries"]
        entry: dict[str, Any] = {"queries": qs, "seeds": sorted(r["seed"] for r in rows)}
        for key in keys:
            stats = [mean_se(r[key][i] for r in rows) for i in range(len(qs))]
            entry[key] = {"mean": [m for m, _, _ in stats], "se": [se for _, se, _ in stats]}
        out[name] = entry
    return out


def paired(runs: list[dict], a: str, b: str, key: str = "accuracy") -> dict[int, tuple[float, float, int]]:
    """``{N: (mean, s.e., seeds)}`` of condition ``a`` minus ``b`` on the seeds both have."""
    from .curves import mean_se

    by = {(name_of(r), r["seed"]): dict(zip(r["queries"], r[key])) for r in runs}
    seeds = sorted(s for (n, s) in by if n == a and (b, s) in by)
    if not seeds:
        return {}
    qs = list(by[(a, seeds[0])])
    return {q: mean_se(by[(a, s)][q] - by[(b, s)][q] for s in seeds) for q in qs}


def table(summary: dict, names: Sequence[str], key: str = "accuracy", at=(50, 100, 200, 300)) -> str:
    """A markdown table of ``key`` (mean ± s.e.) at the given N for the given conditions."""
    names = [n for n in names if n in summary]
    if not names:
        return ""
    qs = summary[names[0]]["queries"]
    rows = [q for q in at if q in qs] or [qs[-1]]
    lines = ["| condition | seeds | " + " | ".join(f"N = {q}" for q in rows) + " |"]
    lines.append("| --- | --- |" + " --- |" * len(rows))
    for n in names:
        s = summary[n]
        cells = []
        for q in rows:
            i = s["queries"].index(q)
            m, se = s[key]["mean"][i], s[key]["se"][i]
            cells.append("-" if m is None or math.isnan(m) else f"{m:.3f} ± {se:.3f}")
        lines.append(f"| {n} | {len(s['seeds'])} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(summary: dict, path: Path, target: str, key: str = "accuracy") -> None:
    """``key`` against N for every condition on ``target``, with bands of one standard error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from . import OKABE_ITO

    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=120)
    names = [n for n in summary if n.startswith(target + " ") and len(n.split()) == 3]
    for name in names:
        s = summary[name]
        q, m, se = s["queries"], s[key]["mean"], s[key]["se"]
        colour = OKABE_ITO[LEARNERS.index(name.split()[1]) % len(OKABE_ITO)]
        ax.plot(q, m, label=name[len(target) + 1 :], color=colour, ls="-" if "active" in name else "--")
        ax.fill_between(
            q, [a - b for a, b in zip(m, se)], [a + b for a, b in zip(m, se)], color=colour, alpha=0.15
        )
    ax.set_xlabel("queries answered (N)")
    ax.set_ylabel({"accuracy": "held-out accuracy", "spearman": "Spearman with true reward",
                   "best": "normalised true reward of the best"}[key])  # fmt: skip
    seeds = max((len(summary[n]["seeds"]) for n in names), default=0)
    ax.set_title(f"Driver, {target} ({seeds} seeds; bands: one standard error)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def paired_lines(runs: list[dict], cfg: dict) -> list[str]:
    """The paired comparisons the report states, seed by seed (mean ± s.e. of the differences)."""
    lines = []
    every = [q for q in range(50, cfg["queries"] + 1, cfg["batch"])]
    for target in TARGETS:
        for learner in LEARNERS:
            a, b = f"{target} {learner} active", f"{target} {learner} random"
            d = paired(runs, a, b)
            if not d:
                continue
            above = sum(d[q][0] > 0 for q in every if q in d)
            at = ", ".join(f"N = {q}: {d[q][0]:+.3f} ± {d[q][1]:.3f}" for q in (50, 100, 300) if q in d)
            lines.append(
                f"- {target} {learner}: active minus random above 0 at {above} of {len(every)} N "
                f"from 50 on; {at}"
            )
        for learner in ("residual", "learned"):
            d = paired(runs, f"{target} {learner} active", f"{target} hand active")
            if d:
                at = ", ".join(f"N = {q}: {d[q][0]:+.3f} ± {d[q][1]:.3f}" for q in (50, 100, 300) if q in d)
                worst = min(d[q][0] for q in every if q in d) if any(q in d for q in every) else float("nan")
                lines.append(
                    f"- {target} {learner} active minus hand active: {at}; "
                    f"lowest from N = 50 on: {worst:+.3f}"
                )
    for variant in ABLATIONS:
        for target in TARGETS:
            d = paired(runs, f"{target} residual active {variant}", f"{target} residual active")
            if d:
                at = ", ".join(f"N = {q}: {d[q][0]:+.3f} ± {d[q][1]:.3f}" for q in (50, 100, 300) if q in d)
                lines.append(f"- {target} residual active, {variant} minus default: {at}")
    return lines


def write_report(runs: list[dict], cfg: dict, out: Path, command: str, seconds: float = 0.0) -> dict:
    """``results.json``, ``table.md`` and one plot per target and measure under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(runs)
    at = tuple(q for q in (20, 50, 100, 200, 300) if q <= cfg["queries"])
    main_names = [n for n in summary if len(n.split()) == 3]
    ablation_names = [n for n in summary if len(n.split()) == 4]
    parts = [
        "# Residual and learned features on Driver",
        "",
        f"Command: `python experiments/neural_features.py {command}`; config: {json.dumps(cfg)}",
        "",
        "Mean ± standard error over the seeds named in each row's count.",
    ]
    titles = {
        "accuracy": "Held-out accuracy against the noiseless true preference",
        "spearman": "Spearman correlation of the learned with the true reward (held-out trajectories)",
        "best": "Normalised true reward of the pool trajectory ranked first by the learned reward",
        "learned_share": "Share of the learned reward's variance over the pool carried by the learned part",
    }
    for key, title in titles.items():
        names = [n for n in main_names if key != "learned_share" or n.split()[1] == "residual"]
        parts += ["", f"## {title}", "", table(summary, names, key, at)]
    if ablation_names:
        base = sorted({" ".join(n.split()[:3]) for n in ablation_names})
        parts += [
            "",
            "## Ablations (held-out accuracy)",
            "",
            table(summary, base + ablation_names, "accuracy", at),
        ]
    parts += ["", "## Paired differences (held-out accuracy)", "", *paired_lines(runs, cfg), ""]
    text = "\n".join(parts)
    (out / "table.md").write_text(text)
    for target in TARGETS:
        if any(n.startswith(target + " ") for n in main_names):
            for key in ("accuracy", "spearman", "best"):
                plot(summary, out / f"{key}_{target}.png", target, key)
    result = {"config": cfg, "summary": summary, "runs": runs, "seconds": seconds, "text": text}
    (out / "results.json").write_text(json.dumps({k: v for k, v in result.items() if k != "text"}, indent=1))
    return result


__all__ = [
    "ABLATIONS",
    "EXTRA_TERMS",
    "FULL",
    "LEARNERS",
    "QUERIES",
    "QUICK",
    "TARGETS",
    "TrueFeatures",
    "features_of",
    "jobs_for",
    "lane_position",
    "side_gap",
    "name_of",
    "paired",
    "paired_lines",
    "plot",
    "run_config",
    "run_one",
    "run_path",
    "summarise",
    "sweep",
    "table",
    "training_check",
    "write_report",
]
