"""Learned neural features on Driver: held-out preference accuracy against the number of queries.

The reward is ``w . f_theta(xi)`` with ``f_theta`` an ensemble of per-step MLPs over the raw
robot and other-car states (``[T = 50, s = 8]``), trained from the answers
(:class:`torchpref.features.NeuralActiveLearner`). A simulated softmax user answers with the
paper's four hand-crafted features and a ``w_true`` drawn per seed. Compared: active querying in
the learned space (successive elimination and DPP, both over information gain), random
querying, and the hand-crafted-feature learner (successive elimination) as the ceiling.
Held-out accuracy is over independent pairs that are not in the pool.

    python experiments/neural_features.py --out docs/results/neural_features   # full (slow)
    python experiments/neural_features.py --quick --out /tmp/nf                # seconds

Each run is kept as ``<out>/runs/<method>/seed_<s>.json`` when it finishes; running the same
command again reads the finished runs back and runs only the missing ones.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

FULL = {
    "trajectories": 1000, "pool_size": 20000, "holdout": 2000, "queries": 300, "batch": 10,
    "seeds": 5, "ensemble": 3, "samples": 500, "beta": 10.0,
}  # fmt: skip
QUICK = {
    "trajectories": 200, "pool_size": 2000, "holdout": 200, "queries": 30, "batch": 10,
    "seeds": 1, "ensemble": 2, "samples": 100, "beta": 10.0,
}  # fmt: skip
METHODS = {  # name -> (learner, selector)
    "active_se": ("learned", "successive_elimination"),
    "active_dpp": ("learned", "dpp"),
    "random": ("learned", "random"),
    "ceiling": ("task", "successive_elimination"),
}

# a run's variant may also change how members are fitted (any TrainConfig field) and the net's size
NET_KEYS = ("hidden", "layers")


def _pool(cfg: dict):
    from torchpref import envs
    from torchpref.pool import cached_pool

    task = envs.make("driver")
    pool = cached_pool(task, cfg["pool_size"], 0, pairs_from=cfg["trajectories"], progress=False)[0]
    return task, pool


def one_run(job: tuple) -> dict:
    """One (method, seed, variant) run: held-out accuracy after each batch."""
    method, seed, cfg, variant = job
    import torch

    torch.set_num_threads(1)
    from torchpref import ActiveLearner, SimulatedUser
    from torchpref.features import HeldOut, NeuralActiveLearner
    from torchpref.features.training import TrainConfig
    from torchpref.users import random_w_true

    task, pool = _pool(cfg)
    w_true = random_w_true(4, seed)
    holdout = HeldOut.sample(task, cfg["holdout"], seed=10_000 + seed)
    user = SimulatedUser(w_true, beta=cfg["beta"], seed=seed)
    kind, selector = METHODS[method]
    common = dict(
        selector=selector, objective="information_gain", beta=cfg["beta"], batch_size=cfg["batch"],
        num_samples=cfg["samples"], w_true=w_true, seed=seed,
    )  # fmt: skip
    start = time.perf_counter()
    if kind == "task":
        learner = ActiveLearner(pool, holdout=holdout.psi, **common)
    else:
        fitting = {f.name for f in dataclasses.fields(TrainConfig)}
        train = TrainConfig(**{k: v for k, v in variant.items() if k in fitting})
        net_options = {k: v for k, v in variant.items() if k in NET_KEYS}
        learner = NeuralActiveLearner(
            pool, task, ensemble=variant.get("ensemble", cfg["ensemble"]),
            feature_dim=variant.get("feature_dim", 4), net=variant.get("net", "mlp"),
            pretrain=variant.get("pretrain", False), holdout=holdout, train=train,
            net_options=net_options, **common,
        )  # fmt: skip
    records = learner.run(user, cfg["queries"])
    return {
        "method": method,
        "seed": seed,
        "variant": variant,
        "queries": [r.queries for r in records],
        "accuracy": [r.holdout_accuracy for r in records],
        "spearman": [r.extra.get("scalars", {}).get("features/spearman") for r in records],
        "seconds": time.perf_counter() - start,
    }


def run_path(folder: Path, job: tuple) -> Path:
    """Where one run's JSON is kept: ``<method>[_<variant>]/seed_<s>.json`` under ``folder``."""
    method, seed, _, variant = job
    tag = "_".join([method, *(f"{k}{v}" for k, v in sorted(variant.items()))])
    return folder / tag / f"seed_{seed}.json"


def run_all(jobs: list[tuple], folder: Path, workers: int) -> list[dict]:
    """Every job's run, in job order: finished ones read back (same config), the rest run and kept.

    Each run is written as it finishes, so a sweep that was stopped resumes where it stopped.
    """
    results: dict[int, dict] = {}
    todo = []
    for i, job in enumerate(jobs):
        path = run_path(folder, job)
        if path.exists():
            data = json.loads(path.read_text())
            if data.get("config") == job[2]:
                results[i] = data
                continue
        todo.append(i)

    def keep(i: int, run: dict) -> None:
        from torchpref.reproduce import write_json_atomic

        path = run_path(folder, jobs[i])
        write_json_atomic(path, dict(run, config=jobs[i][2]))
        results[i] = run
        print(f"{path.parent.name} seed {jobs[i][1]}: {run['seconds']:.0f} s", file=sys.stderr, flush=True)

    if workers > 1 and len(todo) > 1:
        with ProcessPoolExecutor(workers) as ex:
            futures = {ex.submit(one_run, jobs[i]): i for i in todo}
            for future in as_completed(futures):
                keep(futures[future], future.result())
    else:
        for i in todo:
            keep(i, one_run(jobs[i]))
    return [{k: v for k, v in results[i].items() if k != "config"} for i in range(len(jobs))]


