"""Row-chunked work that stays fast when the CPU is shared.

Torch's intra-op threads split every operation into one parallel region whose barrier waits
for its slowest thread; when another process holds a core, that thread is descheduled and each
of the thousands of small regions of a scoring pass waits for it (many times slower; the
measurements are in ``docs/results.md``). Here the parallelism is one level up instead: ``W``
persistent worker threads, each with a single intra-op thread, take row chunks from a shared
counter, so a descheduled worker delays only the chunk it holds while the others take the rest.
Each worker keeps scratch buffers across calls, so a call on fresh inputs allocates (and
page-faults) nothing per chunk.

Chunk boundaries depend only on the chunk size, never on the number of workers, so results are
bit-identical for any ``workers``.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import os
import queue
import threading
from collections.abc import Callable, Iterator, Sequence

import torch
from torch import Tensor

from .checks import check_integer
from .errors import ValidationError
from .resources import cpu_count as available_cpus

__all__ = [
    "Scratch",
    "available_cpus",
    "default_workers",
    "intra_op_threads",
    "map_rows",
    "map_rows_batched",
    "run_tasks",
    "single_threaded",
]


def default_workers() -> int:
    """Workers used when none are given.

    As many as torch would use intra-op threads (``torch.get_num_threads()``, which honours
    ``torch.set_num_threads`` and ``OMP_NUM_THREADS``), at most the CPUs this process may run on.
    """
    return max(1, min(torch.get_num_threads(), available_cpus()))


def check_workers(workers: int | None) -> int:
    """``workers`` as a positive int (``None``: :func:`default_workers`)."""
    if workers is None:
        return default_workers()
    return check_integer(workers, "workers")


@contextlib.contextmanager
def intra_op_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads in this thread, then restore the setting."""
    before = torch.get_num_threads()
    if before != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if before != n:
            torch.set_num_threads(before)


def single_threaded(fn: Callable) -> Callable:
    """Decorator: run ``fn`` with one intra-op thread in the calling thread.

    Heavy scoring inside still runs on :func:`map_rows` workers.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with intra_op_threads(1):
            return fn(*args, **kwargs)

    return wrapper


class Scratch:
    """Reusable buffers of one thread, grown on demand and kept across calls."""

    def __init__(self) -> None:
        self._buffers: dict[tuple, Tensor] = {}

    def get(self, slot: int, rows: int, cols: int, like: Tensor) -> Tensor:
        """A ``[rows, cols]`` buffer with ``like``'s dtype and device (contents undefined)."""
        key = (slot, like.dtype, like.device)
        buf = self._buffers.get(key)
        if buf is None or buf.numel() < rows * cols:
            buf = torch.empty(rows * cols, dtype=like.dtype, device=like.device)
            self._buffers[key] = buf
        return buf[: rows * cols].view(rows, cols)


_local = threading.local()


def _scratch() -> Scratch:
    if not hasattr(_local, "scratch"):
        _local.scratch = Scratch()
    return _local.scratch


class _Workers:
    """``n`` daemon threads with one intra-op thread each, fed from one job queue."""

    def __init__(self, n: int):
        self.size, self.pid = n, os.getpid()
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        ready = threading.Barrier(n + 1)
        before = torch.get_num_threads()
        self.threads = [
            threading.Thread(target=self._loop, args=(ready,), name=f"torchpref-worker-{i}", daemon=True)
            for i in range(n)
        ]
        for t in self.threads:
            t.start()
        ready.wait()
        # set_num_threads(1) in a worker also lowers the default that threads started later
        # inherit; put the caller's setting back once every worker has its own.
        torch.set_num_threads(before)

    def _loop(self, ready: threading.Barrier) -> None:
        torch.set_num_threads(1)
        _local.worker = True
        ready.wait()
        while True:
            job = self.jobs.get()
            job()


_pool: _Workers | None = None
_pool_lock = threading.Lock()


def _workers(n: int) -> _Workers:
    global _pool
    with _pool_lock:
        if _pool is None or _pool.size < n or _pool.pid != os.getpid():
            # a forked child has no threads; a larger request gets a larger pool (the old
            # threads stay idle on their queue)
            _pool = _Workers(max(n, _pool.size if _pool is not None and _pool.pid == os.getpid() else 0))
        return _pool


