"""Small helpers shared by the benchmark scripts: timing and JSON output."""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable

import torch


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
