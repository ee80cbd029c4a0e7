"""How often the suite's posterior checks pass a right sampler and fail a planted wrong one.

The statistical tests of ``tests/test_posterior.py`` and ``tests/test_person_model.py`` compare a
sampler's draws with a grid or importance-sampled truth under stated tolerances, on one seed.
Their sample sizes should be the smallest at which a right sampler still passes on (nearly) every
seed and the planted wrong model (another rationality, another prior) still fails. This script
runs each NUTS case of those files at the given sizes over several generator seeds and prints,
per case and size, the right sampler's passes and the wrong one's failures, and CPU seconds::

    python benchmarks/sampler_test_power.py                 # every case, sizes 300/150 and 150/75
    python benchmarks/sampler_test_power.py --seeds 8 --sizes 200/100,100/50 --cases sphere

A size is ``M/warmup``. The wrong models: a halved softmax or doubled paper rationality (the
ball prior), the ball prior in place of the sphere's, a scale prior ignored (sigma 5) or
misplaced (median doubled) for the joint (w, beta) sampler.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
torch.set_num_threads(1)

from tests import test_person_model as pm  # noqa: E402
from tests import test_posterior as tp  # noqa: E402


def ball_case(lik: str, d: int, wrong_beta: float):
    psi, answers = tp.preference_data(d, 30, seed=d)
    truth = tp.ground_truth_mean_direction(psi, answers, lik, tp.BETA[lik])

    def check(beta: float, M: int, warmup: int, seed: int) -> None:
        out = tp.make_sampler("nuts", d, lik, beta, warmup=warmup).sample(
            psi, answers, M, torch.Generator().manual_seed(seed)
        )
        tp.assert_matches(out.samples, truth, lik)

    return lambda *a: check(tp.BETA[lik], *a), lambda *a: check(wrong_beta, *a)


def sphere_case(lik: str, d: int):
    psi, answers = tp.preference_data(d, 30, seed=d)
    truth = tp.sphere_mean_direction(psi, answers, lik, tp.BETA[lik])

    def check(prior: str, M: int, warmup: int, seed: int) -> None:
        out = tp.make_sampler("nuts", d, lik, tp.BETA[lik], prior=prior, warmup=warmup).sample(
            psi, answers, M, torch.Generator().manual_seed(seed)
        )
        tp.assert_matches(out.samples, truth, lik)

    return lambda *a: check("sphere", *a), lambda *a: check("ball", *a)


def joint_case(median: float, sigma: float):
    psi, answers = pm.person_data()
    truth = pm.grid_truth(psi, answers)

    def check(median: float, sigma: float, M: int, warmup: int, seed: int) -> None:
        sampler = pm.make_sampler(
            "nuts", 2, "softmax", prior="scaled", beta_median=median, beta_sigma=sigma, warmup=warmup
        )
        out = sampler.sample(psi, answers, M, torch.Generator().manual_seed(seed))
        pm.assert_joint_matches(out.samples, out.beta, truth)

    return lambda *a: check(pm.MEDIAN, pm.SIGMA, *a), lambda *a: check(median, sigma, *a)


CASES = {
    "ball-softmax-2": lambda: ball_case("softmax", 2, tp.BETA["softmax"] / 2),
    "ball-paper-3": lambda: ball_case("paper", 3, 2 * tp.BETA["paper"]),
    "sphere-softmax-2": lambda: sphere_case("softmax", 2),
    "sphere-paper-3": lambda: sphere_case("paper", 3),
    "joint-prior-ignored": lambda: joint_case(pm.MEDIAN, 5.0),
    "joint-median-doubled": lambda: joint_case(2 * pm.MEDIAN, pm.SIGMA),
}


def passes(check, *args) -> bool:
    try:
        check(*args)
    except AssertionError:
        return False
    return True


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="generator seeds per case and size")
    parser.add_argument("--sizes", default="300/150,150/75", help="M/warmup pairs, comma-separated")
    parser.add_argument("--cases", default="", help="only the cases whose name contains this")
    args = parser.parse_args(argv)
    sizes = [tuple(int(x) for x in s.split("/")) for s in args.sizes.split(",")]
    print("| case | M/warmup | right passes | wrong fails | CPU s per run |")
    print("|---|---|---|---|---|")
    for name, make in CASES.items():
        if args.cases not in name:
            continue
        right, wrong = make()
        for M, warmup in sizes:
            start = time.process_time()
            ok = sum(passes(right, M, warmup, s) for s in range(args.seeds))
            caught = sum(not passes(wrong, M, warmup, s) for s in range(args.seeds))
            per_run = (time.process_time() - start) / (2 * args.seeds)
            n = args.seeds
            print(f"| {name} | {M}/{warmup} | {ok}/{n} | {caught}/{n} | {per_run:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
