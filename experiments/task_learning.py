"""Learning on the paper's tasks with the oracle user: alignment after 100 and 200 queries with
successive elimination and with random, over seeds, plus each pool's typical |psi|.

Simulator pools come from all pairs of simulated trajectories (``pairs_from``, subsampled),
torch tasks from independent pairs; every pool is cached.

    python experiments/task_learning.py --out results/task_learning.json
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from stats import alignment_at

TASKS = ["driver", "mountain_car", "lunar_lander", "swimmer", "tosser", "arm"]
TORCH_TASKS = {"driver", "mountain_car", "arm"}


def pool_for(name: str, cfg: dict, progress: bool = False):
    from torchpref import envs
    from torchpref.pool import cached_pool

    task = envs.make(name)
    if name in TORCH_TASKS:
        return cached_pool(task, cfg["pool_size"], 0, progress=progress)[0], task
    return cached_pool(
        task,
        cfg["pool_size"],
        0,
        pairs_from=cfg["pairs_from"],
        chunk_size=100,
        progress=progress,
        workers=cfg["workers"],
    )[0], task


def one_run(args: tuple) -> dict:
    name, method, seed, cfg = args
    import torch

    torch.set_num_threads(1)
    from torchpref import ActiveLearner, SimulatedUser
    from torchpref.users import random_w_true

    pool, task = pool_for(name, cfg)
    user = SimulatedUser(random_w_true(pool.dim, seed), kind="oracle")
    learner = ActiveLearner(  # the paper's volume removal, as in the task-suite results
        pool,
        selector=method,
        objective="volume_removal",
        batch_size=10,
        num_samples=cfg["samples"],
        w_true=user.w_true,
        seed=seed,
    )
    start = time.perf_counter()
    records = learner.run(user, cfg["queries"])
    return {
        "task": name,
        "method": method,
        "seed": seed,
        "seconds": time.perf_counter() - start,
        "queries": [r.queries for r in records],
        "alignment": [r.alignment for r in records],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--methods", default="random,successive_elimination")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--pool-size", type=int, default=100_000)
    p.add_argument("--pairs-from", type=int, default=1000)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="results/task_learning.json")
    a = p.parse_args()
    cfg = {
        "pool_size": a.pool_size,
        "pairs_from": a.pairs_from,
        "samples": a.samples,
        "queries": a.queries,
        "workers": a.workers,
    }
    tasks = a.tasks.split(",")
    psi_stats = {}
    for name in tasks:  # build (or load) every pool first, in parallel chunks
        start = time.perf_counter()
        pool, _ = pool_for(name, cfg, progress=True)
        norms = pool.psi.norm(dim=1)
        psi_stats[name] = {
            "pairs": len(pool),
            "median_abs_psi": float(norms.median()),
            "p10": float(norms.quantile(0.1)),
            "p90": float(norms.quantile(0.9)),
            "seconds": time.perf_counter() - start,
        }
        print(name, psi_stats[name], flush=True)
    jobs = [(t, m, s, cfg) for t in tasks for m in a.methods.split(",") for s in range(a.seeds)]
    with ProcessPoolExecutor(a.workers) as ex:
        runs = list(ex.map(one_run, jobs))
    summary = {}
    for t in tasks:
        for m in a.methods.split(","):
            rows = [r for r in runs if r["task"] == t and r["method"] == m]
            entry = {}
            for n in (100, 200):
                if (stats := alignment_at(rows, n)) is not None:
                    entry[str(n)] = stats
            entry["seconds_per_run"] = sum(r["seconds"] for r in rows) / len(rows)
            summary[f"{t}/{m}"] = entry
            cells = "  ".join(
                f"N={n}: {entry[str(n)]['mean']:.3f}±{entry[str(n)]['sd']:.3f}"
                for n in (100, 200)
                if str(n) in entry
            )
            print(f"{t:14s} {m:24s} {cells}  ({entry['seconds_per_run']:.1f} s/run)")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(
        json.dumps({"config": cfg, "psi": psi_stats, "summary": summary, "runs": runs}, indent=1)
    )


if __name__ == "__main__":
    main()
