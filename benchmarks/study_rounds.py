"""A study's rounds in this process, without a server: where a round's time goes, here or on Ray.

A clip-less Driver study (a pool of all pairs of ``--pool-trajectories`` trajectories, N =
``--queries``, b = ``--batch-size``, M = ``--samples``, the default population setting) with P
participants; ``--rounds`` rounds of :class:`~torchpref.study.scheduler.Scheduler` run one after
another, every participant due in each (after a round, every pending query is answered by a
fixed rule of its pool index, in the database). Each round prints one JSON line: its
participants, wall seconds and :attr:`Scheduler.phases` (``prepare``, ``ask``, ``store``; on Ray
also ``send``, ``wait``, ``load`` and the slowest shard's ``shard_tell`` / ``shard_ask`` /
``shard_checkpoint``; ``join_s``: joining the cluster, the shards' start and warm-up, before round
0). ``--ray-head`` starts a Ray head on 127.0.0.1 for the run
(``benchmarks/study_load.py``'s, ``--ray-cpus`` CPUs at nice ``+--ray-nice``); ``--ray-address``
joins one.

    python benchmarks/study_rounds.py --participants 200 --rounds 3
    python benchmarks/study_rounds.py --participants 200 --rounds 3 --ray-head
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--participants", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=10)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--pool-trajectories", type=int, default=100)
    parser.add_argument("--ray-address", default=None, help="run the rounds on this Ray cluster")
    parser.add_argument("--ray-head", action="store_true", help="start a Ray head on 127.0.0.1 for the run")
    parser.add_argument("--ray-cpus", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--ray-nice", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.ray_head and args.ray_address:
        parser.error("--ray-head starts its own cluster: leave --ray-address out")

    import torch

    from torchpref import QueryPool, envs
    from torchpref.study import Study, StudyConfig, pool_identity
    from torchpref.study.scheduler import Scheduler

    torch.set_num_threads(1)  # as the round worker
    with contextlib.ExitStack() as stack, tempfile.TemporaryDirectory(prefix="study_rounds_") as tmp:
        address = args.ray_address
        if args.ray_head:
            from study_load import RayHead

            head = RayHead(args.ray_cpus, args.ray_nice)
            stack.callback(head.stop)
            address = head.address
        root = Path(tmp)
        pool = QueryPool.build(envs.make("driver"), root / "pool", pairs_from=args.pool_trajectories,
                               seed=args.seed, progress=False)  # fmt: skip
        config = StudyConfig(task="driver", pool=str(root / "pool"), pool_identity=pool_identity(pool),
                             queries=args.queries, batch_size=args.batch_size, samples=args.samples,
                             clips=False, seed=args.seed)  # fmt: skip
        study, _ = Study.create(root / "study", config, workers=1, progress=False)
        for i in range(args.participants):
            study.add_participant(f"P{i}")
        scheduler = Scheduler(study, ray_address=address)
        began = time.perf_counter()
        if hasattr(scheduler, "shards"):  # (an older torchpref, for a comparison, has no shards)
            stack.callback(scheduler.close)
            remote = scheduler.shards()  # on Ray: joined and the shards started
            if remote is not None:  # and warmed up, as they are by a served study's second round
                import ray

                ray.get([shard.prime.remote() for shard in remote.shards])
        joined = time.perf_counter() - began
        pids = [p.id for p in study.store.participants()]
        for r in range(args.rounds):
            due = scheduler.due()
            if not due:
                break
            start = time.perf_counter()
            scheduler.round(due)
            wall = time.perf_counter() - start
            phases = getattr(scheduler, "phases", {})
            phases = {k: round(v, 3) if isinstance(v, float) else v for k, v in phases.items()}
            line = {"round": r, "participants": len(due), "wall_s": round(wall, 3), **phases}
            if r == 0 and address:
                line["join_s"] = round(joined, 3)
            line["load_average"] = [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
            print(json.dumps(line), flush=True)
            for pid in pids:
                for q in study.store.queries(pid):
                    if q.answer is None:
                        study.store.record_answer(pid, q.id, "left" if q.pool_index % 3 else "right")
        if scheduler._failed:
            print(json.dumps({"failed": scheduler._failed}), flush=True)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
