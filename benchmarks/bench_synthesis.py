"""Non-batch synthesis on every task: the default path against the paper-style one, same samples.

For each task and each of ``--queries`` posteriors (``5 + q`` simulated answers to random pool
queries, resampled as in ``bench_nonbatch.py``), both paths synthesise one query for the same
objective: the default (``gradient="auto"``: autograd where it is cheap, else the features
surrogate) and the paper's (``gradient="finite_difference"``: SciPy's L-BFGS-B with forward
differences). Printed per task: seconds per query of each (median over queries; the default's
first call includes fitting its surrogate, reported apart), the speed-up, and the median ratio of
objective values default / paper-style on the same samples.

    python benchmarks/bench_synthesis.py                      # five tasks, 20 queries each
    python benchmarks/bench_synthesis.py --tasks tosser --queries 5
    python benchmarks/bench_synthesis.py --quick              # tiny: one MountainCar query, capped
    python benchmarks/bench_synthesis.py --busy 1             # with one competing busy process
    python benchmarks/bench_synthesis.py --tasks lunar_lander --rows rows.jsonl   # resumable

With ``--rows FILE`` every query's figures are appended to FILE (JSON lines) as soon as both paths
have run it, queries already in FILE are not run again, and the summary is computed over all of
FILE's queries below ``--queries``: a long comparison can be stopped and resumed, or split over
processes with ``--only A:B``. A row's ``first_in_process`` marks the default's first call in its
process, which includes fitting the surrogate; the default's median leaves those rows out.
Each row has wall seconds and ``cpu_seconds`` (this process's CPU time: with one torch thread,
unaffected by a pause of the process or by other work on the machine).

Pools are the ones ``torchpref reproduce query-times`` uses (50 000 pairs; the simulators'
are pairs of 317 trajectories), from the torchpref cache (built the first time).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_nonbatch import make_objective, posterior_samples  # noqa: E402
from common import competitors, emit  # noqa: E402

POOLS = {  # task -> (pool_size, pairs_from), as in torchpref/reproduce/configs/query_times.toml
    "driver": (50_000, None),
    "lunar_lander": (50_000, 317),
    "mountain_car": (50_000, None),
    "swimmer": (50_000, 317),
    "tosser": (50_000, 317),
}


def read_rows(path: Path, task: str, objective: str, M: int, quick: bool) -> dict[int, dict]:
    """The queries already in ``path`` for this task and setting, by query index."""
    if not path.exists():
        return {}
    rows = (json.loads(line) for line in path.read_text().splitlines() if line.strip())
    same = (task, objective, M, quick)
    return {r["query"]: r for r in rows if (r["task"], r["objective"], r["M"], r["quick"]) == same}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", default=",".join(POOLS))
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--M", type=int, default=1000)
    objectives = ["volume_removal_paper", "volume_removal_softmax", "information_gain"]
    p.add_argument("--objective", default="volume_removal_paper", choices=objectives)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--busy", type=int, default=0, help="competing busy processes")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--no-paper", action="store_true", help="time the default path only")
    p.add_argument("--rows", type=Path, help="JSON lines of per-query figures: appended, resumed")
    p.add_argument("--only", help="A:B: run queries A to B-1 only (with --rows, to split a run)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    paper_caps = {}
    if a.quick:  # the MountainCar twin simulates fast; the paper-style search gets tiny caps
        a.tasks, a.queries, a.M = "mountain_car", 1, 100
        paper_caps = {"num_starts": 1, "pool_starts": 1, "max_iter": 2}

    from torchpref.experiment import open_pool, run_settings
    from torchpref.optim import synthesize_query

    with competitors(a.busy):
        for name in a.tasks.split(","):
            size, pairs_from = POOLS[name]
            if a.quick:
                size = 500
            opened = open_pool(run_settings(task=name, pool_size=size, pairs_from=pairs_from, pool_seed=0))
            pool, task = opened.pool, opened.task
            done = read_rows(a.rows, name, a.objective, a.M, a.quick) if a.rows else {}
            first, stop = (int(x) for x in a.only.split(":")) if a.only else (0, a.queries)
            first_default_call = True
            gradients = ("auto",) if a.no_paper else ("auto", "finite_difference")
            for q in range(first, min(stop, a.queries)):
                if q in done and all(g in done[q] for g in gradients):  # a --no-paper row lacks one
                    continue
                g = torch.Generator().manual_seed(q)
                objective = make_objective(a.objective, posterior_samples(pool, a.M, 5 + q, g))
                row = {}
                for gradient in gradients:
                    start, cpu = time.perf_counter(), time.process_time()
                    g = torch.Generator().manual_seed(q)
                    caps = paper_caps if gradient == "finite_difference" else {}
                    result = synthesize_query(
                        task, objective, pool=pool, gradient=gradient, generator=g, **caps
                    )
                    row[gradient] = (result, time.perf_counter() - start, time.process_time() - cpu)
                figures = {
                    "task": name,
                    "objective": a.objective,
                    "M": a.M,
                    "quick": a.quick,
                    "query": q,
                    "first_in_process": first_default_call,
                    "load": os.getloadavg()[0],
                }
                first_default_call = False
                for gradient, (result, seconds, cpu_seconds) in row.items():
                    figures[gradient] = {
                        "value": result.value,
                        "pool_value": result.pool_value,
                        "seconds": seconds,
                        "cpu_seconds": cpu_seconds,
                        "gradient": result.gradient,
                        "source": result.source,
                    }
                done[q] = figures
                if a.rows:
                    with a.rows.open("a") as f:
                        f.write(json.dumps(figures) + "\n")
                print(  # per query, so that a long run that is stopped still says what it measured
                    f"{name} query {q}: "
                    + ", ".join(f"{k} {r.value:.6g} in {s:.1f} s" for k, (r, s, _) in row.items()),
                    file=sys.stderr,
                    flush=True,
                )
            rows = [done[q] for q in sorted(done) if q < a.queries]
            if not rows:
                continue
            default = [r["auto"] for r in rows]
            timed = [r["auto"]["seconds"] for r in rows if not r["first_in_process"]]
            record = {
                "bench": "non-batch synthesis: default vs paper-style",
                "task": name,
                "K": len(pool),
                "M": a.M,
                "objective": a.objective,
                "queries": len(rows),
                "busy": a.busy,
                "load": [min(r["load"] for r in rows), max(r["load"] for r in rows)],
                "default_gradient": default[0]["gradient"],
                "default_first_s": [round(r["auto"]["seconds"], 3) for r in rows if r["first_in_process"]],
                "default_median_s": round(statistics.median(timed or [d["seconds"] for d in default]), 3),
                "default_mean_value": statistics.fmean(d["value"] for d in default),
                "default_sources": sorted({d["source"] for d in default}),
            }
            paper = [r["finite_difference"] for r in rows if "finite_difference" in r]
            if paper and len(paper) == len(rows):
                ratios = [
                    r["auto"]["value"] / r["finite_difference"]["value"]
                    for r in rows
                    if r["finite_difference"]["value"] > 0
                ]
                paper_s = statistics.median(f["seconds"] for f in paper)
                record.update(
                    paper_median_s=round(paper_s, 3),
                    speedup=round(paper_s / record["default_median_s"], 1),
                    value_ratio_median=round(statistics.median(ratios), 4),
                    value_ratio_min=round(min(ratios), 4),
                    paper_mean_value=statistics.fmean(f["value"] for f in paper),
                    pool_mean_value=statistics.fmean(f["pool_value"] for f in paper),
                )
            emit(record)


if __name__ == "__main__":
    main()