def map_rows(
    fn: Callable[[Tensor, Scratch, Tensor], None],
    x: Tensor,
    chunk: int,
    *,
    width: int = 1,
    workers: int | None = None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """Per-row statistics of ``x``, computed chunk by chunk.

    Args:
        fn: ``fn(x[s:e], scratch, out[:, s:e])`` writes the ``width`` statistics of each row
            of its chunk into the ``[width, e - s]`` view it gets (e.g. with
            ``torch.sum(..., out=out[0])``); it may use ``scratch.get(...)`` buffers and must not
            keep references to them. Few torch calls per chunk keep the workers from waiting
            on each other for Python's interpreter lock.
        x: ``N x ...`` rows.
        chunk: rows per chunk (fixes the results; the worker count does not).
        width: statistics per row.
        workers: threads that take chunks (``None``: :func:`default_workers`). CPU only; on
            other devices, and with one worker, the calling thread runs every chunk.
        dtype: dtype of the result (default ``x``'s).

    Returns:
        ``[width, N]`` statistics on ``x``'s device.

    >>> def norms(rows, scratch, out):
    ...     torch.linalg.vector_norm(rows, dim=1, out=out[0])
    >>> map_rows(norms, torch.tensor([[3.0, 4.0], [1.0, 0.0], [0.0, 2.0]]), chunk=2, workers=2)
    tensor([[5., 1., 2.]])
    """
    return map_rows_batched(
        lambda _, rows, scratch, out: fn(rows, scratch, out),
        [x],
        chunk,
        width=width,
        workers=workers,
        dtype=dtype,
    )[0]


def map_rows_batched(
    fn: Callable[[int, Tensor, Scratch, Tensor], None],
    xs: Sequence[Tensor],
    chunk: int,
    *,
    width: int = 1,
    workers: int | None = None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """Per-row statistics of ``G`` groups of ``N`` rows, as ``G x (row chunks)`` work items.

    :func:`map_rows` is the ``G = 1`` case. The workers take ``(group, chunk)`` items from one
    shared counter (group-major), so many small groups keep every worker busy; each item's
    chunk boundaries are those :func:`map_rows` would use on that group alone, so a group's
    statistics are bit-identical to its own :func:`map_rows` call, for any ``workers``.

    Args:
        fn: ``fn(g, xs[g][s:e], scratch, out[g, :, s:e])``, as in :func:`map_rows` plus the
            group index ``g``.
        xs: ``G`` tensors of ``N x ...`` rows (the same tensor may repeat: ``[psi] * G`` scores
            one shared pool per group), or one ``G x N x ...`` tensor.
        chunk: rows per chunk.
        width: statistics per row.
        workers: threads that take items (``None``: :func:`default_workers`).
        dtype: dtype of the result (default ``xs[0]``'s).

    Returns:
        ``[G, width, N]`` statistics on ``xs[0]``'s device.

    >>> def norms(g, rows, scratch, out):
    ...     torch.linalg.vector_norm(rows, dim=1, out=out[0])
    >>> map_rows_batched(norms, [torch.tensor([[3.0, 4.0]]), torch.tensor([[0.0, 2.0]])], chunk=1)
    tensor([[[5.]],
    <BLANKLINE>
            [[2.]]])
    """
    xs = list(xs)
    if not xs:
        raise ValidationError("map_rows_batched needs at least one group of rows (xs is empty)")
    n, device = xs[0].shape[0], xs[0].device
    if any(x.shape[0] != n or x.device != device for x in xs):
        raise ValidationError(
            "every group needs the same number of rows on one device; got "
            f"{[(tuple(x.shape), str(x.device)) for x in xs]}"
        )
    out = torch.empty(len(xs), width, n, dtype=dtype or xs[0].dtype, device=device)
    per_group = -(-n // chunk)  # chunks of one group
    items = len(xs) * per_group

    def item(i: int, scratch: Scratch) -> None:
        g, s = divmod(i, per_group)
        s *= chunk
        fn(g, xs[g][s : s + chunk], scratch, out[g, :, s : s + chunk])

    _run_items(item, items, workers, device.type == "cpu")
    return out


def _run_items(item: Callable[[int, Scratch], None], items: int, workers: int | None, on_cpu: bool) -> None:
    """``item(i, scratch)`` for ``i < items``, taken from one shared counter by the workers."""
    workers = min(check_workers(workers), items)
    if not on_cpu or workers <= 1 or getattr(_local, "worker", False):
        with intra_op_threads(1) if on_cpu else contextlib.nullcontext():
            for i in range(items):
                item(i, _scratch())
        return

    counter = itertools.count()
    errors: list[BaseException] = []
    done = threading.Semaphore(0)

    def job() -> None:
        try:
            # a caller's set_num_threads can reach the workers; each job runs single-threaded
            if torch.get_num_threads() != 1:
                torch.set_num_threads(1)
            scratch = _scratch()
            while not errors:
                i = next(counter)  # next() on a count is atomic under the GIL
                if i >= items:
                    break
                item(i, scratch)
        except BaseException as err:  # re-raised in the caller
            errors.append(err)
        finally:
            done.release()

    pool = _workers(workers)
    before = torch.get_num_threads()
    for _ in range(workers):
        pool.jobs.put(job)
    finished = 0
    try:
        for _ in range(workers):
            done.acquire()
            finished += 1
    except BaseException as err:  # Ctrl-C (KeyboardInterrupt) while the workers compute
        # Stop them taking new items and wait until each has left native code: a daemon thread
        # still inside torch when the interpreter exits is killed mid-call and aborts the process
        # ("terminate called without an active exception").
        errors.append(err)
        _drain(done, workers - finished)
        raise
    # a worker's set_num_threads(1) also lowers the default of threads started later
    torch.set_num_threads(before)
    if errors:
        raise errors[0]


def _drain(done: threading.Semaphore, count: int) -> None:
    """Acquire ``done`` ``count`` times; a further Ctrl-C while waiting is ignored (one chunk)."""
    while count:
        try:
            done.acquire()
            count -= 1
        except KeyboardInterrupt:
            continue


def run_tasks(
    tasks: Sequence[Callable[[], object]], workers: int | None = None, device: str | torch.device = "cpu"
) -> list:
    """Run independent callables on the worker threads, each with one intra-op thread.

    For a few medium-sized jobs (training the members of an ensemble, say) that would otherwise
    run one after another with torch's intra-op threads, whose barriers stall when another
    process holds a core. Each task runs single-threaded whatever the worker count, so results
    do not depend on ``workers``.

    Args:
        tasks: callables without arguments; they must not share mutable state.
        workers: threads (``None``: :func:`default_workers`); with one, inside a worker, or
            for a ``device`` other than the CPU, the calling thread runs them in order.
        device: where the tasks compute.

    Returns:
        The tasks' results, in order. The first exception a task raised is re-raised.

    >>> run_tasks([lambda: 1 + 1, lambda: torch.ones(2).sum().item()], workers=2)
    [2, 2.0]
    """
    tasks = list(tasks)
    results: list = [None] * len(tasks)

    def item(i: int, scratch: Scratch) -> None:
        results[i] = tasks[i]()

    if tasks:
        _run_items(item, len(tasks), workers, torch.device(device).type == "cpu")
    return results
