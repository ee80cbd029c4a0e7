"""Worker processes: local pools and Ray, for work that runs one call per task.

Pools (chunk simulation), clips (rendering) and sweeps share this module, so that every worker
process of torchpref is started, signalled and stopped the same way:

- :func:`run_processes` runs ``fn(*calls[i])`` in new worker processes and hands each result
  to ``finish(i, result)`` in this process as it arrives (in completion order). The workers run
  :func:`worker_init`: this process's environment, one torch thread, Ctrl-C left to the parent,
  and death with the parent (a watch thread), so a killed parent leaves no orphans. While they
  run, SIGTERM becomes ``SystemExit(143)`` (:func:`sigterm_raises`); on any exception, Ctrl-C
  included, the queued calls are cancelled and the workers terminated (:func:`stop_workers`)
  before it propagates.
- :func:`run_ray` runs the same calls as Ray tasks, at most ``workers`` in flight, on the Ray
  that :func:`join_ray` connects to; SIGTERM (``SystemExit(143)``) and Ctrl-C end it as they
  end :func:`run_processes`.
- :func:`join_ray` is the one place that connects torchpref to Ray (the study's round worker
  uses it too): a cluster's head, or a local Ray on loopback, with this process's own SIGTERM
  and Ctrl-C handlers kept.
- :func:`process_pool` is the executor :func:`run_processes` uses, for callers that submit work
  themselves (then wrap the loop in :func:`sigterm_raises` and call :func:`stop_workers` on an
  exception).

Workers are forked from one server process that has imported torch (multiprocessing's
"forkserver", started by this process's first pool and kept until it ends), not spawned as
new interpreters: a pool's start then costs no import of torch (2 to 3 CPU s) in each worker.
The server is single-threaded, so forking it is safe where forking this process (torch's
threads, a server's) is not. A fork of this process forks its workers from the same server
(while it runs). Each worker takes the environment, folder, stdout and stderr of the process
that started its pool, as they are then (:func:`worker_args`). Where there is no forkserver
(Windows) the workers are spawned.

``fn`` must be a module-level function (workers import it by name) whose arguments and result
pickle.

>>> results = {}
>>> run_processes(divmod, [(7, 2), (9, 4)], 1, results.__setitem__)
>>> results
{0: (3, 1), 1: (2, 1)}
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import torch

from .errors import MissingDependencyError

__all__ = [
    "CallerStdio",
    "die_with_parent",
    "join_ray",
    "process_pool",
    "run_processes",
    "run_ray",
    "sigterm_raises",
    "stop_workers",
    "worker_args",
    "worker_context",
    "worker_init",
]


def worker_init(
    parent: int | None = None, environ: dict[str, str] | None = None, stdio: CallerStdio | None = None
) -> None:
    """Set up a worker process: one torch thread, Ctrl-C left to the parent, death with ``parent``.

    Args:
        parent: the parent's process id (``os.getpid()`` there); None: outlive it.
        environ: the parent's environment (``dict(os.environ)``), to take instead of this
            process's (a forked worker has its fork server's); None: keep this one.
        stdio: the parent's stdout and stderr (:class:`CallerStdio`), to write to instead of
            this process's (a forked worker has its fork server's); None: keep these.
    """
    if environ is not None:
        os.environ.clear()
        os.environ.update(environ)
    for fd, sent in zip((1, 2), stdio.fds if stdio is not None else ()):
        if sent is not None and sent != fd:
            os.dup2(sent, fd)
            os.close(sent)
    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent is not None:
        die_with_parent(parent)


class CallerStdio:
    """This process's stdout and stderr (file descriptors 1 and 2) for a worker it starts.

    Pickled into a worker's start (``multiprocessing``), the two descriptors go with it, and
    :func:`worker_init` makes them the worker's own: its output goes where the starting
    process's goes at that moment, not where its fork server's went. ``fds`` holds them in the
    worker (None for one that was closed here).
    """

    def __init__(self, fds: tuple[int | None, int | None] = (1, 2)):
        self.fds = fds

    def __reduce__(self):
        from multiprocessing import reduction

        sent = []
        for fd in self.fds:
            try:
                os.fstat(fd)
                sent.append(reduction.DupFd(fd))
            except (OSError, TypeError):  # closed here (or None)
                sent.append(None)
        return (_arrived, tuple(sent))


def _arrived(*sent: Any) -> CallerStdio:
    return CallerStdio(tuple(None if one is None else one.detach() for one in sent))


def worker_args() -> tuple[int, dict[str, str], CallerStdio]:
    """:func:`worker_init`'s arguments for a worker of this process: its pid, environment and stdio."""
    return os.getpid(), dict(os.environ), CallerStdio()


