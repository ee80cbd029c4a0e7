"""What full pool verification costs: loading a K = 500 000 LDS pool (d = 4) with and without
verification, verifying it alone, and, for scale, one whole batch on it (sample the posterior
after new answers, score every query exactly by paper volume removal, select ten by successive
elimination).

    python benchmarks/bench_pool_verify.py
    python benchmarks/bench_pool_verify.py --K 50000 --repeats 3
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit, timeit  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--K", type=int, default=500_000)
    p.add_argument("--d", type=int, default=4)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--threads", type=int, default=1, help="torch threads for loading")
    a = p.parse_args()
    torch.set_num_threads(a.threads)

    from torchpref import ActiveLearner, SimulatedUser, envs
    from torchpref.parallel import available_cpus
    from torchpref.pool import QueryPool, verify_pool

    task = envs.make("lds", dim=a.d)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        pool = QueryPool.build(task, Path(tmp) / "pool", a.K, seed=0, progress=False)
        emit({"bench": "build", "K": a.K, "seconds": time.perf_counter() - start})
        report = verify_pool(Path(tmp) / "pool")
        emit({"bench": "pool", "chunks": report["chunks"], "bytes": report["bytes"]})
        for name, fn in [
            ("load (verify=True, the default)", lambda: QueryPool.load(Path(tmp) / "pool")),
            ("load (verify=False)", lambda: QueryPool.load(Path(tmp) / "pool", verify=False)),
            ("verify_pool alone", lambda: verify_pool(Path(tmp) / "pool")),
        ]:
            emit({"bench": name, "K": a.K, **timeit(fn, a.repeats, warmup=0)})

    w_true = torch.tensor([0.5, -0.3, 0.7, 0.1][: a.d] + [0.2] * max(0, a.d - 4))
    user = SimulatedUser(w_true, kind="softmax", seed=0)
    learner = ActiveLearner(
        pool, objective="volume_removal", w_true=user.w_true, seed=0, workers=available_cpus()
    )
    for _ in range(3):
        batch = learner.ask()
        learner.tell(batch.ids, user.answer(batch.psi))

    def one_batch():
        batch = learner.ask()
        learner.tell(batch.ids, user.answer(batch.psi))

    emit(
        {"bench": "one whole batch", "K": a.K, "workers": available_cpus(), **timeit(one_batch, 5, warmup=0)}
    )


if __name__ == "__main__":
    main()
