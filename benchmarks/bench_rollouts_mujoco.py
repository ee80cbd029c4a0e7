"""Rollouts per second of the MuJoCo tasks (Swimmer, Tosser) and of the Arm.

Swimmer and Tosser go through ``mujoco.rollout`` with ``nthread`` 1 and 2 (features included,
inputs sampled uniformly in the bounds); the Arm is batched torch (pytorch-kinematics), timed
for the features alone and for features plus a backward pass. Prints one JSON object; each
figure is the median over the repeats of ``N / seconds``.

Usage::

    python benchmarks/bench_rollouts_mujoco.py [--quick] [--threads 1] [--nthreads 1 2]
        [--rollouts 512] [--arm-rollouts 4096] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import torch  # noqa: E402

from torchpref.envs import make  # noqa: E402


def median_rate(fn: Callable[[], object], n: int, repeats: int) -> float:
    """Median of ``n / seconds`` over ``repeats`` timed calls (after no warm-up: callers warm up)."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        rates.append(n / (time.perf_counter() - start))
    return statistics.median(rates)


def bench_mujoco(name: str, n: int, nthreads: list[int], repeats: int) -> list[dict]:
    rows = []
    for nthread in nthreads:
        task = make(name, nthread=nthread)
        inputs = task.sample_inputs(n, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        task.features(inputs[: min(n, 4)])  # warm-up: model load, thread pool
        rate = median_rate(lambda task=task, inputs=inputs: task.features(inputs), n, repeats)
        rows.append({"task": name, "nthread": nthread, "N": n, "rollouts_per_s": round(rate, 1)})
    return rows


def bench_arm(n: int, repeats: int) -> list[dict]:
    task = make("arm")
    inputs = task.sample_inputs(n, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    task.features(inputs[:4])

    def forward():
        with torch.no_grad():
            task.features(inputs)

    def backward():
        x = inputs.clone().requires_grad_()
        task.features(x).sum().backward()

    return [
        {
            "task": "arm",
            "mode": "features",
            "N": n,
            "rollouts_per_s": round(median_rate(forward, n, repeats), 1),
        },
        {
            "task": "arm",
            "mode": "features+backward",
            "N": n,
            "rollouts_per_s": round(median_rate(backward, n, repeats), 1),
        },
    ]


def main() -> None:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    parser.add_argument("--quick", action="store_true", help="N = 32 (MuJoCo) / 256 (Arm), 1 repeat")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--nthreads", type=int, nargs="+", default=[1, 2], help="mujoco.rollout threads")
    parser.add_argument("--rollouts", type=int, default=None, help="N for Swimmer and Tosser (default 512)")
    parser.add_argument("--arm-rollouts", type=int, default=None, help="N for the Arm (default 4096)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per case (default 3)")
    parser.add_argument("--tasks", nargs="+", default=["swimmer", "tosser", "arm"], help="which tasks")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n = args.rollouts or (32 if args.quick else 512)
    n_arm = args.arm_rollouts or (256 if args.quick else 4096)
    repeats = args.repeats or (1 if args.quick else 3)

    results: list[dict] = []
    for name in args.tasks:
        if name == "arm":
            results += bench_arm(n_arm, repeats)
        else:
            results += bench_mujoco(name, n, args.nthreads, repeats)

    import mujoco

    print(
        json.dumps(
            {
                "benchmark": "rollouts_mujoco",
                "torch": torch.__version__,
                "torch_threads": torch.get_num_threads(),
                "mujoco": mujoco.__version__,
                "cpu_count": os.cpu_count(),
                "machine": platform.processor() or platform.machine(),
                "repeats": repeats,
                "quick": args.quick,
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
