"""``torchpref pool``: build a query pool on disk, or verify one (``--verify DIR``).

``--trajectories`` also stores each trajectory's recorded states (and actions) in the pool.
"""

from __future__ import annotations

import json
import time

from . import preflight
from .common import RUN_DEFAULTS, UsageError, make_task

NAME = "pool"


def add_parser(sub) -> None:
    """Add ``pool`` and its options to the ``subparsers`` object ``sub``."""
    p = sub.add_parser(NAME, help="build a query pool on disk, or verify one")
    p.add_argument("--task", default=None, help="task name or module:factory path (required to build)")
    p.add_argument(
        "--task-dim",
        type=int,
        default=None,
        help="feature dimension (tasks of variable dimension: lds; default 4)",
    )
    p.add_argument("--size", type=int, default=None, help="K pairs (with --pairs-from: a subsample)")
    p.add_argument("--seed", type=int, default=0, help="the pool seed")
    p.add_argument("--out", default=None, help="pool directory (required to build)")
    p.add_argument("--workers", type=int, default=1, help="simulation processes (or Ray tasks) at once")
    p.add_argument("--pairs-from", type=int, default=None, help="all pairs of N simulated trajectories")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="pairs per chunk (default: 10000 for torch tasks, 500 for simulators)",
    )
    p.add_argument("--backend", default="process", help="process (local) or ray")
    p.add_argument(
        "--trajectories",
        action="store_true",
        help="also store each trajectory's recorded states (and actions) in the pool, for learned "
        "features; worth it for simulators (lunar_lander, swimmer, tosser), the torch tasks are "
        "re-simulated when nothing is stored",
    )
    p.add_argument(
        "--verify",
        default=None,
        metavar="DIR",
        help="check the pool in DIR on its own (manifest, chunks, tensors) instead of building",
    )
    p.add_argument(
        "--from-file",
        default=None,
        metavar="FILE",
        help="make the pool from features computed elsewhere: FILE.npz (phi_a, phi_b [K, d]; or psi; "
        "or phi [N, d] with pairs [K, 2]; optional inputs, ids) or FILE.csv (columns a_0.., b_0.., "
        "optional id); the pool has no task",
    )
    p.set_defaults(func=execute)


def execute(args) -> int:
    """Build the pool ``args`` describe (or verify ``--verify DIR``) and print a summary."""
    if args.trajectories and (args.verify is not None or args.from_file is not None):
        flag = "--verify" if args.verify is not None else "--from-file"
        raise UsageError(f"--trajectories applies to building a pool from a task, not to {flag}")
    if args.verify is not None:
        return verify(args.verify)
    if args.from_file is not None:
        return from_file(args)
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
        trajectories=args.trajectories,
    )
    seconds = time.perf_counter() - start
    raw = pool.raw_trajectories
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
                "trajectories": raw is not None,
                "trajectory_bytes": 0 if raw is None else raw.nbytes,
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


def from_file(args) -> int:
    """Write the pool of the features in ``--from-file FILE`` to ``--out``, verified."""
    if args.out is None:
        raise UsageError("--out is required with --from-file (the pool directory to write)")
    for flag in ("task", "task_dim", "size", "pairs_from", "chunk_size"):
        if getattr(args, flag) is not None:
            raise UsageError(
                f"--{flag.replace('_', '-')} does not apply to --from-file (the file sets the pool)"
            )
    preflight.check_writable(args.out, "--out", directory=True)

    from pathlib import Path

    from torchpref.errors import PoolError
    from torchpref.pool import MANIFEST, QueryPool, read_feature_file, verify_pool

    if (Path(args.out) / MANIFEST).exists():
        raise UsageError(f"--out {args.out} already holds a pool; choose another directory")
    start = time.perf_counter()
    arrays = read_feature_file(args.from_file)
    try:
        pool = QueryPool.from_features(**arrays, meta={"source": f"file {Path(args.from_file).name}"})
    except PoolError as err:
        raise PoolError(f"{args.from_file}: {err}") from None
    pool.save(args.out)
    report = verify_pool(args.out)
    print(
        json.dumps(
            {
                "pool": args.out,
                "task": None,
                "source": pool.manifest["source"],
                "pairs": len(pool),
                "dropped_identical": pool.manifest["dropped_identical"],
                "feature_dim": pool.dim,
                "kind": report["kind"],
                "seconds": round(time.perf_counter() - start, 3),
            }
        )
    )
    return 0


def verify(directory: str) -> int:
    """Check the pool in ``directory`` with ``torchpref.pool.verify_pool`` and print one line.

    Returns:
        0 when the pool is sound; a ``PoolError`` (a ``ValueError``) propagates to ``main``,
        which prints it as one line and returns 2.
    """
    from torchpref.pool import verify_pool
    from torchpref.resources import human_bytes

    report = verify_pool(directory)
    stored = ""  # a pool without trajectories keeps the line it always had
    if report["trajectories"]:
        stored = f", trajectories stored ({human_bytes(report['trajectory_bytes'])})"
    print(
        f"pool {directory} is sound: {_count(report['chunks'], 'chunk')}, "
        f"{_count(report['rows'], 'row')}{stored}, "
        f"checked in {report['seconds']:.2f} s"
    )
    return 0


def _count(n: int, word: str) -> str:
    """``1 chunk``, ``3 chunks``."""
    return f"{n} {word}{'' if n == 1 else 's'}"
