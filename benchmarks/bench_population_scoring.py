"""Population scoring benchmark: information gain of one shared pool for P participants.

For each P, one JSON line: seconds to score ``psi [K, d]`` against samples ``[P, M, d]``
together (one batched objective, ``[P, K]``) and one participant at a time (P single
objectives), the same for two-stage scoring, and the exponential-throughput floor: one
``torch.tanh`` (the transcendental information gain's fast path runs per element) over a
``K x M`` float32 tensor, in seconds per participant, measured in the same run.

    python benchmarks/bench_population_scoring.py                    # P = 1, 10, 100
    python benchmarks/bench_population_scoring.py --participants 1 10 --threads 2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit, timeit  # noqa: E402


def tanh_floor(K: int, M: int, g: torch.Generator) -> float:
    """Seconds of one in-place ``torch.tanh`` over a ``K x M`` float32 tensor (torch's threads)."""
    x = torch.randn(K, M, generator=g)
    y = torch.empty_like(x)
    return timeit(lambda: torch.tanh(x, out=y), repeats=5)["min_s"]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--participants", type=int, nargs="+", default=[1, 10, 100])
    p.add_argument("--K", type=int, default=50_000)
    p.add_argument("--M", type=int, default=1000)
    p.add_argument("--d", type=int, default=4)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--workers", type=int, default=None, help="scoring workers (default: the threads)")
    p.add_argument("--keep", type=int, default=5000, help="two-stage shortlist")
    p.add_argument("--subset", type=int, default=150, help="two-stage stage-one samples")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats (1 for P >= 50)")
    a = p.parse_args()
    if a.threads is not None:
        torch.set_num_threads(a.threads)

    from torchpref.objectives import InformationGain, two_stage_scores
    from torchpref.parallel import check_workers

    workers = check_workers(a.workers)
    K, M, d = a.K, a.M, a.d
    g = torch.Generator().manual_seed(0)
    psi = torch.randn(K, d, generator=g)

    keep, subset = a.keep, a.subset
    floor = tanh_floor(K, M, g)
    for P in a.participants:
        W = torch.nn.functional.normalize(torch.randn(P, M, d, generator=g), dim=-1)
        together = InformationGain(W, workers=workers)
        alone = [InformationGain(W[q], workers=workers) for q in range(P)]
        repeats, warmup = (a.repeats, 1) if P < 50 else (1, 0)
        alone[0](psi)  # start the workers and grow their buffers

        def gens(P=P):
            return [torch.Generator().manual_seed(q) for q in range(P)]

        def two_stage_alone(alone=alone, gens=gens):
            for q, gen in enumerate(gens()):
                two_stage_scores(alone[q], psi, keep, subset, gen)

        def two_stage_together(together=together, gens=gens):
            two_stage_scores(together, psi, keep, subset, gens())

        t_together = timeit(lambda together=together: together(psi), repeats, warmup)["min_s"]
        t_alone = timeit(lambda alone=alone: [o(psi) for o in alone], repeats, warmup)["min_s"]
        ts_together = timeit(two_stage_together, repeats, warmup)
        ts_alone = timeit(two_stage_alone, repeats, warmup)
        emit(
            {
                "bench": "population_information_gain",
                "P": P,
                "K": K,
                "M": M,
                "d": d,
                "workers": workers,
                "repeats": repeats,
                "together_s": t_together,
                "one_by_one_s": t_alone,
                "together_s_per_participant": t_together / P,
                "speedup": t_alone / t_together,
                "floor_tanh_s_per_participant": floor,
                "together_over_floor": t_together / P / floor,
                "two_stage_keep": min(keep, K),
                "two_stage_subset": min(subset, M),
                "two_stage_together_s": ts_together["min_s"],
                "two_stage_one_by_one_s": ts_alone["min_s"],
            }
        )


if __name__ == "__main__":
    main()
