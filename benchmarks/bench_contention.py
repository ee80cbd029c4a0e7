"""Speed when the CPU is shared: the same timings idle and with 1 or 2 busy competitors.

For each torch thread count (1 and 2) and each load (0, 1 and 2 competing processes, each a
pure-Python spin loop that this script starts and stops), it times, as the learner makes them:

- ``score_vr``: exact paper volume removal of K = 500 000 queries with M = 1000 fresh
  samples (a new objective per call, as each batch makes one), single calls;
- ``score_vr_repeat``: the same objective called again (warmed-up repeats);
- ``score_ig``: exact information gain on the same pool, fresh samples;
- ``floor``: a chunked matmul plus one in-place exp over the same K x M products;
- ``batch``: one whole batch at K = 50 000 (sample the posterior after 10 new answers, score by
  paper volume removal, select ten queries by successive elimination);
- ``sample``: drawing M = 1000 posterior samples (vectorised adaptive Metropolis, cold
  start, 50 answers).

Every figure is the median of ``--calls`` single calls (and their maximum). The output is one
JSON line per measurement and a table; ``--json FILE`` also writes them all to a file. Run it
against another checkout with ``PYTHONPATH=that/checkout`` to compare before and after.

    python benchmarks/bench_contention.py --json contention.json
    python benchmarks/bench_contention.py --quick
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import competitors  # noqa: E402


def single_calls(make: Callable[[], Callable[[], object]], calls: int) -> dict[str, float]:
    """Median and max of ``calls`` single calls, each on a fresh callable from ``make``."""
    times = []
    for _ in range(calls):
        fn = make()
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"median_s": statistics.median(times), "max_s": max(times), "calls": calls}


def unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def measurements(K: int, K_batch: int, M: int, d: int, quick: bool):
    from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
    from torchpref.objectives import InformationGain, VolumeRemoval
    from torchpref.posterior import make_sampler

    task = envs.make("lds", dim=d)
    pool = QueryPool.sample(task, K, seed=0)
    small = QueryPool.sample(task, K_batch, seed=1)
    psi = pool.psi
    g = torch.Generator().manual_seed(0)
    centre = unit(torch.randn(d, generator=g))

    def fresh_samples() -> torch.Tensor:  # a posterior-like cloud, new each call
        return unit(centre + 0.7 * torch.randn(M, d, generator=g))

    def vr():
        objective = VolumeRemoval(fresh_samples())
        return lambda: objective(psi)

    warm = VolumeRemoval(fresh_samples())
    warm(psi)

    def ig():
        objective = InformationGain(fresh_samples())
        return lambda: objective(psi)

    def floor():
        W = fresh_samples().T.contiguous()
        buf = torch.empty(256, M)

        def run():
            for part in psi.split(256):
                out = buf[: part.shape[0]]
                torch.mm(part, W, out=out)
                out.exp_()

        return run

    user = SimulatedUser(centre, kind="softmax", seed=0)
    learner = ActiveLearner(
        small, objective="volume_removal", batch_size=10, num_samples=M, w_true=centre, seed=0
    )
    for _ in range(3):  # a posterior with some answers, and warm sampler state
        b = learner.ask()
        learner.tell(b.ids, user.answer(b.psi))

    def batch():
        def run():
            b = learner.ask()  # samples the posterior after the new answers, scores, selects
            learner.tell(b.ids, user.answer(b.psi))

        return run

    data_psi = small.psi[:50]
    data_answers = user.answer(data_psi)

    def sample():
        sampler = make_sampler("adaptive_metropolis", d)
        gen = torch.Generator().manual_seed(int(torch.randint(0, 2**31, (1,), generator=g)))
        return lambda: sampler.sample(data_psi, data_answers, M, generator=gen)

    return {
        "floor": floor,
        "score_vr": vr,
        "score_vr_repeat": lambda: lambda: warm(psi),
        "score_ig": ig,
        "batch": batch,
        "sample": sample,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", default="1,2", help="torch thread counts to try")
    p.add_argument("--loads", default="0,1,2", help="numbers of competing busy processes")
    p.add_argument("--calls", type=int, default=5, help="single calls per measurement")
    p.add_argument("--K", type=int, default=500_000)
    p.add_argument("--K-batch", type=int, default=50_000)
    p.add_argument("--M", type=int, default=1000)
    p.add_argument("--d", type=int, default=4)
    p.add_argument("--quick", action="store_true", help="small sizes, one call each")
    p.add_argument("--json", default=None, help="also write all records to this file")
    a = p.parse_args()
    if a.quick:
        a.K, a.K_batch, a.calls = 20_000, 5_000, 1
    rows = []
    for threads in [int(t) for t in a.threads.split(",")]:
        torch.set_num_threads(threads)
        tasks = measurements(a.K, a.K_batch, a.M, a.d, a.quick)
        for load in [int(n) for n in a.loads.split(",")]:
            with competitors(load):
                for name, make in tasks.items():
                    record = {"bench": name, "threads": threads, "competitors": load, "K": a.K}
                    if name == "batch":
                        record["K"] = a.K_batch
                    record.update(single_calls(make, a.calls))
                    rows.append(record)
                    print(json.dumps(record), flush=True)
    idle = {(r["bench"], r["threads"]): r["median_s"] for r in rows if r["competitors"] == 0}
    print("\nbench            threads  idle_s   1 busy (x idle)   2 busy (x idle)")
    for (name, threads), base in idle.items():
        cells = []
        for load in (1, 2):
            hit = [r for r in rows if (r["bench"], r["threads"], r["competitors"]) == (name, threads, load)]
            seconds = hit[0]["median_s"] if hit else None
            cells.append(f"{seconds:7.3f} ({seconds / base:4.1f}x)" if hit else " " * 15)
        print(f"{name:16s} {threads:7d}  {base:6.3f}   {cells[0]}   {cells[1]}")
    fastest = min(v for (name, _), v in idle.items() if name == "floor")
    for threads in sorted({t for _, t in idle}):
        if ("floor", threads) in idle and ("score_vr", threads) in idle:
            vr, ig, fl = idle[("score_vr", threads)], idle[("score_ig", threads)], idle[("floor", threads)]
            print(
                f"threads {threads}: volume removal / floor = {vr / fl:.2f}"
                f" (/ the fastest floor {vr / fastest:.2f}),"
                f" information gain / volume removal = {ig / vr:.2f}"
            )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
