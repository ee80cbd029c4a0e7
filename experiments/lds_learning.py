"""Learning quality on LDS: alignment against queries for every method, over seeds.

The issue-2 setting (defaults): d = 4, noisy softmax user with beta 1, b = 10, K = 50 000,
M = 1000, 10 seeds, N up to 200. Each seed draws its own w_true (uniform on the sphere) and
pool (pool seed = seed); every method sees the same w_true and pool under the same seed.

    python experiments/lds_learning.py --out results/lds_learning.json
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from stats import alignment_at

METHODS = ["random", "greedy", "medoids", "boundary_medoids", "successive_elimination", "dpp", "nonbatch"]
DEFAULT_METHODS = METHODS[:-1]


def one_run(args: tuple) -> dict:
    method, seed, cfg = args
    import torch

    torch.set_num_threads(1)
    from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
    from torchpref.learner import derive_seed
    from torchpref.users import random_w_true

    task = envs.make("lds", dim=cfg["dim"])
    pool = QueryPool.sample(task, cfg["pool_size"], seed=seed)
    user = SimulatedUser(
        random_w_true(cfg["dim"], seed),
        kind=cfg["user"],
        beta=cfg["user_beta"],
        seed=derive_seed(seed, "user"),
    )
    learner = ActiveLearner(
        pool,
        selector=method,
        objective=cfg["objective"],
        batch_size=1 if method == "nonbatch" else cfg["batch_size"],
        num_samples=cfg["samples"],
        w_true=user.w_true,
        seed=seed,
        likelihood=cfg["likelihood"],
    )
    start = time.perf_counter()
    records = learner.run(user, cfg["queries"])
    return {
        "method": method,
        "seed": seed,
        "seconds": time.perf_counter() - start,
        "queries": [r.queries for r in records],
        "alignment": [r.alignment for r in records],
        "sample_seconds": [r.sample_seconds for r in records],
        "select_seconds": [r.select_seconds for r in records],
    }


def summarise(runs: list[dict], checkpoints: list[int]) -> dict:
    table = {}
    for method in sorted({r["method"] for r in runs}, key=METHODS.index):
        rows = [r for r in runs if r["method"] == method]
        entry = {}
        for n in checkpoints:
            # seconds spent choosing queries and sampling up to N (the user's waiting time)
            spent = [
                sum(r["sample_seconds"][: k + 1]) + sum(r["select_seconds"][: k + 1])
                for r in rows
                for k in [r["queries"].index(n)]
                if n in r["queries"]
            ]
            entry[str(n)] = {**alignment_at(rows, n), "seconds": sum(spent) / len(spent)}
        entry["seconds_per_run"] = sum(r["seconds"] for r in rows) / len(rows)
        table[method] = entry
    return table


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS), help=f"from {', '.join(METHODS)}")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--dim", type=int, default=4)
    p.add_argument("--pool-size", type=int, default=50_000)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=10)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--objective", default="volume_removal")
    p.add_argument("--likelihood", default="paper")
    p.add_argument("--user", default="softmax")
    p.add_argument("--user-beta", type=float, default=1.0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="results/lds_learning.json")
    a = p.parse_args()
    cfg = {
        "dim": a.dim,
        "pool_size": a.pool_size,
        "samples": a.samples,
        "batch_size": a.batch_size,
        "queries": a.queries,
        "objective": a.objective,
        "likelihood": a.likelihood,
        "user": a.user,
        "user_beta": a.user_beta,
    }
    jobs = [(m, s, cfg) for s in range(a.seeds) for m in a.methods.split(",")]
    from tqdm import tqdm

    with ProcessPoolExecutor(a.workers) as ex:
        runs = list(tqdm(ex.map(one_run, jobs), total=len(jobs), desc="runs"))
    checkpoints = [n for n in (50, 100, 150, 200) if n <= a.queries]
    table = summarise(runs, checkpoints)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"config": cfg, "summary": table, "runs": runs}, indent=1))
    print(f"{'method':24s}" + "".join(f"  N={n:<14d}" for n in checkpoints) + "  s/run")
    for method, entry in table.items():
        cells = "".join(f"  {entry[str(n)]['mean']:.3f}±{entry[str(n)]['sd']:.3f}   " for n in checkpoints)
        cells += "  s@N: " + "/".join(f"{entry[str(n)]['seconds']:.1f}" for n in checkpoints)
        print(f"{method:24s}{cells}  {entry['seconds_per_run']:.1f}")


if __name__ == "__main__":
    main()
