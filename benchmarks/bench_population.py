"""Next batches per second for a population of participants: computed together or one by one.

For each P in ``--participants``, P learners over one shared pool (LDS, K = ``--pool-size``,
d = 4, M = ``--samples``, information gain, successive elimination, b = ``--batch-size``)
have answered one random batch each (softmax users with their own ``w_true``). The figure
is the wall time of their next batch, as the study server computes it: a cold posterior draw
for the new answers, scoring the whole pool and selecting b queries:

- ``together``: one :func:`torchpref.population.ask_together` call for all P, exact scoring
  (for large P only the first ``--exact-max`` are asked, and the rate is theirs:
  ``together_timed`` says how many);
- ``population``: the same call with the ``--population`` approximation
  (:class:`torchpref.population.PopulationScoring` text; default: a new study's,
  ``torchpref.study.config.POPULATION``), on an identical copy of the population (and
  ``compared``: the ``--compare`` settings, each on its own copy);
- ``one_by_one``: ``learner.ask()`` for each, on an identical copy of the population (same
  seeds, same answers). For large P only the first ``--one-by-one-max`` learners are timed
  and the rate is theirs (``one_by_one_timed`` says how many);
- (one small warm-up population is asked first, so that neither figure pays the process's
  first-call costs);
- ``floor``: the exponential-throughput floor measured in the same run: one
  ``matmul`` + in-place ``tanh`` (information gain's one transcendental per element) over a
  ``[chunk, M]`` block, repeated to cover K x M, on the same threads; its batches per second
  is the most any exact scoring of K x M products can sustain here.

One JSON object per line: ``participants``, ``population_batches_per_s`` (and its setting),
``together_batches_per_s``, ``one_by_one_batches_per_s``, ``floor_batches_per_s``,
``threads``, ``load`` (the 1-minute load average before and after; plus times). The goal on a
2-core CPU: 1 000 participants answering one query every 3 s with b = 10 need 33 batches per
second. ``--scoring two_stage`` shows the same with the learner's two-stage scoring. What
the approximation costs in alignment is measured by ``bench_population_quality.py``.

    python benchmarks/bench_population.py --participants 1000
    python benchmarks/bench_population.py --participants 1,10,100,1000
    python benchmarks/bench_population.py --participants 1,10 --pool-size 5000 --samples 200  # quick
    python benchmarks/bench_population.py --device cuda       # where a GPU is present
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.population import PopulationScoring, ask_together
from torchpref.study.config import POPULATION
from torchpref.users import random_w_true


def population(pool, P: int, args) -> list[ActiveLearner]:
    learners = []
    for p in range(P):
        learner = ActiveLearner(
            pool, selector=args.method, batch_size=args.batch_size, num_samples=args.samples,
            scoring=args.scoring, seed=p, device=args.device,
        )  # fmt: skip
        learners.append(learner)
    users = [SimulatedUser(random_w_true(pool.dim, seed=p), beta=args.user_beta, seed=p) for p in range(P)]
    for learner, user, batch in zip(learners, users, ask_together(learners)):  # the random first batch
        learner.tell(batch.ids, user.answer(batch.psi))
    return learners


def floor_seconds(pool, M: int, device) -> float:
    """Seconds for K x M products with one tanh each, in chunks, on this thread setting."""
    W = torch.nn.functional.normalize(torch.randn(M, pool.dim, device=device), dim=1).T.contiguous()
    psi = pool.psi.to(device)
    chunk = max(16, 2**19 // M)
    buf = torch.empty(chunk, M, device=device)
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for s in range(0, psi.shape[0], chunk):
            part = psi[s : s + chunk]
            out = buf[: part.shape[0]]
            torch.matmul(part, W, out=out)
            out.tanh_()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        best = min(best, time.perf_counter() - start)
    return best


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--participants", default="1,10,100,1000")
    p.add_argument("--pool-size", type=int, default=50_000)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=10)
    p.add_argument("--method", default="successive_elimination")
    p.add_argument("--scoring", default="exact", choices=["exact", "two_stage"])
    p.add_argument("--user-beta", type=float, default=5.0)
    p.add_argument("--one-by-one-max", type=int, default=50, help="time at most this many learners alone")
    p.add_argument("--exact-max", type=int, default=None, help="ask at most this many together exactly")
    p.add_argument("--population", default=POPULATION, help="PopulationScoring text of the approximate path")
    p.add_argument("--compare", default="", help="';'-separated other settings timed in the same run")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None, help="also write the JSON lines here")
    args = p.parse_args(argv)
    args.device = torch.device(args.device)
    approx = PopulationScoring.from_text(args.population)
    pool = QueryPool.sample(envs.make("lds", dim=4), args.pool_size, seed=0).to(args.device)
    floor = floor_seconds(pool, args.samples, args.device)
    ask_together(population(pool, 2, args))  # warm-up: thread pools and first-call costs, outside the timings
    ask_together(population(pool, 2, args), scoring=approx)
    rows = []
    for P in [int(x) for x in args.participants.split(",")]:
        load_before = os.getloadavg()[0]
        learners = population(pool, P, args)
        start = time.perf_counter()
        ask_together(learners, scoring=approx)
        approximate = time.perf_counter() - start
        del learners
        compared = {}
        for other in [PopulationScoring.from_text(x) for x in args.compare.split(";") if x.strip()]:
            learners = population(pool, P, args)
            start = time.perf_counter()
            ask_together(learners, scoring=other)
            compared[other.text] = round(P / (time.perf_counter() - start), 2)
            del learners
        learners = population(pool, min(P, args.exact_max or P), args)
        start = time.perf_counter()
        ask_together(learners)
        together = time.perf_counter() - start
        del learners
        copies = population(pool, min(P, args.one_by_one_max), args)
        start = time.perf_counter()
        for learner in copies:
            learner.ask()
        alone = time.perf_counter() - start
        row = {
            "participants": P,
            "population": approx.text,
            "population_batches_per_s": round(P / approximate, 2),
            **({"compared": compared} if compared else {}),
            "together_batches_per_s": round(min(P, args.exact_max or P) / together, 2),
            "one_by_one_batches_per_s": round(len(copies) / alone, 2),
            "floor_batches_per_s": round(1 / floor, 2),
            "population_s": round(approximate, 3),
            "together_s": round(together, 3),
            "together_timed": min(P, args.exact_max or P),
            "one_by_one_timed": len(copies),
            "one_by_one_s": round(alone, 3),
            "threads": torch.get_num_threads(),
            "load": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            "pool_size": args.pool_size,
            "samples": args.samples,
            "batch_size": args.batch_size,
            "scoring": args.scoring,
            "device": str(args.device),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write("".join(json.dumps(r) + "\n" for r in rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
