"""Scoring benchmark: exact objectives on K candidates with M samples, the exp floor, the
two-stage mode's agreement with exact scoring, and one full batch iteration.

    python benchmarks/bench_scoring.py --threads 2
    python benchmarks/bench_scoring.py --quick
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit, timeit  # noqa: E402


def unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--K", type=int, default=500_000)
    p.add_argument("--M", type=int, default=1000)
    p.add_argument("--d", type=int, default=4)
    p.add_argument("--agreement-batches", type=int, default=100)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    K, M, d = (50_000, 1000, a.d) if a.quick else (a.K, a.M, a.d)

    from torchpref import QueryPool, envs, selectors
    from torchpref.objectives import InformationGain, VolumeRemoval, two_stage_scores
    from torchpref.posterior import make_sampler
    from torchpref.users import SimulatedUser, random_w_true

    g = torch.Generator().manual_seed(0)
    task = envs.make("lds", dim=d)
    pool = QueryPool.sample(task, K, seed=0)
    W = unit(torch.randn(M, d, generator=g))

    # the floor: one exp over the K x M products, in cache-sized chunks, in place
    buf = torch.empty(256, M)

    def exp_floor():
        for part in pool.psi.split(256):
            out = buf[: part.shape[0]]
            torch.mm(part, W.T, out=out)
            out.exp_()

    emit({"bench": "exp_floor (matmul + in-place exp)", "K": K, "M": M, "d": d, **timeit(exp_floor, 3)})
    for name, obj in [
        ("volume_removal_paper", VolumeRemoval(W)),
        ("volume_removal_softmax", VolumeRemoval(W, likelihood="softmax")),
        ("information_gain", InformationGain(W)),
    ]:
        emit({"bench": f"score {name}", "K": K, "M": M, "d": d, **timeit(lambda o=obj: o(pool.psi), 3)})

    # two-stage scoring: agreement of the top B with exact scoring on real posteriors
    sampler = make_sampler("adaptive_metropolis", d, likelihood="paper")
    B = 200
    same, n_batches, t_exact, t_two = 0, 0, 0.0, 0.0
    batches = 10 if a.quick else a.agreement_batches
    for b in range(batches):
        user = SimulatedUser(random_w_true(d, b), seed=b)
        n = 10 + (b * 19) % 200  # answers: spread over 10..200
        psi = pool.psi[torch.randperm(K, generator=g)[:n]]
        samples = sampler.sample(psi, user.answer(psi), M, generator=torch.Generator().manual_seed(b)).samples
        obj = VolumeRemoval(samples)
        start = time.perf_counter()
        exact = obj(pool.psi)
        t_exact += time.perf_counter() - start
        start = time.perf_counter()
        approx, _ = two_stage_scores(
            obj, pool.psi, keep=max(50 * B, K // 10), subset=150, generator=torch.Generator().manual_seed(b)
        )
        t_two += time.perf_counter() - start
        top_exact = set(torch.topk(exact, B).indices.tolist())
        top_two = set(torch.topk(approx, B).indices.tolist())
        same += top_exact == top_two
        n_batches += 1
    emit(
        {
            "bench": "two_stage vs exact (top B identical)",
            "K": K,
            "M": M,
            "B": B,
            "batches": n_batches,
            "identical_share": same / n_batches,
            "exact_s_mean": t_exact / n_batches,
            "two_stage_s_mean": t_two / n_batches,
        }
    )

    # one full batch iteration after 50 answers: sample, score, select
    user = SimulatedUser(random_w_true(d, 0), seed=0)
    psi50 = pool.psi[:50]
    ans50 = user.answer(psi50)

    def iteration():
        s = sampler.sample(psi50, ans50, M, generator=torch.Generator().manual_seed(1)).samples
        values = VolumeRemoval(s)(pool.psi)
        return selectors.select("successive_elimination", pool.psi, values, 10)

    t_sample = timeit(lambda: sampler.sample(psi50, ans50, M, generator=torch.Generator().manual_seed(1)), 3)
    emit(
        {
            "bench": "full batch iteration (AM sample + exact score + successive elimination)",
            "K": K,
            "M": M,
            "answers": 50,
            **timeit(iteration, 3),
            "of_which_sample_median_s": t_sample["median_s"],
        }
    )


if __name__ == "__main__":
    main()
