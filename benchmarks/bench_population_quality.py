"""What each population approximation costs in alignment: paired against exact scoring at N = 30.

The setting of ``bench_population.py`` (LDS d = 4, K = ``--pool-size`` = 50 000, M = 1 000,
information gain, successive elimination, b = 10). For every seed s, participant s (learner
seed s, a softmax user of rationality 5 with ``w_true = random_w_true(4, seed=s)``) answers a
random first batch and then active batches until N = ``--queries`` answers (30: the random
batch and two chosen ones), once per scoring setting; every setting sees the same pool, the
same users, the same seeds. All participants of one setting are asked together
(:func:`torchpref.population.ask_together` with ``scoring=``). The alignment at N is measured
the same way for every setting, from a posterior of 1 000 samples drawn afresh (a cold
start, its generator seeded by s) for the answers given, so that a setting's own smaller
posterior does not enter the comparison.

Each (setting, seed) is one JSON line in ``--out`` (appended, so that more seeds can be
added by another call); the summary, over every line of the file, pairs each setting with
exact scoring on the seeds both have: the mean cost ``exact - setting`` (positive: the setting
aligns worse), its standard error, and how many seeds.

    python benchmarks/bench_population_quality.py --seeds 0:300 --out quality.jsonl
    python benchmarks/bench_population_quality.py --seeds 0:8 --pool-size 5000 --settings "exact;samples=200"
    python benchmarks/bench_population_quality.py --summary-only --out quality.jsonl
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.population import PopulationScoring, ask_together
from torchpref.users import random_w_true

SETTINGS = [
    "exact",
    "samples=200",
    "candidates=2000",
    "samples=200,candidates=5000",
    "samples=200,candidates=2000",
    "samples=200,candidates=1000",
    "samples=100,candidates=2000",
    "samples=100,candidates=1000",
    "samples=200,candidates=10000,coarse_samples=50,keep=1000",
    "samples=50,candidates=1000",
    "samples=100,candidates=500",
    "samples=50,candidates=500",
    "samples=50,candidates=200",
    "samples=20,candidates=500",
]  # quality.jsonl in docs/results/population: seeds 0-99 of each, 100-249 of exact and 4 more


def run_setting(pool, seeds: list[int], setting: str, args) -> list[dict]:
    """Alignment at N answers of each seed's participant under one scoring setting."""
    scoring = PopulationScoring.from_text(setting)
    learners = [
        ActiveLearner(pool, batch_size=args.batch_size, num_samples=args.samples, seed=s, device=args.device)
        for s in seeds
    ]
    users = [SimulatedUser(random_w_true(pool.dim, seed=s), beta=args.user_beta, seed=s) for s in seeds]
    start = time.perf_counter()
    while learners[0].num_answered < args.queries:
        b = min(args.batch_size, args.queries - learners[0].num_answered)
        batches = ask_together(learners, [b] * len(learners), scoring)
        for learner, user, batch in zip(learners, users, batches):
            learner.tell(batch.ids, user.answer(batch.psi))
    seconds = time.perf_counter() - start
    # the same measurement for every setting: a fresh posterior of args.samples samples
    sampler = learners[0].sampler
    drawn = sampler.sample_many(
        [learner.data() for learner in learners],
        args.samples,
        generators=[torch.Generator().manual_seed(1_000_003 + s) for s in seeds],
        inits=[None] * len(learners),
    )
    rows = []
    for s, user, samples in zip(seeds, users, drawn):
        w_hat = samples.samples.mean(0).float().cpu()
        w_true = user.w_true.float().cpu()
        alignment = float(w_hat @ w_true / (w_hat.norm() * w_true.norm()).clamp_min(1e-12))
        rows.append({"setting": scoring.text, "seed": s, "alignment": alignment, "queries": args.queries})
    print(f"{scoring.text}: {len(seeds)} seeds, {seconds:.1f} s asking", flush=True)
    return rows


def summary(rows: list[dict]) -> list[dict]:
    """Per setting: the paired cost against exact (mean, standard error, seeds), best first."""
    by = {}
    for r in rows:
        by.setdefault(r["setting"], {})[r["seed"]] = r["alignment"]
    exact = by.get("exact", {})
    out = []
    for setting, got in by.items():
        seeds = sorted(set(got) & set(exact))
        mean_alignment = sum(got.values()) / len(got)
        entry = {"setting": setting, "seeds": len(got), "mean_alignment": round(mean_alignment, 4)}
        if setting != "exact" and len(seeds) > 1:
            d = [exact[s] - got[s] for s in seeds]
            m = sum(d) / len(d)
            sd = math.sqrt(sum((x - m) ** 2 for x in d) / (len(d) - 1))
            entry.update(paired_seeds=len(seeds), cost=round(m, 4), cost_se=round(sd / math.sqrt(len(d)), 4))
        out.append(entry)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0:100", help="START:STOP (participant seeds)")
    p.add_argument("--settings", default=";".join(SETTINGS), help="';'-separated PopulationScoring texts")
    p.add_argument("--pool-size", type=int, default=50_000)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=10)
    p.add_argument("--queries", type=int, default=30, help="N, the answers at which alignment is measured")
    p.add_argument("--user-beta", type=float, default=5.0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None, help="JSON lines, appended (the summary reads all of it)")
    p.add_argument("--summary-only", action="store_true", help="print the summary of --out and stop")
    args = p.parse_args(argv)
    rows: list[dict] = []
    out = Path(args.out) if args.out else None
    if not args.summary_only:
        start, stop = (int(x) for x in args.seeds.split(":"))
        seeds = list(range(start, stop))
        args.device = torch.device(args.device)
        pool = QueryPool.sample(envs.make("lds", dim=4), args.pool_size, seed=0).to(args.device)
        for setting in args.settings.split(";"):
            new = run_setting(pool, seeds, setting.strip(), args)
            rows += new
            if out is not None:
                with out.open("a") as f:
                    f.write("".join(json.dumps(r) + "\n" for r in new))
    if out is not None and out.exists():
        rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    for entry in summary(rows):
        print(json.dumps(entry), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
