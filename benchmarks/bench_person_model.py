"""What inferring the person's rationality costs per batch: the default against a fixed beta.

    python benchmarks/bench_person_model.py [--pool-size 50000] [--busy 1] [--workers 2] [--quick]

Two learners on one pool (LDS d = 4 and Driver, K = 50 000), the same user and seeds: the
default (beta inferred with the weights, prior "scaled") and the old default (beta = 1 fixed,
prior "ball"). Each answers the same random first batch; then, batch after batch, each is
told its answers and asked its next batch, and that ``ask`` is timed as a run makes it: a fresh
posterior draw (warm-started from the last one, as in a run), scoring the whole pool and
selecting b = 10. The two learners take turns, so a load that changes over time hits both.
One JSON line per (task, learner): the median, min and max seconds of a batch over
``--batches`` batches, and one line per task with the ratio of medians (goal: at most 1.3).
``--busy N`` starts N pure-Python spin loops for the duration, so the CPU is shared.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from bench_contention import competitors  # noqa: E402
from common import emit  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pool-size", type=int, default=50_000)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--batches", type=int, default=8, help="timed batches per learner")
    parser.add_argument("--tasks", default="lds,driver")
    parser.add_argument(
        "--workers", type=int, default=None, help="scoring threads (default: torch's threads)"
    )
    parser.add_argument("--busy", type=int, default=0, help="competing busy processes")
    parser.add_argument("--quick", action="store_true", help="a small pool and M (seconds)")
    args = parser.parse_args()
    if args.quick:
        args.pool_size, args.samples, args.batches = 2000, 200, 2
    from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
    from torchpref.users import random_w_true

    torch.set_num_threads(1)  # as `torchpref run`: small ops on one thread, scoring on `workers`
    workers = args.workers or os.cpu_count()
    for name in args.tasks.split(","):
        task = envs.make(name, **({"dim": 4} if name == "lds" else {}))
        pool = QueryPool.sample(task, args.pool_size, seed=0)
        w = random_w_true(pool.dim, 0)
        learners = {
            "inferred": ActiveLearner(pool, num_samples=args.samples, w_true=w, seed=0, workers=workers),
            "fixed_beta_1": ActiveLearner(
                pool, num_samples=args.samples, w_true=w, seed=0, workers=workers, beta=1.0
            ),
        }
        users = {key: SimulatedUser(w, beta=10.0, seed=1) for key in learners}
        batches = {key: learner.ask() for key, learner in learners.items()}  # the random first batch
        times: dict[str, list[float]] = {key: [] for key in learners}
        with competitors(args.busy):
            for _ in range(args.batches):
                for key, learner in learners.items():
                    learner.tell(batches[key].ids, users[key].answer(batches[key].psi))
                    start = time.perf_counter()
                    batches[key] = learner.ask()  # fresh draw, score K, select b
                    times[key].append(time.perf_counter() - start)
        for key, values in times.items():
            emit(
                {
                    "bench": "person_model_batch",
                    "task": name,
                    "learner": key,
                    "pool_size": len(pool),
                    "samples": args.samples,
                    "workers": workers,
                    "busy_processes": args.busy,
                    "median_s": round(statistics.median(values), 4),
                    "min_s": round(min(values), 4),
                    "max_s": round(max(values), 4),
                    "batches": len(values),
                }
            )
        ratio = statistics.median(times["inferred"]) / statistics.median(times["fixed_beta_1"])
        emit(
            {
                "bench": "person_model_ratio",
                "task": name,
                "busy_processes": args.busy,
                "ratio": round(ratio, 3),
            }
        )


if __name__ == "__main__":
    main()
