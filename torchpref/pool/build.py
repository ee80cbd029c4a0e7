"""The locked, resumable build: chunks simulated (here, in worker processes or on Ray) and written.

Builders of one pool directory take an exclusive ``flock`` on its ``.lock`` (:func:`pool_lock`),
so concurrent builds wait for each other and share the finished chunks. A resumed build keeps
every chunk file that verifies against its own metadata and rebuilds the others.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ..errors import PoolError, PoolNotFoundError
from ..workers import run_processes, run_ray
from . import simulate
from .assemble import drop_identical, pair_indices
from .format import (
    FIX,
    LOCK_FILE,
    MANIFEST,
    PAIRS_FILE,
    Damage,
    chunk_name,
    chunk_path,
    file_metadata,
    one_line,
    read_manifest_file,
    read_safetensors,
    remove_chunks_beyond,
    remove_stale_temporaries,
    write_chunk,
    write_json,
    write_tensors,
)
from .layout import Layout
from .plan import PoolPlan, check_size, describe_pool, pool_identity
from .simulate import worker_chunk

if TYPE_CHECKING:
    from ..envs import Task
    from .query_pool import QueryPool

try:  # POSIX only; elsewhere builds of one pool are not serialised
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)


def build_locked(
    plan: PoolPlan,
    task,
    directory: Path,
    workers: int,
    backend: str,
    progress: bool,
    device,
    load: Callable[[Path, Any], QueryPool],
    *,
    replace_foreign: bool = False,
    desc: str | None = None,
) -> tuple[QueryPool, bool]:
    """``QueryPool.build`` once the lock on ``directory`` is held.

    Args:
        plan: what to build.
        task: the task the plan is of.
        directory: the pool directory (its lock held).
        workers: processes (or Ray tasks in flight) that simulate chunks.
        backend: ``"process"`` or ``"ray"``.
        progress: show a progress bar.
        device: where the loaded pool goes.
        load: ``load(directory, device=device)`` reads the finished pool (``QueryPool.load``).
        replace_foreign: replace another pool or a damaged manifest there (a cache entry)
            instead of refusing.
        desc: the progress bar's label.

    Returns:
        ``(pool, reused)``: reused when a complete pool that verifies was already there.
    """
    manifest_path = directory / MANIFEST
    manifest = plan.manifest()
    old = None
    if manifest_path.exists() or manifest_path.is_symlink():
        try:
            old = read_manifest_file(directory)
            same = pool_identity(old) == pool_identity(manifest)
        except PoolNotFoundError:
            old = None
        except (PoolError, KeyError, TypeError) as err:
            if not replace_foreign:
                raise PoolError(
                    f"pool {directory} has a damaged {MANIFEST} ({one_line(err)}); "
                    f"remove {manifest_path} and run the build again (chunks that verify are kept)"
                ) from None
            old = None
        else:
            if not same and not replace_foreign:
                raise PoolError(
                    f"{directory} holds another pool ({describe_pool(old)}); "
                    f"choose another directory to build {describe_pool(manifest)}"
                )
            old = old if same else None
    enough = old is not None and (old.get("trajectories") is True or not plan.trajectories)
    if enough and old.get("complete", True) is True:
        try:  # the usual case of a second builder: the pool is there, and verifies
            return load(directory, device=device), True
        except PoolError as err:
            log.warning("rebuilding the damaged parts of pool %s: %s", directory, one_line(err))
    if manifest_path.is_dir() and not manifest_path.is_symlink():
        manifest_path.rmdir()  # only when empty (else rmdir fails and says so)
    manifest["complete"] = False
    write_json(manifest_path, manifest)
    remove_stale_temporaries(directory)
    remove_chunks_beyond(directory, plan.num_chunks)
    layout = Layout.for_plan(directory, manifest)
    infos: dict[int, dict[str, Any]] = {}
    todo = []
    for i in range(plan.num_chunks):
        if not chunk_path(directory, i).exists():
            todo.append(i)
            continue
        try:
            infos[i] = layout.check_kept_chunk(i)
        except Damage as err:
            log.warning("rebuilding %s of pool %s: it %s", chunk_name(i), directory, err)
            todo.append(i)
    started = time.perf_counter()
    run_chunks(
        plan,
        task,
        todo,
        directory=directory,
        workers=workers,
        backend=backend,
        progress=progress,
        on_written=infos.__setitem__,
        desc=desc,
    )
    manifest["chunk_info"] = [infos[i] for i in range(plan.num_chunks)]
    if plan.trajectories:
        manifest["trajectory_shape"] = _chunk_trajectory_shape(chunk_path(directory, 0))
    if plan.pairs_from is not None:
        layout = Layout.for_plan(directory, manifest)
        chunks = [layout.read_chunk(i) for i in range(plan.num_chunks)]
        table = torch.cat([c["features"] for c in chunks])[:, 0]
        del chunks
        pairs, dropped = drop_identical(table, pair_indices(plan))
        metadata = file_metadata(plan.seed, None, "pairs", plan.spec["task"])
        manifest["pairs_info"] = write_tensors(directory / PAIRS_FILE, {"pairs": pairs}, metadata)
        manifest["dropped_identical"] = dropped
    manifest["complete"] = True
    manifest["build_seconds"] = round(time.perf_counter() - started, 3)
    write_json(manifest_path, manifest)
    return load(directory, device=device), False


def _chunk_trajectory_shape(path: Path) -> dict[str, int | None]:
    """``trajectory_shape`` read from a chunk file's header (its tensors are checked on load)."""
    try:
        entries = read_safetensors(path).entries
        steps, state_dim = entries["states_varying"][1][2], entries["states_columns"][1][0]
    except (Damage, KeyError, IndexError):
        raise PoolError(f"{path} holds no well-formed trajectories; {FIX}") from None
    action_dim = entries["actions"][1][3] if "actions" in entries else None
    return {"steps": steps, "state_dim": state_dim, "action_dim": action_dim}


