"""Learned features that repair hand-crafted ones, on Driver: accuracy, rank and best-of-pool against N.

Compared: the hand-crafted-feature learner (Bayesian), residual features (the task's features
plus a learned part) and purely learned features, each with active and random querying, on a
true reward the task's features express (T1) or cannot (T2, T3). The library is
:mod:`torchpref.reproduce.neural_features`.

    python experiments/neural_features.py --out docs/results/neural_features --workers 2 --ablations
    python experiments/neural_features.py --quick --out /tmp/nf                # seconds
    python experiments/neural_features.py --training-check                     # point 2's check

Each run is kept as ``<out>/runs/<target>_<learner>_<query>[_<variant>]/seed_<s>.json`` when it
finishes; running the same command again reads the finished runs back and runs only the
missing ones (``--report`` writes the report from the finished runs alone).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from torchpref.reproduce import neural_features as nf


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a tiny configuration (seconds)")
    parser.add_argument("--out", default="docs/results/neural_features")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument("--queries", type=int, default=None, help="N, the last number of queries")
    parser.add_argument("--targets", nargs="+", default=list(nf.TARGETS), choices=list(nf.TARGETS))
    parser.add_argument("--learners", nargs="+", default=list(nf.LEARNERS), choices=list(nf.LEARNERS))
    parser.add_argument("--ablations", action="store_true", help="also the residual learner's ablations")
    parser.add_argument("--report", action="store_true", help="only write the report from finished runs")
    parser.add_argument("--training-check", action="store_true", help="only point 2's training check")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if args.training_check:
        seeds = 2 if args.quick else (args.seeds or 10)
        answers = (20, 40) if args.quick else (100, 300, 1000)
        result = nf.training_check(answers, seeds=seeds, samples=100 if args.quick else 1000)
        for name, row in result.items():
            cells = ", ".join(f"{m:.3f} ± {s:.3f}" for m, s in zip(row["mean"], row["se"]))
            print(f"{name}: {cells}  (answers {row['answers']}, {seeds} seeds)")
        out.mkdir(parents=True, exist_ok=True)
        (out / "training_check.json").write_text(json.dumps(result, indent=1))
        return result
    cfg = dict(nf.QUICK if args.quick else nf.FULL)
    for key in ("seeds", "queries"):
        if getattr(args, key) is not None:
            cfg[key] = getattr(args, key)
    jobs = nf.jobs_for(cfg, args.targets, args.learners, args.ablations)
    start = time.perf_counter()
    if args.report:
        runs = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/seed_*.json"))]
        runs = [
            {k: v for k, v in r.items() if k != "config"}
            for r in runs
            if r.get("config") == nf.run_config(cfg)
        ]
    else:
        nf._pool(cfg)  # build (or load) the cached pool once, before the workers
        runs = nf.sweep(
            jobs, out / "runs", args.workers, log=lambda line: print(line, file=sys.stderr, flush=True)
        )
    command = " ".join(sys.argv[1:] if argv is None else argv)
    result = nf.write_report(runs, cfg, out, command, seconds=time.perf_counter() - start)
    print(result["text"])
    return result


if __name__ == "__main__":
    main()
