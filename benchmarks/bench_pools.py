"""Pool-building benchmark: rollouts per second per task on 1 and 2 workers, K = 500 000
independent pairs for the torch tasks, 10 000 pairs (projected to 500 000) for the simulators,
and a 499 500-pair pool from --pairs-from 1000.

    python benchmarks/bench_pools.py                 # everything (tens of minutes)
    python benchmarks/bench_pools.py --quick         # small sizes
    python benchmarks/bench_pools.py --tasks driver,lds
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

TORCH_TASKS = ["lds", "driver", "mountain_car"]
SIM_TASKS = ["lunar_lander", "swimmer", "tosser", "arm"]


def build(task, size, workers, pairs_from=None, chunk=None):
    from torchpref.pool import QueryPool

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        pool = QueryPool.build(
            task,
            Path(tmp) / "pool",
            size,
            seed=0,
            pairs_from=pairs_from,
            workers=workers,
            chunk_size=chunk or 10_000,
            progress=False,
        )
        return time.perf_counter() - start, len(pool)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--tasks", default=",".join(TORCH_TASKS + SIM_TASKS))
    p.add_argument("--workers", default="1,2")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from torchpref import envs

    tasks = a.tasks.split(",")
    workers = [int(w) for w in a.workers.split(",")]
    for name in tasks:
        task = envs.make(name)
        big = name in TORCH_TASKS
        size = (20_000 if a.quick else 500_000) if big else (200 if a.quick else 10_000)
        chunk = 10_000 if big else max(size // 20, 50)
        for w in workers:
            seconds, pairs = build(task, size, w, chunk=chunk)
            emit(
                {
                    "bench": "pool independent",
                    "task": name,
                    "workers": w,
                    "pairs": pairs,
                    "seconds": seconds,
                    "rollouts_per_s": 2 * size / seconds,
                    "projected_500k_s": seconds * 500_000 / size,
                }
            )
        if not big:
            n = 100 if a.quick else 1000
            seconds, pairs = build(task, None, max(workers), pairs_from=n, chunk=max(n // 10, 10))
            emit(
                {
                    "bench": "pool pairs_from",
                    "task": name,
                    "workers": max(workers),
                    "trajectories": n,
                    "pairs": pairs,
                    "seconds": seconds,
                }
            )


if __name__ == "__main__":
    main()