def die_with_parent(parent: int) -> None:
    """End this process when process ``parent`` ends (at once if it has ended already).

    ``parent`` is this process's parent (a spawned worker's) or its fork server's client (a
    forked worker's). For the parent itself, on Linux, the kernel sends SIGKILL when it dies
    (``PR_SET_PDEATHSIG``). A daemon thread also waits for ``parent``'s end: on a pidfd where
    there is one (Linux), else checking every second.
    """
    if os.getppid() == parent and sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    watched = None
    with contextlib.suppress(AttributeError, OSError):
        watched = os.pidfd_open(parent)
    if watched is None and not _alive(parent):
        os._exit(1)

    def watch() -> None:
        if watched is not None:
            import select

            select.select([watched], [], [])  # readable once ``parent`` has ended
            os._exit(1)
        while _alive(parent):
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="torchpref-parent-watch", daemon=True).start()


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (this process's parent, or a fork server's client)."""
    if os.getppid() == pid:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # it exists, another user's
    return True


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """Turn SIGTERM into ``SystemExit(143)`` meanwhile (in the main thread, over the default handler only)."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) not in (
        signal.SIG_DFL,
        None,
    ):
        yield
        return

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def stop_workers(executor: ProcessPoolExecutor) -> None:
    """Cancel what is queued and terminate the executor's worker processes now (then kill stragglers)."""
    # ProcessPoolExecutor names its processes only in ``_processes`` (Python 3.14 adds
    # ``terminate_workers``); read defensively, so a change there only skips the termination.
    procs = list((getattr(executor, "_processes", None) or {}).values())
    executor.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    deadline = time.monotonic() + 5
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(max(deadline - time.monotonic(), 0))
            if p.is_alive():
                p.kill()
                p.join(1)


