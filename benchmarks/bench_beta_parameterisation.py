"""How to sample (w, beta): chains on (z, log beta) against chains on v = beta w directly.

    python benchmarks/bench_beta_parameterisation.py [--answers 100] [--seeds 5]

Both run the same vectorised random-walk Metropolis (100 chains, the proposal covariance
adapted on the pooled chains during a warm-up of 300 steps, then 1000 kept samples at thinning
30, as ``AdaptiveMetropolis``'s defaults), on the same posterior: Bradley-Terry answers of a
Driver pool's queries, ``w`` uniform on the sphere and ``log beta ~ Normal(log(3 beta_ref), 1.5)``.
In ``v`` coordinates the prior density carries the Jacobian of polar coordinates,
``p(v) = p(beta) p(w) / beta^(d - 1)``. Users: the oracle (beta grows without bound, the hard
case) and a softmax user agreeing 85% with it. Printed per (user, coordinates): acceptance, the
effective sample size of log beta and of the direction's first coordinate (Pyro's, over the
chains), and the posterior mean of log beta against a long reference chain (10x the steps).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(__file__))
from common import emit  # noqa: E402


def log_target_factory(rows: torch.Tensor, mu: float, sigma: float, d: int, coords: str):
    """Log posterior of chain states ``X [C, D]`` in ``coords`` ("zlog": (z, log beta); "v")."""

    def loglik(v):
        return torch.nn.functional.logsigmoid(v @ rows.T).sum(-1)

    if coords == "zlog":

        def target(X):
            z, lam = X[:, :d], X[:, d]
            sq = z.square().sum(-1)
            v = z / sq.sqrt()[:, None] * lam.exp()[:, None]
            return loglik(v) - 0.5 * sq - 0.5 * ((lam - mu) / sigma) ** 2

        return target

    def target(X):  # v in R^d: log p(beta) - (d - 1) log beta, with log p(beta) of a log-normal
        r = X.norm(dim=-1)
        lam = r.log()
        return loglik(X) - 0.5 * ((lam - mu) / sigma) ** 2 - lam - (d - 1) * lam

    return target


def run_chains(target, x, steps_warm: int, kept: int, thin: int, gen) -> tuple[torch.Tensor, float]:
    """Adaptive random-walk Metropolis from ``x [C, D]``; returns ``[C, T, D]`` kept states and acceptance."""
    C, D = x.shape
    lp = target(x)
    L = torch.linalg.cholesky(torch.cov(x.T) * 2.4**2 / D + 1e-6 * torch.eye(D, dtype=x.dtype))
    visited, out, acc_total, acc_steps = [], [], 0.0, 0
    for t in range(steps_warm + kept * thin):
        prop = x + torch.randn(C, D, generator=gen, dtype=x.dtype) @ L.T
        lp_prop = target(prop)
        acc = torch.rand(C, generator=gen, dtype=x.dtype).log() < lp_prop - lp
        x = torch.where(acc[:, None], prop, x)
        lp = torch.where(acc, lp_prop, lp)
        if t < steps_warm:
            visited.append(x)
            if (t + 1) % 20 == 0:
                pooled = torch.cat(visited)
                L = torch.linalg.cholesky(
                    torch.cov(pooled.T) * 2.4**2 / D + 1e-6 * torch.eye(D, dtype=x.dtype)
                )
                visited = []
        else:
            acc_total += float(acc.double().mean())
            acc_steps += 1
            if (t - steps_warm + 1) % thin == 0:
                out.append(x)
    return torch.stack(out, 1), acc_total / acc_steps


def summaries(chains: torch.Tensor, d: int, coords: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``[C, T]`` log beta and the direction's first coordinate of kept states."""
    if coords == "zlog":
        z, lam = chains[..., :d], chains[..., d]
    else:
        z, lam = chains, chains.norm(dim=-1).log()
    return lam, z[..., 0] / z.norm(dim=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--answers", type=int, default=100)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    from pyro.ops.stats import effective_sample_size

    from torchpref import QueryPool, SimulatedUser, envs
    from torchpref.likelihood import reference_beta
    from torchpref.users import beta_for_agreement, random_w_true

    torch.set_num_threads(1)
    pool = QueryPool.sample(envs.make("driver"), 300 if args.quick else 5000, seed=0)
    d = pool.dim
    mu, sigma = math.log(3 * reference_beta(pool.psi)), 1.5
    kept, thin, warm = (100, 5, 100) if args.quick else (10, 30, 300)  # per chain: 100 chains
    for user_kind in ("oracle", "agree85"):
        for seed in range(args.seeds):
            w = random_w_true(d, seed)
            beta = None if user_kind == "oracle" else beta_for_agreement(w, pool.psi, 0.85)
            user = SimulatedUser(w, kind="oracle" if beta is None else "softmax", beta=beta or 1.0, seed=seed)
            idx = torch.randperm(len(pool), generator=torch.Generator().manual_seed(seed))[: args.answers]
            psi = pool.psi[idx].double()
            rows = psi * user.answer(psi.float()).double()[:, None]
            reference = None
            for coords in ("zlog", "v", "reference"):
                kind = "zlog" if coords == "reference" else coords
                gen = torch.Generator().manual_seed(100 + seed)
                z0 = torch.randn(100, d, generator=gen, dtype=torch.float64)
                lam0 = mu + sigma * torch.randn(100, generator=gen, dtype=torch.float64)
                x0 = (
                    torch.cat([z0, lam0[:, None]], 1)
                    if kind == "zlog"
                    else z0 / z0.norm(dim=1, keepdim=True) * lam0.exp()[:, None]
                )
                steps = (warm * 10, kept * 10) if coords == "reference" else (warm, kept)
                chains, acc = run_chains(
                    log_target_factory(rows, mu, sigma, d, kind), x0, steps[0], steps[1], thin, gen
                )
                lam, w0 = summaries(chains, d, kind)
                if coords == "reference":
                    reference = float(lam.mean())
                    continue
                emit(
                    {
                        "bench": "beta_parameterisation",
                        "user": user_kind,
                        "seed": seed,
                        "coordinates": coords,
                        "acceptance": round(acc, 3),
                        "ess_log_beta": round(
                            float(effective_sample_size(lam[:, :, None], 0, 1).squeeze()), 1
                        ),
                        "ess_direction": round(
                            float(effective_sample_size(w0[:, :, None], 0, 1).squeeze()), 1
                        ),
                        "mean_log_beta": round(float(lam.mean()), 3),
                        "samples": int(lam.numel()),
                    }
                )
            emit(
                {
                    "bench": "beta_parameterisation_reference",
                    "user": user_kind,
                    "seed": seed,
                    "mean_log_beta": round(reference, 3),
                }
            )


if __name__ == "__main__":
    main()
