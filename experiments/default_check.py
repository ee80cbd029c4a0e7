"""A second check of the default objective: the command line's own w_true draws.

``torchpref run --seed s`` draws ``w_true = random_w_true(4, s)`` (uniform on the sphere), not
the same-work experiment's ``default_rng(1000 + s)`` draws. This runs successive elimination
with information gain (the default) and with the paper's volume removal, paired, on the
default LDS pool (d = 4, K = 50 000, pool seed 0) for seeds ``lo`` to ``hi - 1``.

    python experiments/default_check.py 0 20
"""

import statistics
import sys

import torch

from torchpref import ActiveLearner, SimulatedUser, envs
from torchpref.learner import derive_seed
from torchpref.pool import cached_pool
from torchpref.users import random_w_true

OBJECTIVES = ("information_gain", "volume_removal")


def mean_se(values: list[float]) -> str:
    return f"{statistics.mean(values):.3f} ± {statistics.stdev(values) / len(values) ** 0.5:.3f}"


def main(lo: int, hi: int) -> None:
    torch.set_num_threads(1)
    pool = cached_pool(envs.make("lds", dim=4), 50_000, 0, progress=False)[0]
    at = {obj: {100: [], 200: []} for obj in OBJECTIVES}
    for s in range(lo, hi):  # as `torchpref run --seed s` draws w_true and the user's noise
        for obj in OBJECTIVES:
            user = SimulatedUser(random_w_true(4, s), kind="softmax", beta=1.0, seed=derive_seed(s, "user"))
            learner = ActiveLearner(pool, objective=obj, w_true=user.w_true, seed=s, workers=1)
            records = {r.queries: r.alignment for r in learner.run(user, 200)}
            for n in (100, 200):
                at[obj][n].append(records[n])
    for obj in OBJECTIVES:
        print(f"{obj}: N = 100 {mean_se(at[obj][100])}, N = 200 {mean_se(at[obj][200])}")
    diff = [a - b for a, b in zip(at["information_gain"][100], at["volume_removal"][100])]
    wins = sum(d > 0 for d in diff)
    mean = statistics.mean(diff)
    print(f"paired information gain - volume removal at N = 100: {mean:+.3f}, wins {wins}/{len(diff)}")


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
