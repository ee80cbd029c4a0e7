"""``torchpref run``'s pool: a saved one (``--pool DIR``) checked against the flags, or the cached one.

Before a pool is built the run's memory is checked with the task's real dimensions
(:func:`torchpref.cli.run_checks.check_task_memory`) and a slow build is announced, or refused
above :data:`REFUSE_BUILD_SECONDS` unless ``--yes``, with the faster routes named.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from . import preflight
from .common import RUN_DEFAULTS, UsageError, make_task
from .run_checks import check_task_memory, settings_of

SLOW_BUILD_SECONDS = 30.0  # a build estimated longer than this is announced with the faster routes
REFUSE_BUILD_SECONDS = 600.0  # and one longer than this is refused unless --yes


def saved_pool_task(args):
    """The task a saved pool (``--pool DIR``) was built for, from its manifest.

    The flags given with ``--pool`` are checked against the manifest.
    """
    from torchpref import envs
    from torchpref.errors import PoolNotFoundError
    from torchpref.pool import read_manifest

    try:
        m = read_manifest(args.pool)
    except PoolNotFoundError as err:
        why = re.search(r"\(([^()]*)\)$", str(err))  # "no pool in DIR (no such directory)": the reason
        raise UsageError(f"--pool {args.pool}: no pool there ({why.group(1) if why else err})") from None
    name, options = m["task"], dict(m.get("options") or {})
    given = {"task": args.task, "pool_size": args.pool_size, "pool_seed": args.pool_seed}
    saved = {"task": name, "pool_size": m.get("size"), "pool_seed": m.get("seed")}
    for key, value in given.items():
        if value is not None and value != saved[key]:
            raise UsageError(
                f"--{key.replace('_', '-')} {value} conflicts with the pool in {args.pool} "
                f"(built with {saved[key]})"
            )
    if name is None:  # features computed elsewhere: no task
        if args.task_dim is not None:
            raise UsageError(f"--task-dim does not apply to the pool in {args.pool} (it has no task)")
        return None, int(m.get("size") or 0)
    if args.task_dim is not None and options.get("dim") != args.task_dim:
        raise UsageError(
            f"--task-dim {args.task_dim} conflicts with the pool in {args.pool} (built with {options})"
        )
    if envs.is_import_path(name):  # the manifest names code: import it only when the user does
        if args.task is None:
            raise UsageError(
                f"the pool in {args.pool} was built for the task '{name}', imported from code; "
                f"pass --task {name} to load it (a pool's manifest never makes torchpref import code)"
            )
        task = make_task(name, args.task_dim)
    else:
        task = envs.make(name, **options)
    size = m.get("size")
    if size is None and m.get("pairs_from"):
        size = m["pairs_from"] * (m["pairs_from"] - 1) // 2
    return task, int(size or 0)


def resolve_pool(args, device):
    """The run's pool, as an :class:`~torchpref.experiment.OpenedPool`.

    A saved one (``--pool``) or the cached one for task, size and seed, after the memory check and
    the slow-build note.
    """
    from torchpref.experiment import OpenedPool, open_pool, pool_size_of
    from torchpref.pool import QueryPool

    if args.pool:
        task, size = saved_pool_task(args)
        if task is not None:
            check_task_memory(args, task, size, ("--pool", args.pool))
        pool = QueryPool.load(args.pool, spec=None if task is None else task.spec(), device=device)
        return OpenedPool(pool, task, "loaded", Path(args.pool), 0.0)

    def before_build(task, size, seed, pairs_from):
        check_task_memory(args, task, pool_size_of(vars(args)))
        refuse = None if getattr(args, "yes", True) else REFUSE_BUILD_SECONDS
        warn_slow_build(task, size, seed, pairs_from=pairs_from, what="the pool", faster=True, refuse=refuse)

    task = make_task(args.task if args.task is not None else RUN_DEFAULTS["task"], args.task_dim)
    return open_pool(
        settings_of(args), task=task, device=device, progress=not args.quiet, before_build=before_build
    )


def warn_slow_build(
    task, size, seed, *, pairs_from=None, what="the pool", faster=False, limit=None, refuse=None
) -> float | None:
    """Print to stderr how long building a pool will take, if it is not cached and takes long.

    The time is the simulation, extrapolated from a few simulated trajectories, plus writing and
    hashing the chunks (``preflight.build_seconds``).

    Args:
        task: the task.
        size: K pairs (with ``pairs_from``: a subsample, or None for all pairs).
        seed: the pool seed.
        pairs_from: N trajectories whose pairs make the pool.
        what: the pool's name in the message.
        faster: name the faster routes (``torchpref pool`` ahead, ``--pairs-from``).
        limit: seconds above which the build is announced (default ``SLOW_BUILD_SECONDS``).
        refuse: seconds above which the build is refused (``None``: never).

    Returns:
        The estimate in seconds, or None when the pool is cached.

    Raises:
        UsageError: the estimate is above ``refuse``; the message names ``--yes`` and the faster
            routes.
    """
    from torchpref.pool import cache_entry

    directory, complete = cache_entry(task, size, seed, pairs_from=pairs_from)
    if complete:
        return None
    seconds = preflight.build_seconds(task, size, pairs_from=pairs_from, seed=seed)
    if seconds <= (SLOW_BUILD_SECONDS if limit is None else limit):
        return seconds
    count = f"all pairs of {pairs_from} trajectories" if pairs_from is not None else f"{size} pairs"
    about, took = f"{what} ({count} of task '{task.name}')", _duration(seconds)
    routes = ""
    if faster:
        dim = f" --task-dim {task.feature_dim}" if task.name in _variable_dim() else ""
        if pairs_from is not None:
            sizes = f" --pairs-from {pairs_from}" + (f" --size {size}" if size is not None else "")
            other = ""
        else:
            n = max(2, int((2 * size) ** 0.5) + 1)  # N (N - 1) / 2 >= K
            sizes = f" --size {size}"
            other = (
                f", or pass --pairs-from {n} (all pairs of {n} trajectories: {n} simulations, not {2 * size})"
            )
        routes = (
            f"faster: build it ahead with `torchpref pool --task {task.name}{dim}{sizes} --out DIR "
            f"--workers N` and pass --pool DIR{other}"
        )
    if refuse is not None and seconds > refuse:
        raise UsageError(
            f"building {about} would take about {took}; pass --yes to build it anyway"
            + (f", or {routes}" if routes else "")
        )
    note = f"note: building {about} will take about {took}, once"
    note += f"; {routes}" if routes else f" (cached in {directory}); --holdout 0 skips it"
    print(note, file=sys.stderr)
    return seconds


def _variable_dim():
    from torchpref import envs

    return envs.VARIABLE_DIM


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
