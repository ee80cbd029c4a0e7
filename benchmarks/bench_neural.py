"""One learned- or residual-features update on Driver: train E members, re-embed, sample, score, select.

    python benchmarks/bench_neural.py [--features learned|residual] [--ensemble 5] [--trajectories 50000]
        [--answers 100] [--busy 1]

The training is the default: every answer, the number of steps chosen once for the ensemble by
3-fold cross-validation (one fold fit per member), each member refitted from its initialisation
and its head fitted exactly.
Two updates are timed, as a run makes them:

- ``first``: the update after ``--answers`` answers arrive at once (the K-fold choice of the
  number of steps, then the refit: the slowest case);
- ``next``: the update after the next batch of 10 answers (the refit with the steps already
  chosen), which is what a person waits for between batches.

The one-minute load average of the machine is printed with each line (other work slows it).

Each prints one JSON line: seconds of each stage and of the whole update (train, embed,
sample, score, select), the CPU seconds of the whole update (``cpu_seconds``: every thread
of this process; on a shared machine the wall time grows with the load, the CPU time far
less), with the torch threads and the number of busy competing processes (``--busy``:
pure-Python spin loops this script starts, so the CPU is shared as on a workstation doing
other work). Goal: under 10 s at E = 5 and 50 000 pool trajectories.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from bench_contention import competitors  # noqa: E402
from common import emit  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ensemble", type=int, default=5)
    parser.add_argument("--trajectories", type=int, default=50_000, help="pool trajectories (and pairs)")
    parser.add_argument("--answers", type=int, default=100, help="answered queries before the update")
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--selector", default="successive_elimination")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--busy", type=int, default=0, help="competing busy processes")
    parser.add_argument("--features", choices=["learned", "residual"], default="learned")
    parser.add_argument("--quick", action="store_true", help="a small pool and ensemble (seconds)")
    args = parser.parse_args()
    if args.quick:
        args.ensemble, args.trajectories, args.answers, args.samples = 2, 2000, 20, 100
    if args.threads:
        torch.set_num_threads(args.threads)

    from torchpref import SimulatedUser, envs
    from torchpref.features import Learned, NeuralActiveLearner, Residual
    from torchpref.pool import QueryPool, Trajectories
    from torchpref.users import random_w_true

    task = envs.make("driver")
    n = args.trajectories
    g = torch.Generator().manual_seed(0)
    inputs = task.sample_inputs(n, generator=g)
    phi = task.features(inputs).float()
    pairs = torch.stack([torch.arange(n), torch.randperm(n, generator=g)], 1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    pool = QueryPool(
        inputs[pairs], phi[pairs], {"task": "driver", "options": {}, "seed": 0},
        pairs=pairs, trajectories=Trajectories(phi, inputs),
    )  # fmt: skip
    w = random_w_true(4, 0)
    spec = (Residual if args.features == "residual" else Learned)(ensemble=args.ensemble)
    learner = NeuralActiveLearner(
        pool, task, **spec.options(), batch_size=10, num_samples=args.samples, beta=10.0,
        selector=args.selector, objective="information_gain", seed=0, device=args.device,
    )  # fmt: skip
    user = SimulatedUser(w, beta=10.0, seed=0)
    batch = learner.ask(args.answers)  # the random first batch
    learner.tell(batch.ids, user.answer(batch.psi))
    with competitors(args.busy):
        for stage in ("first", "next"):
            start, cpu = time.perf_counter(), time.process_time()
            learner.update()
            t_update = time.perf_counter() - start
            t0 = time.perf_counter()
            values = learner.score()
            t_score = time.perf_counter() - t0
            t0 = time.perf_counter()
            idx = learner.selector(learner.psi, values, 10, generator=torch.Generator().manual_seed(0))
            t_select = time.perf_counter() - t0
            total = time.perf_counter() - start
            cpu = time.process_time() - cpu
            emit(
                {
                    "bench": "neural_update",
                    "features": args.features,
                    "steps": [s["epochs"] for s in learner.train_stats],
                    "update": stage,
                    "device": args.device,
                    "busy_processes": args.busy,
                    "ensemble": args.ensemble,
                    "pool_trajectories": len(learner.source),
                    "pool_pairs": len(pool),
                    "answers": learner.num_answered,
                    "samples": args.samples,
                    "selector": args.selector,
                    **{k: round(v, 3) for k, v in learner._timings.items()},
                    "score_seconds": round(t_score, 3),
                    "select_seconds": round(t_select, 3),
                    "update_seconds": round(t_update, 3),
                    "total_seconds": round(total, 3),
                    "cpu_seconds": round(cpu, 3),
                    "goal_seconds": 10.0,
                    "interop_threads": torch.get_num_interop_threads(),
                    "cpus": os.cpu_count(),
                    "load_average_1min": round(os.getloadavg()[0], 1),
                }
            )
            if stage == "first":  # the next batch: ten of the chosen queries, answered
                batch = learner.ask(10)
                learner.tell(batch.ids, user.answer(batch.psi))
    del idx


if __name__ == "__main__":
    main()
