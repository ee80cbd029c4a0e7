"""``torchpref reproduce``: run one of the paper's experiments, then write its tables and plots."""

from __future__ import annotations

import shlex
import sys

from .common import UsageError

NAME = "reproduce"
EXPERIMENTS = (
    "lds",
    "tasks",
    "batch-size",
    "query-times",
    "same-work",
    "person-model",
)  # torchpref.reproduce's


def add_parser(sub) -> None:
    """Add ``reproduce`` and its options to the ``subparsers`` object ``sub``."""
    p = sub.add_parser(
        NAME,
        help="reproduce a result of the paper (runs, tables, plots)",
        description="Run the experiment's missing runs (each one JSON, resumable), then write its "
        "Markdown tables and PNG/SVG plots into OUT/NAME. Configs: torchpref/reproduce/configs/NAME.toml.",
    )
    p.add_argument(
        "name",
        metavar="NAME",
        help=f"the experiment: {', '.join(EXPERIMENTS)}, or a path to a config .toml",
    )
    p.add_argument(
        "--quick", action="store_true", help="the config's [quick] section: tiny pools, M, N, seeds"
    )
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..S-1 (default: the config's)")
    p.add_argument("--out", default="results", help="the results folder")
    p.add_argument("--workers", type=int, default=1, help="runs at once (processes or Ray tasks)")
    p.add_argument("--backend", default="process", choices=("process", "ray"), help="where runs execute")
    p.add_argument(
        "--address",
        default=None,
        help="with --backend ray: join the running Ray cluster whose head is at this address "
        "(HOST:PORT, as `ray start --head` prints) and run there; it is left running "
        "(default: start a local Ray of --workers CPUs and stop it after)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing; rebuild the tables and plots from the runs there",
    )
    p.set_defaults(func=execute)


def execute(args) -> int:
    """Run the experiment and print where its report went; 1 if a run failed."""
    from torchpref.reproduce import reproduce

    if args.seeds is not None and args.seeds < 1:
        raise UsageError(f"--seeds must be positive, got {args.seeds}")
    if args.workers < 1:
        raise UsageError(f"--workers must be positive, got {args.workers}")
    if args.address and args.backend != "ray":
        raise UsageError("--address names a Ray cluster; add --backend ray")
    argv = [args.name, *(["--quick"] if args.quick else [])]
    if args.seeds is not None:
        argv += ["--seeds", str(args.seeds)]
    if args.out != "results":  # where the runs are is part of rerunning them in place
        argv += ["--out", str(args.out)]
    result = reproduce(
        args.name,
        quick=args.quick,
        seeds=args.seeds,
        out=args.out,
        workers=args.workers,
        backend=args.backend,
        address=args.address,
        progress=not args.no_progress,
        command="torchpref reproduce " + shlex.join(argv),
        report_only=args.report_only,
    )
    for run, message in result["failed"]:
        print(f"error: run {getattr(run, 'path', run)} failed: {message}", file=sys.stderr)
    print(
        f"{result['ran']} runs done, {result['existing']} already there, {len(result['failed'])} failed; "
        f"report: {result['report']}"
    )
    return 1 if result["failed"] else 0
