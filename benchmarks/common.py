"""Small helpers shared by the benchmark scripts: timing, JSON output, competing busy processes."""

from __future__ import annotations

import contextlib
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import torch

SPIN = "while True:\n    pass\n"


def timeit(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> dict[str, float]:
    """Median and min wall-clock seconds of ``fn`` over ``repeats`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats}


def emit(record: dict) -> None:
    """Print one JSON line, tagged with the torch thread count."""
    record = {"threads": torch.get_num_threads(), **record}
    print(json.dumps(record), flush=True)


@contextlib.contextmanager
def competitors(n: int) -> Iterator[None]:
    """``n`` busy processes (pure-Python spin loops) for the duration of the block."""
    procs = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(n)]
    try:
        time.sleep(0.5 if n else 0.0)  # let them start spinning
        yield
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()