@contextlib.contextmanager
def pool_lock(directory: Path, progress: bool = False) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``directory/.lock`` (not re-entrant: never nest it)."""
    if fcntl is None:  # pragma: no cover
        yield
        return
    fd = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if progress:
                print(f"waiting for another build of the pool in {directory}", file=sys.stderr)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def run_chunks(
    plan: PoolPlan,
    task: Task,
    todo: Iterable[int],
    *,
    directory=None,
    workers=1,
    backend="process",
    progress=False,
    on_written: Callable[[int, dict[str, Any]], None] | None = None,
    desc: str | None = None,
):
    """Simulate the chunks in ``todo``; write them to ``directory`` if given, else return them.

    Each written chunk's ``{"rows", "sha256"}`` goes to ``on_written``. Local worker processes
    are terminated when this raises (an error, Ctrl-C, or SIGTERM, which becomes ``SystemExit``
    while the workers run), and die on their own if this process is killed.
    """
    from tqdm.auto import tqdm

    todo = list(todo)
    check_size("workers", workers)
    results: dict[int, dict[str, Tensor]] = {}
    bar = tqdm(
        total=sum(plan.chunk_rows(i) for i in todo),
        unit="pair" if plan.sides == 2 else "traj",
        desc=desc or f"pool {plan.spec['task']}",
        disable=not progress,
        leave=False,
    )

    def finish(index: int, chunk: dict[str, Tensor]) -> None:
        if directory is not None:
            info = write_chunk(
                directory, index, chunk, seed=plan.seed, kind=plan.kind, task=plan.spec["task"]
            )
            if on_written is not None:
                on_written(index, info)
        else:
            results[index] = chunk
        bar.update(plan.chunk_rows(index))

    args = [
        (plan.spec["task"], plan.spec["options"], plan.seed, i, plan.chunk_rows(i), plan.sides)
        + (plan.trajectories,)
        for i in todo
    ]
    try:
        if backend == "ray":
            run_ray(worker_chunk, args, workers, lambda i, chunk: finish(args[i][3], chunk))
        elif backend != "process":
            raise PoolError(f"unknown pool backend '{backend}'; known: process, ray")
        elif workers == 1 or len(args) <= 1:
            for a in args:
                finish(a[3], simulate.simulate_chunk(task, *a[2:]))
        else:
            run_processes(worker_chunk, args, workers, lambda i, chunk: finish(args[i][3], chunk))
    finally:
        bar.close()
    return results