def summarise(runs: list[dict], key: str) -> dict:
    """Per method: queries, mean and standard error of ``key`` over seeds."""
    from torchpref.reproduce import mean_se

    out = {}
    for method in dict.fromkeys(r["method"] for r in runs):
        rows = [r for r in runs if r["method"] == method]
        qs = rows[0]["queries"]
        stats = [mean_se(r[key][i] for r in rows) for i in range(len(qs))]
        out[method] = {
            "queries": qs,
            "mean": [m for m, _, _ in stats],
            "se": [se for _, se, _ in stats],
            "seeds": len(rows),
        }
    return out


def plot(summary: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchpref.reproduce import OKABE_ITO

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for i, (method, s) in enumerate(summary.items()):
        q, m, se = s["queries"], s["mean"], s["se"]
        colour = OKABE_ITO[i % len(OKABE_ITO)]
        ax.plot(q, m, label=method, color=colour, ls="--" if method == "ceiling" else "-")
        lo, hi = [a - b for a, b in zip(m, se)], [a + b for a, b in zip(m, se)]
        ax.fill_between(q, lo, hi, color=colour, alpha=0.2)
    ax.set_xlabel("queries answered (N)")
    ax.set_ylabel("held-out preference accuracy")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def table(summary: dict, every: int = 50) -> str:
    methods = list(summary)
    qs = summary[methods[0]]["queries"]
    pick = [i for i, q in enumerate(qs) if q % every == 0 or i == 0 or i == len(qs) - 1]
    lines = ["| N | " + " | ".join(methods) + " |", "| --- |" + " --- |" * len(methods)]
    for i in dict.fromkeys(pick):
        cells = [f"{summary[m]['mean'][i]:.3f} ± {summary[m]['se'][i]:.3f}" for m in methods]
        lines.append(f"| {qs[i]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paired_lines(runs: list[dict], first: int = 50) -> list[str]:
    """How active querying compares with random, seed by seed, and the gap to the ceiling."""
    by = {(r["method"], r["seed"]): dict(zip(r["queries"], r["accuracy"])) for r in runs if not r["variant"]}
    seeds = sorted({s for _, s in by})
    lines = []
    for active in ("active_se", "active_dpp"):
        if not all((m, s) in by for m in (active, "random") for s in seeds):
            continue
        qs = [q for q in by[(active, seeds[0])] if q >= first]
        diffs = {q: sum(by[(active, s)][q] - by[("random", s)][q] for s in seeds) / len(seeds) for q in qs}
        above = sum(d > 0 for d in diffs.values())
        lines.append(
            f"- {active} against random, mean paired difference over seeds: above at {above} of the "
            f"{len(qs)} values of N from {first} on; at N = 50, 100, 300: "
            + ", ".join(f"{diffs[q]:+.3f}" for q in (50, 100, 300) if q in diffs)
        )
        if all(("ceiling", s) in by for s in seeds) and qs:
            last = qs[-1]
            gap = sum(by[("ceiling", s)][last] - by[(active, s)][last] for s in seeds) / len(seeds)
            lines.append(f"- ceiling minus {active} at N = {last}: {gap:.3f}")
    return lines


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a tiny configuration (seconds)")
    parser.add_argument("--out", default="docs/results/neural_features")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument("--queries", type=int, default=None, help="N, the last number of queries")
    parser.add_argument("--ensemble", type=int, default=None, help="E, members of the learned runs")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--ablations", action="store_true", help="also pre-training and ensemble 1 vs 3")
    args = parser.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    if args.seeds is not None:
        cfg["seeds"] = args.seeds
    if args.queries is not None:
        cfg["queries"] = args.queries
    if args.ensemble is not None:
        cfg["ensemble"] = args.ensemble
    _pool(cfg)  # build (or load) the cached pool once, before the workers
    jobs = [(m, s, cfg, {}) for m in args.methods for s in range(cfg["seeds"])]
    if args.ablations:
        jobs += [("active_se", s, cfg, {"pretrain": True}) for s in range(cfg["seeds"])]
        jobs += [("active_se", s, cfg, {"ensemble": 1}) for s in range(cfg["seeds"])]
    start = time.perf_counter()
    out = Path(args.out)
    runs = run_all(jobs, out / "runs", args.workers)
    main_runs = [r for r in runs if not r["variant"]]
    summary = summarise(main_runs, "accuracy")
    ablations = {}
    for name, variant in (("pretrain", {"pretrain": True}), ("ensemble_1", {"ensemble": 1})):
        rows = [dict(r, method=name) for r in runs if r["variant"] == variant]
        if rows:
            ablations[name] = summarise(rows, "accuracy")[name]
    result = {
        "config": cfg,
        "methods": {m: METHODS[m] for m in args.methods},
        "summary": summary,
        "ablations": ablations,
        "runs": runs,
        "seconds": time.perf_counter() - start,
    }
    (out / "results.json").write_text(json.dumps(result, indent=1))
    plot({**summary, **ablations}, out / "accuracy.png", f"Driver, learned features ({cfg['seeds']} seeds)")
    text = table({**summary, **ablations}, every=10 if args.quick else 50)
    command = " ".join(sys.argv[1:] if argv is None else argv)
    (out / "table.md").write_text(
        "# Learned neural features on Driver: held-out accuracy (mean ± s.e. over seeds)\n\n"
        + f"Command: `python experiments/neural_features.py {command}`; "
        + f"config: {json.dumps(cfg)}\n\n"
        + text
        + "\n\n"
        + "\n".join(paired_lines(runs))
        + "\n"
    )
    print(text)
    return result


if __name__ == "__main__":
    main()
