"""``torchpref pool``: build a query pool on disk, or verify one (``--verify DIR``)."""

from __future__ import annotations

import json
import time

from . import preflight
from .common import RUN_DEFAULTS, UsageError, make_task

NAME = "pool"


def add_parser(sub) -> None:
    """Add ``pool`` and its options to the ``subparsers`` object ``sub``."""
    p = sub.add_parser(NAME, help="build a query pool on disk, or verify one")
    p.add_argument("--task", default=None, help="task name (required to build)")
    p.add_argument("--task-dim", type=int, default=None)
    p.add_argument("--size", type=int, default=None, help="K pairs (with --pairs-from: a subsample)")
    p.add_argument("--seed", type=int, default=0, help="the pool seed")
    p.add_argument("--out", default=None, help="pool directory (required to build)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--pairs-from", type=int, default=None, help="all pairs of N simulated trajectories")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="pairs per chunk (default: 10000 for torch tasks, 500 for simulators)",
    )
    p.add_argument("--backend", default="process", help="process (local) or ray")
    p.add_argument(
        "--verify",
        default=None,
        metavar="DIR",
        help="check the pool in DIR on its own (manifest, chunks, tensors) instead of building",
    )
    p.set_defaults(func=execute)


def execute(args) -> int:
    """Build the pool ``args`` describe (or verify ``--verify DIR``) and print a summary."""
    if args.verify is not None:
        return verify(args.verify)
    for flag in ("task", "out"):
        if getattr(args, flag) is None:
            raise UsageError(f"--{flag} is required to build a pool (or pass --verify DIR to check one)")
    _check_build_arguments(args)
    if args.size is None and args.pairs_from is None:
        raise UsageError("give --size (independent pairs) or --pairs-from (all pairs of N trajectories)")
    preflight.check_writable(args.out, "--out", directory=True)

    from torchpref.pool import QueryPool

    task = make_task(args.task, args.task_dim)
    _check_build_memory(args, task)
    start = time.perf_counter()
    pool = QueryPool.build(
        task,
        args.out,
        args.size,
        args.seed,
        pairs_from=args.pairs_from,
        chunk_size=args.chunk_size,
        workers=args.workers,
        backend=args.backend,
        progress=True,
    )
    seconds = time.perf_counter() - start
    print(
        json.dumps(
            {
                "pool": args.out,
                "task": task.name,
                "pairs": len(pool),
                "seconds": round(seconds, 3),
                "kind": pool.manifest["kind"],
                "workers": args.workers,
                "backend": args.backend,
            }
        )
    )
    return 0


def _check_build_arguments(args) -> None:
    """Counts and seeds, each named by its flag, before the task is built."""
    for flag in ("size", "pairs_from", "chunk_size", "workers", "task_dim"):
        preflight.check_int(getattr(args, flag), f"--{flag.replace('_', '-')}")
    preflight.check_int(
        args.seed, "--seed", low=0, high=preflight.SEED_LIMIT, why=" for 64-bit random generators"
    )
    if args.pairs_from is not None and args.pairs_from < 2:
        raise UsageError(f"--pairs-from needs at least 2 trajectories, got {args.pairs_from}")
    # lower bounds (at least one feature), so absurd sizes fail before torch loads
    preflight.check_memory_by_dims(
        lambda z, d: _needs(args, z, d),
        (0, args.task_dim or 1),
        (0, RUN_DEFAULTS["task_dim"]),
        args.task_dim,
        "this pool",
        floor=True,
    )


def _needs(args, input_dim: int, feature_dim: int) -> dict[str, tuple[str, int]]:
    """Memory the pool needs, under the flag that sets it."""
    needs = {}
    if args.pairs_from is not None:
        # the trajectories alone, then the pairs (all of them, or the --size subsample)
        trajectories = preflight.pool_bytes(input_dim, feature_dim, 0, args.pairs_from)
        needs["--pairs-from"] = (str(args.pairs_from), trajectories)
        pairs = preflight.pool_bytes(input_dim, feature_dim, args.size, args.pairs_from) - trajectories
        flag, value = ("--size", args.size) if args.size is not None else ("--pairs-from", args.pairs_from)
        if flag == "--pairs-from":
            needs["--pairs-from"] = (str(value), trajectories + pairs)
        else:
            needs[flag] = (str(value), pairs)
    elif args.size is not None:
        needs["--size"] = (str(args.size), preflight.pool_bytes(input_dim, feature_dim, args.size))
    return needs


def _check_build_memory(args, task) -> None:
    """The memory check with the task's real dimensions; names --task-dim where it is the cause."""
    z, d = task.input_dim, task.feature_dim
    default = RUN_DEFAULTS["task_dim"]
    preflight.check_memory_by_dims(
        lambda z, d: _needs(args, z, d),
        (z, d),
        (max(z - (d - default), 0), default),
        args.task_dim,
        "this pool",
    )


def verify(directory: str) -> int:
    """Check the pool in ``directory`` with ``torchpref.pool.verify_pool`` and print one line.

    Returns:
        0 when the pool is sound; a ``PoolError`` (a ``ValueError``) propagates to ``main``,
        which prints it as one line and returns 2.
    """
    from torchpref.pool import verify_pool

    report = verify_pool(directory)
    print(
        f"pool {directory} is sound: {report['chunks']} chunks, {report['rows']} rows, "
        f"checked in {report['seconds']:.2f} s"
    )
    return 0
