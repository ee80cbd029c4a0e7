"""Settle the model of the person on a grid: tasks x simulated users x learners x w_true draws.

The experiment (its learners, users, ``w_true`` draws and report) is described and implemented
in ``torchpref.reproduce.person_model``; this script is its command line, and its names are that
module's. Each run writes ``<out>/runs/<task>/<user>/<learner>/seed_<s>.json`` atomically and a
stopped sweep resumes (finished files are kept)::

    python experiments/person_model.py --out docs/results/person_model --seeds 3 --workers 2
    python experiments/person_model.py --out docs/results/person_model --report
    python experiments/person_model.py --quick --out /tmp/pm          # smoke run, seconds
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torchpref.reproduce.person_model import (  # noqa: F401 (the experiment's names, as before the move)
    BATCH,
    CHECKPOINTS,
    LEARNERS,
    ORACLE_BETAS,
    SAMPLES,
    TASKS,
    USERS,
    cells,
    draw_w_true,
    learner_options,
    learner_spec,
    pool_for,
    run_one,
    sweep,
    unknown_name,
    user_beta,
)
from torchpref.reproduce.person_model_report import (  # noqa: F401
    LABELS,
    at,
    fmt,
    load_runs,
    mean_se,
    plot_report,
    summarise,
    write_report,
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="docs/results/person_model", help="results folder")
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated tasks")
    parser.add_argument("--users", default=",".join(USERS), help="comma-separated users")
    parser.add_argument("--learners", default=",".join(LEARNERS), help="comma-separated learners")
    parser.add_argument("--seeds", type=int, default=3, help="w_true draws (seeds 0 .. S-1)")
    parser.add_argument("--workers", type=int, default=1, help="processes")
    parser.add_argument("--quick", action="store_true", help="tiny pools and M, N = 20: a smoke run")
    parser.add_argument("--report", action="store_true", help="only write the report from finished runs")
    parser.add_argument(
        "--checkpoints", default=None, help="N of the report's columns (default 50,100,200; quick: 10,20)"
    )
    args = parser.parse_args(argv)
    out = Path(args.out)
    if not args.report:
        split = [s.split(",") for s in (args.tasks, args.users, args.learners)]
        problem = unknown_name(*split)
        if problem:
            parser.error(problem)
        sweep(*split, args.seeds, out, quick=args.quick, workers=args.workers)
    default = "10,20" if args.quick else ",".join(map(str, CHECKPOINTS))
    checkpoints = tuple(int(v) for v in (args.checkpoints or default).split(","))
    print(write_report(out, checkpoints))
    if not args.quick:
        for path in plot_report(out):
            print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
