"""Save or compare the adaptive Metropolis samplers' draws on a grid of cases, bit for bit.

A speed change to :mod:`torchpref.posterior.adaptive_metropolis` must leave every sample and
every diagnostic unchanged (the goldens and every seeded test depend on them). This script
draws a grid of cases (prior ``ball`` / ``sphere`` / ``scaled``; likelihood ``paper`` /
``softmax`` / ``weak`` with tie answers; one participant and a population batch of five with
different answer counts; cold and warm starts; a small and a default ``M``; the single chain
too) with one torch thread, and either saves them or compares them with a saved file
(``torch.equal`` on every tensor, ``==`` on every diagnostic, NaN equal to NaN). It also prints
the time the grid took. Usage::

    python benchmarks/am_bitwise.py save FILE      # before the change
    python benchmarks/am_bitwise.py check FILE     # after it: exit 1 on any difference
"""

from __future__ import annotations

import math
import sys
import time

import torch

from torchpref.posterior import AdaptiveMetropolis, AdaptiveMetropolisChain


def problem(n: int, d: int, seed: int, ties: bool) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(d, generator=g)
    w /= w.norm()
    psi = torch.rand(n, d, generator=g) * 2 - 1
    u = torch.rand(n, generator=g)
    answers = torch.where(u < torch.sigmoid(3 * psi @ w), 1, -1)
    if ties:
        answers = torch.where((psi @ w).abs() < 0.15, 0, answers)
    return psi, answers


def cases():
    d = 4
    for prior, lik in [
        ("ball", "paper"),
        ("ball", "softmax"),
        ("ball", "weak"),
        ("sphere", "paper"),
        ("sphere", "weak"),
        ("scaled", "softmax"),
        ("scaled", "weak"),
        ("scaled-metric", "softmax"),
    ]:
        ties = lik == "weak"
        for M in (100, 1000):
            name = f"{prior}-{lik}-M{M}"
            yield name, prior, lik, d, M, ties


def draw_all() -> dict[str, object]:
    torch.set_num_threads(1)
    out: dict[str, object] = {}
    for name, prior, lik, d, M, ties in cases():
        if prior == "scaled-metric":
            kw = {"prior": "scaled", "beta_metric": torch.eye(d) + 0.3 * torch.ones(d, d)}
        else:
            kw = {"prior": prior}
        sampler = AdaptiveMetropolis(d, lik, **kw)
        psi, answers = problem(90, d, seed=len(name), ties=ties)
        # G = 1: the prior (no answers), cold, then warm with more answers
        g = torch.Generator().manual_seed(1)
        empty = sampler.sample(psi[:0], answers[:0], M, generator=g)
        cold = sampler.sample(psi[:40], answers[:40], M, generator=g)
        warm = sampler.sample(psi[:50], answers[:50], M, generator=g, init=cold.state)
        far = sampler.sample(psi, answers, M, generator=g, init=cold.state)  # more new answers
        for tag, s in [("empty", empty), ("cold", cold), ("warm", warm), ("far", far)]:
            out[f"{name}/{tag}/samples"] = s.samples
            out[f"{name}/{tag}/state"] = s.state.samples
            out[f"{name}/{tag}/diag"] = dict(s.diagnostics)
        # a population batch: five participants, different n (one with none), some warm
        data = [(psi[:n], answers[:n]) for n in (0, 7, 40, 65, 90)]
        gens = [torch.Generator().manual_seed(10 + p) for p in range(5)]
        inits = [None, None, cold.state, None, cold.state]
        many = sampler.sample_many(data, M, gens, inits)
        for p, s in enumerate(many):
            out[f"{name}/many{p}/samples"] = s.samples
            out[f"{name}/many{p}/diag"] = dict(s.diagnostics)
        if M == 100:
            chain = AdaptiveMetropolisChain(d, lik, **kw, burn_in=200, thin=5, warm_start=True)
            g = torch.Generator().manual_seed(2)
            c1 = chain.sample(psi[:40], answers[:40], 60, generator=g)
            c2 = chain.sample(psi[:50], answers[:50], 60, generator=g, init=c1.state)
            for tag, s in [("chain_cold", c1), ("chain_warm", c2)]:
                out[f"{name}/{tag}/samples"] = s.samples
                out[f"{name}/{tag}/diag"] = dict(s.diagnostics)
    return out


def same(a: object, b: object) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("save", "check"):
        print("usage: am_bitwise.py save|check FILE", file=sys.stderr)
        return 2
    t0, c0 = time.perf_counter(), time.process_time()
    drawn = draw_all()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"{len(drawn)} entries drawn in {wall:.1f} s ({cpu:.1f} CPU s)")
    if argv[0] == "save":
        torch.save(drawn, argv[1])
        return 0
    saved = torch.load(argv[1], weights_only=False)
    bad = [k for k in saved if k not in drawn or not same(saved[k], drawn[k])] + [
        k for k in drawn if k not in saved
    ]
    for k in bad[:20]:
        print("DIFFERS:", k)
    print("all equal" if not bad else f"{len(bad)} of {len(saved)} entries differ")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
