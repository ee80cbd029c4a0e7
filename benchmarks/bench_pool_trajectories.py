"""What storing raw trajectories in a pool costs, per task: bytes per trajectory and build time.

    python benchmarks/bench_pool_trajectories.py [--pairs 20] [--tasks lds driver ...]

For each task, builds the same small pool in memory without and with ``trajectories=True``
and prints one JSON line: the stored bytes per trajectory (the shared state columns and the
column map are counted once per pool, not per trajectory), the upper bound
``torchpref.pool.trajectory_bytes``, what that means for K = 50 000 independent pairs and for
``--pairs-from 1000``, and both build times (one torch thread).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from common import emit  # noqa: E402

TASKS = ["lds", "driver", "mountain_car", "arm", "lunar_lander", "swimmer", "tosser"]
NEEDS = {"arm": "pytorch_kinematics", "lunar_lander": "Box2D", "swimmer": "mujoco", "tosser": "mujoco"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=20, help="pairs of the measured pool")
    parser.add_argument("--tasks", nargs="+", default=TASKS)
    parser.add_argument("--quick", action="store_true", help="LDS and Driver, 4 pairs")
    args = parser.parse_args()
    if args.quick:
        args.pairs, args.tasks = 4, ["lds", "driver"]
    torch.set_num_threads(1)

    from torchpref import envs
    from torchpref.pool import QueryPool, trajectory_bytes

    for name in args.tasks:
        if name in NEEDS and importlib.util.find_spec(NEEDS[name]) is None:
            print(f"{name}: skipped, {NEEDS[name]} is not installed", file=sys.stderr)
            continue
        task = envs.make(name)
        start = time.perf_counter()
        QueryPool.sample(task, args.pairs, seed=0)
        plain = time.perf_counter() - start
        start = time.perf_counter()
        pool = QueryPool.sample(task, args.pairs, seed=0, trajectories=True)
        stored = time.perf_counter() - start
        raw = pool.raw_trajectories
        shared = sum(t.numel() * t.element_size() for t in (raw.constant, raw.columns))
        per = (raw.nbytes - shared) / len(raw)
        emit(
            {
                "bench": "pool_trajectories",
                "task": name,
                "steps": int(raw.varying.shape[1]),
                "state_dim": raw.state_dim,
                "stored_columns": int(raw.varying.shape[2]),
                "bytes_per_trajectory": round(per, 1),
                "bound_bytes": trajectory_bytes(task),
                "shared_bytes_once": shared,
                "k50000_pairs_mb": round(2 * 50_000 * per / 1e6, 1),
                "pairs_from_1000_mb": round(1000 * per / 1e6, 2),
                "build_seconds": round(plain, 3),
                "build_seconds_with_trajectories": round(stored, 3),
                "pairs": args.pairs,
            }
        )


if __name__ == "__main__":
    main()
