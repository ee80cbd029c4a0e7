"""A simulated population study: P participants with their own true rewards answer a study in
process, and the study report shows whether each participant's w_true direction is recovered.

For each task a ``pairs_from`` pool is built (all pairs of 60 trajectories), a study is created
(clips off by default: the report renders the behaviour clips with the task itself), and P
participants ``sim-01`` ... are added, participant k with ``w_true = random_w_true(d, seed=k)``.
Each is a softmax :class:`~torchpref.users.SimulatedUser` (``P(A) = sigmoid(beta w_true . psi)``)
whose A/B choice becomes the side shown: left when A was on the left. The study's learners use
the same ``beta`` (default 5: Driver's feature differences are small, ``|psi|`` about 0.1-0.5 per
feature, so ``beta`` 1 would be close to coin flips). Every round, the due batches of all
participants are chosen together (:meth:`Scheduler.advance_many`), then every pending query,
planted repeats included, is answered.

    python experiments/population_study.py                       # driver and tosser
    python experiments/population_study.py --task driver --participants 10 --queries 40
    python experiments/population_study.py --quick --out /tmp/population   # a seconds-long check

Writes ``--out`` (default ``results/population_<task>/``): the pool, the study, ``truth.json``
and the report (``report/report.md``); unless ``--no-docs`` (or ``--quick``) the report is copied
to ``docs/results/population/<task>/`` without its GIFs (PNG stills only). Prints one JSON line
per participant (alignment of w_hat with w_true) and a summary line per task.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TASKS = ("driver", "tosser")
DOCS = ROOT / "docs" / "results" / "population"


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=TASKS, action="append", help="repeat for several (default: both)")
    p.add_argument("--trajectories", type=int, default=60, help="pairs_from: trajectories in the pool")
    p.add_argument("--participants", type=int, default=10)
    p.add_argument("--queries", type=int, default=40, help="N learning queries per participant")
    p.add_argument("--batch-size", type=int, default=5)
    p.add_argument("--repeats", type=int, default=4, help="planted repeats per participant")
    p.add_argument("--samples", type=int, default=1000, help="M posterior samples")
    p.add_argument("--beta", type=float, default=5.0, help="the users' (and learners') rationality")
    p.add_argument("--method", default="successive_elimination")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--w-true", default=None, help="JSON file: a list of P weight lists (default: random)")
    p.add_argument("--clips", action="store_true", help="render study clips too (slow; not needed)")
    p.add_argument("--behaviour", choices=("pool", "optimize"), default="pool")
    p.add_argument("--frames", type=int, default=40, help="frames per behaviour clip")
    p.add_argument("--workers", type=int, default=4, help="pool-building processes")
    p.add_argument("--out", default=None, help="default results/population_<task>/ (one folder per task)")
    p.add_argument("--no-docs", action="store_true", help="do not copy the report into docs/results/")
    p.add_argument(
        "--quick",
        action="store_true",
        help="a tiny check: 8 trajectories, 3 participants, N = 6, b = 3, 1 repeat, 100 samples, no docs",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.trajectories, args.participants, args.queries = 8, 3, 6
        args.batch_size, args.repeats, args.samples, args.frames = 3, 1, 100, 5
        args.no_docs = True
    args.task = args.task or list(TASKS)
    return args


def answer_side(preferred: int, left_side: int) -> str:
    """The side clicked for a preference (+1: A, -1: B) when ``left_side`` (0: A, 1: B) is left."""
    return "left" if (preferred == 1) == (left_side == 0) else "right"


def simulate(study, users: dict[str, object]) -> int:
    """Run every participant of ``users`` (``id -> SimulatedUser``) to the end; returns the rounds."""
    from torchpref.study.scheduler import Scheduler

    scheduler, store, psi = Scheduler(study), study.store, study.pool.psi
    rounds = 0
    while True:
        scheduler.advance_many(list(users), errors="raise")  # due batches, chosen together
        pending = 0
        for pid, user in users.items():
            while (query := store.current_query(pid)) is not None:  # marks it shown
                preferred = int(user.answer(psi[query.pool_index][None])[0])
                store.record_answer(pid, query.id, answer_side(preferred, query.left_side))
                pending += 1
        if pending == 0:
            return rounds  # the last advance stored every final checkpoint
        rounds += 1


def run_task(name: str, args: argparse.Namespace) -> list[dict]:
    """Build, simulate and report one task; returns the per-participant rows."""
    import torch

    from torchpref import QueryPool, SimulatedUser, envs
    from torchpref.study import Study, StudyConfig, pool_identity
    from torchpref.study.report import write_report
    from torchpref.users import random_w_true

    out = (
        Path(args.out) / name
        if args.out and len(args.task) > 1
        else Path(args.out or f"results/population_{name}")
    )
    for part in ("pool", "study", "report"):
        shutil.rmtree(out / part, ignore_errors=True)  # this script's own outputs, rebuilt
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pool = QueryPool.build(
        envs.make(name), out / "pool", pairs_from=args.trajectories, seed=args.seed,
        workers=args.workers, progress=False,
    )  # fmt: skip
    t_pool = time.perf_counter() - t0
    config = StudyConfig(
        task=name, pool=str((out / "pool").resolve()), pool_identity=pool_identity(pool), method=args.method,
        queries=args.queries, batch_size=args.batch_size, seed=args.seed, beta=args.beta,
        samples=args.samples, clips=args.clips, repeats=args.repeats, frames=args.frames,
    )  # fmt: skip
    study, _ = Study.create(out / "study", config, workers=args.workers, progress=False)
    if args.w_true:
        fixed = json.loads(Path(args.w_true).read_text())
        truths = [torch.tensor(w, dtype=torch.float32) for w in fixed[: args.participants]]
    else:
        truths = [random_w_true(pool.dim, seed=k) for k in range(1, args.participants + 1)]
    users, truth = {}, {}
    for k, w in enumerate(truths, start=1):
        label = f"sim-{k:02d}"
        pid = study.add_participant(label)["participant"]
        users[pid] = SimulatedUser(w, kind="softmax", beta=args.beta, seed=10_000 + k)
        truth[label] = users[pid].w_true.tolist()
    (out / "truth.json").write_text(json.dumps(truth, indent=1))
    t1 = time.perf_counter()
    rounds = simulate(study, users)
    t_sim = time.perf_counter() - t1
    report = write_report(study, out / "report", truth, behaviour=args.behaviour, max_frames=args.frames)
    t_report = time.perf_counter() - t1 - t_sim
    rows = json.loads((report.parent / "report.json").read_text())["participants"]
    for row in rows:
        line = {"task": name, "participant": row["name"], "alignment": round(row["alignment"], 4)}
        line.update(consistent=f"{row['consistent']}/{row['repeats']}", answered=row["answered"])
        print(json.dumps(line), flush=True)
    align = torch.tensor([row["alignment"] for row in rows])
    summary = {
        "task": name, "participants": len(rows), "queries": args.queries, "beta": args.beta,
        "mean_alignment": round(float(align.mean()), 4), "min_alignment": round(float(align.min()), 4),
        "rounds": rounds, "pool_seconds": round(t_pool, 1), "simulate_seconds": round(t_sim, 1),
        "report_seconds": round(t_report, 1), "report": str(report),
    }  # fmt: skip
    print(json.dumps({"summary": summary}), flush=True)
    if not args.no_docs:
        copy_to_docs(report.parent, DOCS / name)
    return rows


def copy_to_docs(report_dir: Path, target: Path) -> None:
    """Copy a report without its GIFs (kept small for git): the page, the JSON and the PNGs."""
    shutil.rmtree(target, ignore_errors=True)
    target.mkdir(parents=True)
    for path in report_dir.iterdir():
        if path.suffix in (".png", ".json"):
            shutil.copy2(path, target / path.name)
    text = (report_dir / "report.md").read_text()
    text = re.sub(r"\[clip \(GIF\)\]\([^)]*\), ", "", text)  # the GIFs stay in results/
    text = re.sub(r"Study `[^`]*`", "A simulated study (experiments/population_study.py)", text)
    (target / "report.md").write_text(text)


def main(argv: list[str] | None = None) -> int:
    """Run each task in turn."""
    args = parse(argv)
    for name in args.task:
        run_task(name, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
