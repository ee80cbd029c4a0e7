"""Benchmark sampling many participants' posteriors together against one by one.

Problem: d = 4; each participant answers n = 50 random queries (``psi`` uniform in
[-1, 1]^4 minus the same, softmax answers, beta 1, from one fixed unit ``w``). For each P the
vectorised adaptive Metropolis draws M = 1000 samples per participant (cold starts, one
generator per participant) with ``sample_many`` (one ``[P, C, d]`` batch) and with a loop of
``sample`` calls; both give the same samples (checked). Diagnostics (ESS, R-hat) are on, as in
the learner.

Prints one JSON object per line. Usage::

    python benchmarks/bench_population_sampler.py [--participants 1,10,100,1000] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from torchpref.posterior import AdaptiveMetropolis, stack_samples


def population(P: int, n: int, d: int, seed: int = 0) -> list[tuple[torch.Tensor, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(d, generator=g)
    w /= w.norm()
    data = []
    for _ in range(P):
        psi = (torch.rand(n, d, generator=g) * 2 - 1) - (torch.rand(n, d, generator=g) * 2 - 1)
        answers = torch.where(torch.rand(n, generator=g) < torch.sigmoid(psi @ w), 1.0, -1.0)
        data.append((psi, answers))
    return data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", default="1,10,100,1000", help="comma-separated P values")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the sampler")
    parser.add_argument("--samples", type=int, default=1000, help="M per participant")
    parser.add_argument("--answers", type=int, default=50, help="n per participant")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-loop", action="store_true", help="time sample_many only")
    args = parser.parse_args()
    d, M, n = 4, args.samples, args.answers
    sampler = AdaptiveMetropolis(d, likelihood="softmax", device=args.device, num_threads=args.threads)
    sampler.sample(*population(1, n, d)[0], M, torch.Generator().manual_seed(0))  # warm the kernels
    for P in (int(p) for p in args.participants.split(",")):
        data = population(P, n, d, seed=P)
        seeds = range(1000, 1000 + P)
        t0 = time.perf_counter()
        many = sampler.sample_many(data, M, [torch.Generator().manual_seed(s) for s in seeds])
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        together = time.perf_counter() - t0
        row = {
            "P": P,
            "M": M,
            "d": d,
            "n": n,
            "device": args.device,
            "threads": sampler.num_threads,
            "torch_threads_outside": torch.get_num_threads(),
            "sample_many_s": round(together, 3),
            "sample_many_per_participant_ms": round(1000 * together / P, 2),
        }
        if not args.no_loop:
            t0 = time.perf_counter()
            one_by_one = [
                sampler.sample(psi, answers, M, torch.Generator().manual_seed(s))
                for (psi, answers), s in zip(data, seeds, strict=True)
            ]
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            loop = time.perf_counter() - t0
            diff = float((stack_samples(many) - stack_samples(one_by_one)).abs().max())
            row.update({"loop_s": round(loop, 3), "speedup": round(loop / together, 2), "max_abs_diff": diff})
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
