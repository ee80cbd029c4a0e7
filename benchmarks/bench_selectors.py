"""Time every selector on a K = 50 000 pool with B = 200, b = 10 (d = 4 and d = 6).

Prints one JSON object with the torch thread count. psi is uniform in ``[-1, 1]^d``, values
uniform in ``[0, 1]``. Per selector and d:

- ``total_ms``: the whole ``select(method, psi [K, d], values [K], b, prefilter=B)`` call,
  i.e. *including* the input checks over the K pool and the top-B topk shortlist;
- ``selector_ms``: the same call on the B = 200 shortlisted queries alone (a K = B pool),
  i.e. the selector's own work, *excluding* the K-sized checks and the topk;
- ``shortlist_ms`` (one per d): the checks plus the top-B shortlist alone.

Times are medians (and minima) over ``--repeats`` rounds; every round runs every case once,
interleaved, so that load from other processes spreads over all cases alike.

Usage::

    python benchmarks/bench_selectors.py [--threads 1] [--quick] [--repeats 31]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable

import torch

from torchpref.selectors import SELECTORS, select
from torchpref.selectors.base import shortlist


def time_interleaved(cases: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    for fn in cases.values():  # warm-up
        fn()
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            start = time.perf_counter()
            fn()
            times[name].append(1e3 * (time.perf_counter() - start))
    return times


def main() -> None:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--quick", action="store_true", help="K = 5000 and 5 rounds (a smoke run)")
    parser.add_argument("--repeats", type=int, default=None, help="timed rounds (default 31)")
    parser.add_argument("--pool", type=int, default=None, help="K, the pool size (default 50 000)")
    parser.add_argument("--dims", type=int, nargs="+", default=[4, 6], help="feature dimensions d")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    K = args.pool or (5_000 if args.quick else 50_000)
    repeats = args.repeats or (5 if args.quick else 31)
    b, B = 10, 200

    results: dict[str, dict] = {}
    for d in args.dims:
        g = torch.Generator().manual_seed(d)
        psi = torch.rand(K, d, generator=g) * 2 - 1
        values = torch.rand(K, generator=g)
        top = shortlist(psi, values, b, B).index
        psi_top, values_top = psi[top].contiguous(), values[top].contiguous()

        cases: dict[str, Callable[[], object]] = {
            "shortlist": lambda psi=psi, values=values: shortlist(psi, values, b, B)
        }
        for method in SELECTORS.names():
            cases[f"{method}/total"] = lambda m=method, p=psi, v=values: select(
                m, p, v, b, prefilter=B, generator=torch.Generator().manual_seed(0)
            )
            cases[f"{method}/selector"] = lambda m=method, p=psi_top, v=values_top: select(
                m, p, v, b, prefilter=B, generator=torch.Generator().manual_seed(0)
            )
        times = time_interleaved(cases, repeats)

        def med(name: str, times=times) -> float:
            return round(statistics.median(times[name]), 3)

        def low(name: str, times=times) -> float:
            return round(min(times[name]), 3)

        per_d: dict[str, object] = {"shortlist_ms": med("shortlist"), "shortlist_min_ms": low("shortlist")}
        for method in SELECTORS.names():
            per_d[method] = {
                "total_ms": med(f"{method}/total"),
                "selector_ms": med(f"{method}/selector"),
                "total_min_ms": low(f"{method}/total"),
                "selector_min_ms": low(f"{method}/selector"),
            }
        results[f"d={d}"] = per_d

    print(
        json.dumps(
            {
                "benchmark": "selectors",
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "machine": platform.processor() or platform.machine(),
                "K": K,
                "B": B,
                "b": b,
                "repeats": repeats,
                "timing": (
                    "wall-clock ms, median (and min) over interleaved rounds; total_ms includes the "
                    "K-pool checks and the top-B topk, selector_ms runs on the B shortlisted queries only"
                ),
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
