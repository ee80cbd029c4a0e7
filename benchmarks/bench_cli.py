"""The command line's quick answers and its pool-build estimate, measured.

Prints one JSON line per figure: the wall-clock time of ``torchpref --version``, ``--help``,
``run --help`` and an argument error in a fresh process (median of ``--repeats``), and for LDS
pools of a few sizes the estimate ``run`` makes before building (simulation alone, and with
writing and hashing) beside the real build's time.

    python benchmarks/bench_cli.py
    python benchmarks/bench_cli.py --quick
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

COMMANDS = [["--version"], ["--help"], ["run", "--help"], ["run", "--queris", "20"]]


def fresh_process_seconds(args: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "torchpref.cli", *args], capture_output=True, timeout=120)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="fewer repeats, smaller pools")
    a = p.parse_args()
    torch.set_num_threads(1)
    repeats = 2 if a.quick else a.repeats
    for args in COMMANDS:
        emit({"bench": "cli_fresh_process", "command": "torchpref " + " ".join(args),
              "median_s": fresh_process_seconds(args, repeats), "repeats": repeats})  # fmt: skip

    from torchpref import envs
    from torchpref.cli import preflight
    from torchpref.pool import QueryPool, estimate_build_seconds

    task = envs.make("lds", dim=4)
    for size in (20_000, 200_000) if a.quick else (50_000, 500_000, 2_000_000):
        simulate = estimate_build_seconds(task, size)
        estimate = preflight.build_seconds(task, size)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            QueryPool.build(task, Path(tmp) / "pool", size, 0, progress=False)
            real = time.perf_counter() - start
        emit({"bench": "build_estimate", "task": "lds", "K": size, "simulation_estimate_s": simulate,
              "estimate_s": estimate, "build_s": real})  # fmt: skip


if __name__ == "__main__":
    main()
