"""Learned features that repair hand-crafted ones, on Driver: accuracy, rank and best-of-pool against N.

Compared: the hand-crafted-feature learner (Bayesian), residual features (the task's features
plus a learned part) and purely learned features, each with active and random querying, on a
true reward the task's features express (T1) or cannot (T2, T3). The library is
:mod:`torchpref.reproduce.neural_features`.

    python experiments/neural_features.py --out docs/results/neural_features --workers 2 --ablations
    python experiments/neural_features.py --quick --out /tmp/nf                # seconds
    python experiments/neural_features.py --training-check                     # point 2's check
    python experiments/neural_features.py --steps-check                        # shared K-fold choice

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
    parser.add_argument(
        "--learned-targets", nargs="+", default=["T1"], choices=list(nf.TARGETS),
        help="the targets the purely learned learner runs on",
    )  # fmt: skip
    parser.add_argument(
        "--steps-check", action="store_true",
        help="only the check of the ensemble's shared K-fold choice of steps against each member's own",
    )  # fmt: skip
    args = parser.parse_args(argv)
    out = Path(args.out)
    if args.steps_check:
        seeds = 2 if args.quick else (args.seeds or 10)
        answers = (20, 40) if args.quick else (50, 100, 200, 300)
        result = steps_check(nf.QUICK if args.quick else nf.FULL, answers, seeds)
        for name, row in result.items():
            if name in ("runs", "seconds"):
                continue
            cells = ", ".join(f"{m:.3f} ± {s:.3f}" for m, s in zip(row["mean"], row["se"]))
            print(f"{name}: {cells}  (answers {row['answers']}, {seeds} seeds)")
        print("steps per member:", result["runs"]["steps"], "CPU s of the updates:", result["seconds"])
        out.mkdir(parents=True, exist_ok=True)
        (out / "steps_check.json").write_text(json.dumps(result, indent=1))
        return result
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
    jobs = nf.jobs_for(cfg, args.targets, args.learners, args.ablations, learned_targets=args.learned_targets)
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


def steps_check(cfg: dict, answers=(50, 100, 200, 300), seeds: int = 10) -> dict:
    """Held-out accuracy of the purely learned learner, the steps chosen once for the ensemble or per member.

    On T1 (the paper's four features), per seed: ``w_true`` uniform on the sphere, a softmax
    user answers random pairs of the experiment's pool; after ``n`` answers the learner is
    updated once (the number of steps chosen by K-fold at ``n``) with
    ``TrainConfig(shared_folds=True)`` (the default: one split, one fold fit per member) and
    ``shared_folds=False`` (K fold fits per member), on the same answers, from the same
    initialisations. Accuracy is against the noiseless true preference on ``cfg["holdout"]``
    held-out pairs.

    Returns:
        ``{"shared" | "per_member" | "shared_minus_per_member": {"answers", "mean", "se"},
        "steps": {...}, "seconds": {...}}``.
    """
    import time

    import torch

    from torchpref import SimulatedUser
    from torchpref.features import HeldOut, Learned, NeuralActiveLearner
    from torchpref.features.training import TrainConfig
    from torchpref.reproduce.curves import mean_se
    from torchpref.users import random_w_true

    torch.set_num_threads(1)
    task, pool = nf._pool(cfg)
    modes = {"shared": True, "per_member": False}
    acc = {m: [] for m in modes}
    steps = {m: [] for m in modes}
    seconds = {m: 0.0 for m in modes}
    for seed in range(seeds):
        w_true = random_w_true(4, seed)
        holdout = HeldOut.sample(task, cfg["holdout"], seed=10_000 + seed)
        truth = holdout.psi @ w_true >= 0
        rows = {m: [] for m in modes}
        for n in answers:
            for mode, shared in modes.items():
                spec = Learned(ensemble=cfg["ensemble"], train=TrainConfig(shared_folds=shared))
                model = NeuralActiveLearner(
                    pool, task, **spec.options(), selector="random", objective="information_gain",
                    beta=cfg["beta"], batch_size=cfg["batch"], num_samples=cfg["samples"], seed=seed,
                )  # fmt: skip
                batch = model.ask(n)  # the first batch is random: the same pairs in both modes
                model.tell(batch.ids, SimulatedUser(w_true, beta=cfg["beta"], seed=seed).answer(batch.psi))
                start = time.process_time()
                model.update()
                seconds[mode] += time.process_time() - start
                r = model.reward(holdout.source).cpu()
                rows[mode].append(float(((r[0::2] - r[1::2] >= 0) == truth).float().mean()))
                steps[mode].append([s["epochs"] for s in model.train_stats])
        for mode in modes:
            acc[mode].append(rows[mode])

    def row(values: list[list[float]]) -> dict:
        cells = [mean_se([v[i] for v in values]) for i in range(len(answers))]
        return {"answers": list(answers), "mean": [c[0] for c in cells], "se": [c[1] for c in cells]}

    out = {mode: row(acc[mode]) for mode in modes}
    out["shared_minus_per_member"] = row(
        [[a - b for a, b in zip(x, y)] for x, y in zip(acc["shared"], acc["per_member"])]
    )
    out["runs"] = {"accuracy": acc, "steps": steps}
    out["seconds"] = {k: round(v, 1) for k, v in seconds.items()}
    return out


if __name__ == "__main__":
    main()
