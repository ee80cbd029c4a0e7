"""Benchmark the posterior samplers: time to draw M posterior samples, with diagnostics.

Problem: d = 4, psi = phi_A - phi_B with phi uniform in [-1, 1]^4, answers from a softmax user
(beta 1) with a random unit w_true (fixed seed). For n = 50 and n = 200 answers each sampler
draws M = 1000 samples; the vectorised adaptive Metropolis is timed from a cold start and
warm-started (primed with the first n - 10 answers, as in the learning loop) and compared with
a long single chain (its mean of the normalised samples, with the Monte-Carlo standard error of
the difference from both samples' ESS).

Prints one JSON object per line. Usage::

    python benchmarks/bench_samplers.py [--threads 1] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import torch

from torchpref.posterior import AdaptiveMetropolisChain, make_sampler


def problem(n: int, d: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    w_true = torch.randn(d, generator=g)
    w_true /= w_true.norm()
    psi = (torch.rand(n, d, generator=g) * 2 - 1) - (torch.rand(n, d, generator=g) * 2 - 1)
    answers = torch.where(torch.rand(n, generator=g) < torch.sigmoid(psi @ w_true), 1.0, -1.0)
    return psi, answers


def timed(sampler, psi, answers, M: int, seed: int, init=None):
    t0 = time.perf_counter()
    out = sampler.sample(psi, answers, M, torch.Generator().manual_seed(seed), init=init)
    return time.perf_counter() - t0, out


def rounded(diag: dict[str, float]) -> dict[str, float]:
    return {k: (round(v, 4) if math.isfinite(v) else None) for k, v in diag.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (samplers use them)")
    parser.add_argument("--quick", action="store_true", help="small sizes for a smoke run")
    parser.add_argument("--repeats", type=int, default=3, help="timings per vectorised-AM case (median)")
    parser.add_argument("--likelihoods", default="paper,softmax", help="for the vectorised AM")
    parser.add_argument("--skip", default="", help="comma-separated samplers to skip (e.g. nuts)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    d = 4
    M = 200 if args.quick else 1000
    long_M, long_thin = (2000, 10) if args.quick else (10000, 10)
    ns = [50, 200]
    skip = set(filter(None, args.skip.split(",")))
    likelihoods = args.likelihoods.split(",")
    base = {"d": d, "M": M, "threads": torch.get_num_threads(), "quick": args.quick}
    print(json.dumps({"torch": torch.__version__, **base}), flush=True)

    psi_all, answers_all = problem(max(ns), d)
    for lik in likelihoods:
        for n in ns:
            psi, answers = psi_all[:n], answers_all[:n]
            t_long, long = timed(
                AdaptiveMetropolisChain(d, lik, burn_in=5000, thin=long_thin, num_threads=None),
                psi,
                answers,
                long_M,
                123,
            )
            long_mean, long_var = long.samples.mean(0), long.samples.var(0)
            record = {"sampler": "long_chain", "likelihood": lik, "n": n, "M": long_M, "seconds": t_long}
            print(json.dumps({**base, **record, "diagnostics": rounded(long.diagnostics)}), flush=True)

            if "adaptive_metropolis" not in skip:
                for start in ("cold", "warm"):
                    times, out = [], None
                    for rep in range(args.repeats):
                        sampler = make_sampler("adaptive_metropolis", d, lik, num_threads=None)
                        init = None
                        if start == "warm":  # the previous batch's state, ten answers ago
                            init = sampler.sample(
                                psi[:-10], answers[:-10], M, torch.Generator().manual_seed(1000 + rep)
                            ).state
                        t, out = timed(sampler, psi, answers, M, rep, init=init)
                        times.append(t)
                    diff = (out.samples.mean(0) - long_mean).abs()
                    se = (long_var * (1 / out.diagnostics["ess"] + 1 / long.diagnostics["ess"])).sqrt()
                    record = {
                        "sampler": "adaptive_metropolis",
                        "start": start,
                        "likelihood": lik,
                        "n": n,
                        "seconds": statistics.median(times),
                        "seconds_all": [round(t, 4) for t in times],
                        "r_hat": out.diagnostics["r_hat"],
                        "mean_abs_diff_vs_long_chain": float(diff.max()),
                        "max_z_vs_long_chain": float((diff / se).max()),
                    }
                    print(json.dumps({**base, **record, "diagnostics": rounded(out.diagnostics)}), flush=True)

            if lik != likelihoods[0]:
                continue  # the slow samplers run on the first likelihood only
            for name, options in [
                ("adaptive_metropolis_chain", {}),
                ("nuts", {"warmup": 100} if args.quick else {}),
            ]:
                if name in skip:
                    continue
                t, out = timed(make_sampler(name, d, lik, num_threads=None, **options), psi, answers, M, 0)
                diff = (out.samples.mean(0) - long_mean).abs()
                record = {
                    "sampler": name,
                    "likelihood": lik,
                    "n": n,
                    "seconds": t,
                    "mean_abs_diff_vs_long_chain": float(diff.max()),
                }
                print(json.dumps({**base, **record, "diagnostics": rounded(out.diagnostics)}), flush=True)


if __name__ == "__main__":
    main()
