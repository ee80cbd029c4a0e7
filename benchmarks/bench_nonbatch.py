"""Non-batch query synthesis: seconds per synthesised query with exact (autograd) gradients
against SciPy's L-BFGS-B with finite differences on the same objective, samples and starts,
in the same run (the ratio is the figure); and seconds per query on a black-box task.

    python benchmarks/bench_nonbatch.py                 # LDS d=4, Driver, LunarLander; M = 1000
    python benchmarks/bench_nonbatch.py --quick         # small caps, one query each
    python benchmarks/bench_nonbatch.py --objective information_gain --threads 2

Each line of output is one JSON record. The samples are a short posterior: ``--answers``
simulated softmax answers to random pool queries, then importance resampling of 20 M prior
samples on the unit sphere under the paper's likelihood (``--answers 0``: uniform on the sphere).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402


def unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def posterior_samples(pool, M: int, answers: int, g: torch.Generator) -> torch.Tensor:
    """``M x d`` unit samples: uniform, or resampled after ``answers`` simulated answers."""
    d = pool.psi.shape[1]
    prior = unit(torch.randn(20 * M if answers else M, d, generator=g, dtype=torch.float64))
    if not answers:
        return prior
    w_true = unit(torch.randn(d, generator=g, dtype=torch.float64))
    psi = pool.psi[torch.randint(len(pool), (answers,), generator=g)].to(torch.float64)
    p_a = torch.sigmoid(psi @ w_true)
    I = torch.where(torch.rand(answers, generator=g, dtype=torch.float64) < p_a, 1.0, -1.0)
    log_w = -torch.relu(-(prior @ psi.T) * I).sum(1)  # the paper's min(1, exp(I w . psi))
    index = torch.multinomial(torch.softmax(log_w, 0), M, replacement=True, generator=g)
    return prior[index]


def make_objective(name: str, W: torch.Tensor):
    from torchpref.objectives import InformationGain, VolumeRemoval

    if name == "information_gain":
        return InformationGain(W)
    return VolumeRemoval(W, likelihood="softmax" if name == "volume_removal_softmax" else "paper")


def compare(task, objective, pool, queries: int, kw: dict) -> dict:
    """Autograd and forced finite differences, same seeds (hence the same starts), alternating."""
    from torchpref.optim import synthesize_query

    runs: dict[str, list] = {"autograd": [], "finite_difference": []}
    for q in range(queries):
        for gradient in runs:
            g = torch.Generator().manual_seed(q)
            runs[gradient].append(
                synthesize_query(task, objective, pool=pool, generator=g, gradient=gradient, **kw)
            )
    out = {}
    for gradient, results in runs.items():
        out[gradient] = {
            "median_s": statistics.median(r.seconds for r in results),
            "min_s": min(r.seconds for r in results),
            "mean_value": statistics.fmean(r.value for r in results),
            "mean_pool_value": statistics.fmean(r.pool_value for r in results),
            "mean_iterations": statistics.fmean(r.iterations for r in results),
            "mean_evaluations": statistics.fmean(r.evaluations for r in results),
            "statuses": sorted({r.status for r in results}),
            "starts": results[0].starts,
        }
    out["ratio_fd_over_autograd"] = out["finite_difference"]["median_s"] / out["autograd"]["median_s"]
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--M", type=int, default=1000)
    p.add_argument("--answers", type=int, default=8)
    p.add_argument("--K", type=int, default=10_000, help="pool pairs for the pool starts")
    p.add_argument("--queries", type=int, default=3, help="synthesised queries per task and gradient")
    p.add_argument("--num-starts", type=int, default=8)
    p.add_argument("--pool-starts", type=int, default=4)
    p.add_argument("--max-iter", type=int, default=50)
    p.add_argument(
        "--objective",
        default="volume_removal_paper",
        choices=["volume_removal_paper", "volume_removal_softmax", "information_gain"],
    )
    p.add_argument("--tasks", default="lds,driver", help="differentiable tasks to compare")
    p.add_argument("--black-box", default="lunar_lander", help="black-box task ('' to skip)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)

    from torchpref import QueryPool, envs
    from torchpref.optim import synthesize_query

    if a.quick:
        a.K, a.queries = min(a.K, 1000), 1
    for name in [t for t in a.tasks.split(",") if t]:
        task = envs.make(name, **({"dim": 4} if name == "lds" else {}))
        quick_caps = a.quick and name != "lds"
        kw = {
            "num_starts": 2 if quick_caps else a.num_starts,
            "pool_starts": 1 if quick_caps else a.pool_starts,
            "max_iter": 10 if quick_caps else a.max_iter,
        }
        g = torch.Generator().manual_seed(0)
        pool = QueryPool.sample(task, a.K, seed=0)
        objective = make_objective(a.objective, posterior_samples(pool, a.M, a.answers, g))
        synthesize_query(task, objective, pool=pool, generator=g, **kw)  # warm-up (torch imports)
        emit(
            {
                "bench": "nonbatch synthesis: autograd vs finite differences",
                "task": name,
                "d": task.feature_dim,
                "z": task.input_dim,
                "M": a.M,
                "answers": a.answers,
                "K": len(pool),
                "objective": a.objective,
                "queries": a.queries,
                **kw,
                **compare(task, objective, pool, a.queries, kw),
            }
        )

    if a.black_box:
        try:
            task = envs.make(a.black_box)
            pool = QueryPool.sample(task, 50 if a.quick else 500, seed=0)
        except ImportError as err:
            emit({"bench": "nonbatch synthesis, black box", "task": a.black_box, "skipped": str(err)})
            return
        g = torch.Generator().manual_seed(0)
        objective = make_objective(a.objective, posterior_samples(pool, a.M, a.answers, g))
        kw = {"num_starts": 1, "pool_starts": 1, "max_iter": 3} if a.quick else {}
        results = [
            synthesize_query(task, objective, pool=pool, generator=torch.Generator().manual_seed(q), **kw)
            for q in range(a.queries)
        ]
        emit(
            {
                "bench": "nonbatch synthesis, black box",
                "task": a.black_box,
                "d": task.feature_dim,
                "z": task.input_dim,
                "M": a.M,
                "K": len(pool),
                "objective": a.objective,
                "gradient": results[0].gradient,
                "starts": results[0].starts,
                "max_iter": kw.get("max_iter", 20),
                "median_s": statistics.median(r.seconds for r in results),
                "mean_value": statistics.fmean(r.value for r in results),
                "mean_pool_value": statistics.fmean(r.pool_value for r in results),
                "mean_evaluations": statistics.fmean(r.evaluations for r in results),
                "statuses": sorted({r.status for r in results}),
            }
        )


if __name__ == "__main__":
    main()
