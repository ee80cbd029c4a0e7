"""Rollouts per second on one worker (one process): Driver, the MountainCar torch twin,
Gymnasium's MountainCar, LunarLander; and the time to compute features for 1 000 000 rollouts
(= 500 000 query pairs) for Driver and the MountainCar twin, in chunks.

Usage::

    python benchmarks/bench_rollouts_torch_gym.py            # full size (minutes)
    python benchmarks/bench_rollouts_torch_gym.py --quick    # seconds; the 1M figures are projected
    python benchmarks/bench_rollouts_torch_gym.py --threads 2 --out bench.json

Prints one JSON object (and writes it to ``--out`` if given).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import torch  # noqa: E402

from torchpref.envs import make  # noqa: E402


def rate(task, num: int, seed: int, repeats: int) -> dict:
    """Best-of-``repeats`` rollouts per second of ``task.features`` on ``num`` random inputs."""
    inputs = task.sample_inputs(num, generator=torch.Generator().manual_seed(seed))
    task.features(inputs[: min(num, 4)])  # warm-up: imports, environment creation
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        with torch.inference_mode():
            task.features(inputs)
        times.append(time.perf_counter() - start)
    best = min(times)
    return {"rollouts": num, "seconds": round(best, 4), "rollouts_per_s": round(num / best, 1)}


def million(task, total: int, chunk: int, chunks_run: int, seed: int) -> dict:
    """Time to compute features for ``total`` rollouts, ``chunk`` at a time.

    Runs ``chunks_run`` chunks (all of them for the full benchmark) and projects to ``total``.
    """
    generator = torch.Generator().manual_seed(seed)
    task.features(task.sample_inputs(4, generator=generator))
    needed = -(-total // chunk)
    chunks_run = min(chunks_run, needed)
    seconds = 0.0
    for _ in range(chunks_run):
        inputs = task.sample_inputs(chunk, generator=generator)  # sampling is not timed
        start = time.perf_counter()
        with torch.inference_mode():
            phi = task.features(inputs)
        seconds += time.perf_counter() - start
        del phi, inputs
    done = chunks_run * chunk
    return {
        "total_rollouts": total,
        "chunk": chunk,
        "rollouts_run": done,
        "seconds_run": round(seconds, 3),
        "projected": done < total,
        "seconds_for_total": round(seconds * total / done, 2),
        "rollouts_per_s": round(done / seconds, 1),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes; the 1M figures are projected")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--total", type=int, default=1_000_000, help="rollouts for the features timing")
    parser.add_argument("--chunk", type=int, default=50_000, help="rollouts per features call")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.threads < 1 or args.chunk < 1 or args.total < 1:
        parser.error("--threads, --chunk and --total must be positive")
    torch.set_num_threads(args.threads)

    if args.quick:
        sizes = {"batched": 2_000, "gym": 20, "repeats": 1, "chunks": 1, "chunk": args.chunk}
    else:
        sizes = {"batched": 20_000, "gym": 300, "repeats": 3, "chunks": 10**9, "chunk": args.chunk}

    import gymnasium

    results: dict = {
        "benchmark": "rollouts_torch_gym",
        "quick": args.quick,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "workers": 1,
        "rollouts_per_s": {},
        "features_1m": {},
    }
    cases = {
        "driver": (make("driver"), sizes["batched"]),
        "mountain_car_torch": (make("mountain_car", backend="torch"), sizes["batched"]),
        "mountain_car_gymnasium": (make("mountain_car", backend="gymnasium"), sizes["gym"]),
        "lunar_lander": (make("lunar_lander"), sizes["gym"]),
    }
    for key, (task, num) in cases.items():
        results["rollouts_per_s"][key] = rate(task, num, args.seed, sizes["repeats"])
        print(f"{key}: {results['rollouts_per_s'][key]['rollouts_per_s']} rollouts/s", file=sys.stderr)
    for key in ("driver", "mountain_car_torch"):
        task = cases[key][0]
        results["features_1m"][key] = million(task, args.total, sizes["chunk"], sizes["chunks"], args.seed)
        seconds = results["features_1m"][key]["seconds_for_total"]
        print(f"{key}: {seconds} s for {args.total} rollouts", file=sys.stderr)
    text = json.dumps(results, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return results


if __name__ == "__main__":
    main()