def process_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` worker processes set up by :func:`worker_init`, to die with this process.

    They fork from the fork server (:func:`worker_context`) and take this process's environment,
    stdout and stderr.
    """
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=worker_context(),
        initializer=worker_init,
        initargs=worker_args(),
    )


FORK_SERVER_IMPORTS = ["torchpref.workers"]  # and torch with it: what every worker needs first


def worker_context():
    """The multiprocessing context of torchpref's workers (where there is no fork server: spawn).

    Its server imports ``FORK_SERVER_IMPORTS`` when it starts, at this process's first pool.
    """
    import multiprocessing as mp

    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    context = mp.get_context("forkserver")
    context.set_forkserver_preload(FORK_SERVER_IMPORTS)  # read when the server starts
    return context


def _share_fork_server() -> None:
    # A forked child inherits its parent's record of the fork server (the server's socket and the
    # write end of the "alive" pipe that keeps it running) and forks its workers from that server
    # too: no server of its own (an interpreter and torch's import, 2 to 3 CPU s). Its workers
    # still take the child's environment, folder and death (worker_init, multiprocessing's
    # preparation data). multiprocessing checks that the server runs with waitpid, which only the
    # process that started it may call: the child checks with signal 0 and the socket's path (the
    # parent's temporary folder, removed when the parent ends) and, where the server has gone,
    # starts a server of its own. multiprocessing keeps that record in private attributes: read
    # defensively. Nothing is imported here (a fork's child may not import while another thread
    # of the parent held a lock).
    server = getattr(sys.modules.get("multiprocessing.forkserver"), "_forkserver", None)
    pid = getattr(server, "_forkserver_pid", None)
    if pid is None:
        return
    start_own = type(server).ensure_running

    def ensure_running() -> None:
        address = server._forkserver_address
        running = server._forkserver_pid == pid and _alive(pid) and isinstance(address, str)
        if running and (address.startswith("\0") or os.path.exists(address)):  # "\0": an abstract socket
            return
        with server._lock:
            vars(server).pop("ensure_running", None)
            with contextlib.suppress(OSError, TypeError):
                os.close(server._forkserver_alive_fd)
            server._forkserver_address = server._forkserver_alive_fd = server._forkserver_pid = None
        start_own(server)

    with contextlib.suppress(Exception):
        server._lock = threading.Lock()  # another thread may have held it at the fork
        server.ensure_running = ensure_running  # the one connect_to_new_process calls


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_share_fork_server)


def run_processes(
    fn: Callable[..., Any], calls: Sequence[tuple], workers: int, finish: Callable[[int, Any], None]
) -> None:
    """Run ``fn(*calls[i])`` for every ``i`` in at most ``workers`` worker processes.

    Args:
        fn: a module-level function.
        calls: the argument tuples, one per call.
        workers: processes to start (at most ``len(calls)``).
        finish: called in this process with ``(i, fn(*calls[i]))`` as each call ends, in
            completion order; an exception it raises stops the workers and propagates.

    Raises:
        BaseException: the first call's exception (or Ctrl-C, or ``SystemExit`` for SIGTERM),
            after the workers were stopped.
    """
    from concurrent.futures import as_completed

    if not calls:
        return
    ex = process_pool(min(workers, len(calls)))
    try:
        with sigterm_raises():
            futures = {ex.submit(fn, *args): i for i, args in enumerate(calls)}
            for fut in as_completed(futures):
                finish(futures[fut], fut.result())
    except BaseException:
        stop_workers(ex)
        raise
    ex.shutdown(wait=True)


def cluster_address(address: str | None = None) -> str | None:
    """The Ray cluster that :func:`join_ray` joins for ``address``; None: it starts a local Ray.

    ``address`` itself, unless it is None, empty or ``"local"``; then the ``RAY_ADDRESS``
    environment variable's, if set.
    """
    if address in (None, "", "local"):
        address = os.environ.get("RAY_ADDRESS") or None
    return None if address in (None, "local") else address


def join_ray(address: str | None = None, cpus: int = 1) -> bool:
    """Connect this process to Ray, unless it is connected already.

    It joins the cluster whose head is at ``address``, else the one that the ``RAY_ADDRESS``
    environment variable names (as ``ray.init`` reads it), else starts a local Ray of ``cpus``
    CPUs on 127.0.0.1 without a dashboard. Ray's usage statistics stay off unless
    ``RAY_USAGE_STATS_ENABLED`` says otherwise, and the workers' output is not copied here.
    In the main thread this process's SIGTERM and SIGINT handlers are kept: ``ray.init``
    replaces SIGTERM's with one that ends the process with status 15, after a native stack
    dump, wherever it is.

    Args:
        address: the head's ``host:port`` (as ``ray start --head`` prints it); None or
            ``"local"``: ``RAY_ADDRESS``'s, else a local Ray.
        cpus: the CPUs of a local Ray this starts.

    Returns:
        Whether this call connected (``ray.shutdown()`` is then the caller's, if wanted).

    Raises:
        MissingDependencyError: Ray is not installed.
    """
    try:
        import ray
    except ImportError:
        raise MissingDependencyError(
            'Ray is not installed; install it with: pip install "torchpref[ray]"'
        ) from None
    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    address = cluster_address(address)
    main = threading.current_thread() is threading.main_thread()
    kept = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)} if main else {}
    try:
        if address is not None:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(
                num_cpus=max(int(cpus), 1),
                include_dashboard=False,
                _node_ip_address="127.0.0.1",
                log_to_driver=False,
            )
    finally:
        for sig, handler in kept.items():
            if handler is not None:  # None: not set from Python, nothing to put back
                signal.signal(sig, handler)
    return True


def run_ray(
    fn: Callable[..., Any],
    calls: Sequence[tuple],
    workers: int,
    finish: Callable[[int, Any], None],
    *,
    address: str | None = None,
    shutdown: bool = False,
) -> None:
    """Run ``fn(*calls[i])`` as Ray tasks of one CPU each, at most ``workers`` in flight.

    Args:
        fn: a module-level function.
        calls: the argument tuples, one per call.
        workers: tasks in flight (and the CPUs of a local Ray this starts).
        finish: called in this process with ``(i, result)`` as each task ends.
        address: the Ray cluster to join (:func:`join_ray`; None: ``RAY_ADDRESS``'s, else a
            local Ray of ``workers`` CPUs on 127.0.0.1). Ignored when Ray is connected already.
        shutdown: shut Ray down afterwards if this call started it.

    Raises:
        MissingDependencyError: Ray is not installed.
        BaseException: Ctrl-C, or ``SystemExit(143)`` for SIGTERM (:func:`sigterm_raises`);
            the tasks in flight end with the connection (at once with ``shutdown``, else when
            this process ends).
    """
    started = join_ray(address, cpus=workers)
    import ray

    remote = ray.remote(num_cpus=1)(fn)
    # No ray.cancel of the tasks in flight on an exception: in Ray 2.61 a cancel racing a task's
    # reply fails a check that aborts this process (exit 1, forced or not). A job's tasks end
    # with its connection (ray.shutdown, or this process's exit) all the same.
    try:
        with sigterm_raises():
            pending = {}
            queue = list(enumerate(calls))
            while queue or pending:
                while queue and len(pending) < workers:
                    i, args = queue.pop(0)
                    pending[remote.remote(*args)] = i
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    finish(pending.pop(ref), ray.get(ref))
    finally:
        if started and shutdown:
            ray.shutdown()
