"""Worker processes: a failure stops every worker before it propagates; SIGTERM handling.

(That results reach ``finish`` by call is checked by the pools built with 2 workers, in
``test_pool_golden.py``, against pools built by the code before this module.)
"""

import os
import sys
import time

import pytest

from torchpref.workers import run_processes, sigterm_raises

from .conftest import worker_processes


def _fail_on(x: int, bad: int) -> int:
    if x == bad:
        raise ValueError(f"call {x} failed")
    time.sleep(0.05)
    return x


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="lists child processes through /proc")
def test_a_failing_call_raises_here_and_leaves_no_worker_behind():
    assert not worker_processes(os.getpid())
    started = []

    def finish(i, result):
        started.extend(worker_processes(os.getpid()))

    with pytest.raises(ValueError, match="call 5 failed"):
        run_processes(_fail_on, [(i, 5) for i in range(8)], 2, finish)
    assert started  # the workers were seen while they ran
    assert not worker_processes(os.getpid())  # stopped and joined before the error reached this frame


def test_sigterm_raises_systemexit_over_the_default_handler_and_leaves_others_alone():
    import signal

    def handler(signum, frame):
        return None

    old = signal.getsignal(signal.SIGTERM)  # pytest-xdist's workers have a handler of their own
    try:
        signal.signal(signal.SIGTERM, handler)
        with sigterm_raises():
            assert signal.getsignal(signal.SIGTERM) is handler  # someone else's handler: kept
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        with pytest.raises(SystemExit) as stopped, sigterm_raises():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises at the next bytecode, long before this ends
        assert stopped.value.code == 143
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # restored afterwards
    finally:
        signal.signal(signal.SIGTERM, old)


def _environ(name: str) -> str | None:
    return os.environ.get(name)


def test_workers_see_the_environment_of_their_pools_start(monkeypatch):
    """Workers fork from a server started with the environment of the first pool; each pool's
    workers still see this process's environment as it is when the pool starts."""
    results = {}
    monkeypatch.delenv("TORCHPREF_TEST_WORKER_ENV", raising=False)
    run_processes(_environ, [("TORCHPREF_TEST_WORKER_ENV",)], 1, results.__setitem__)  # the server runs
    assert results == {0: None}
    monkeypatch.setenv("TORCHPREF_TEST_WORKER_ENV", "set after the server started")
    run_processes(_environ, [("TORCHPREF_TEST_WORKER_ENV",)], 1, results.__setitem__)
    assert results == {0: "set after the server started"}


def _say(text: str) -> None:
    print(text, flush=True)
    print(text.upper(), file=sys.stderr, flush=True)


def test_workers_write_to_the_stdout_and_stderr_their_pool_started_with(tmp_path):
    """Not to those of their fork server (started by an earlier pool, with other descriptors)."""
    from .conftest import fork_server

    fork_server()
    saved = os.dup(1), os.dup(2)
    try:
        for fd, name in ((1, "out"), (2, "err")):
            file = os.open(tmp_path / name, os.O_WRONLY | os.O_CREAT, 0o600)
            os.dup2(file, fd)
            os.close(file)
        run_processes(_say, [("from a worker",)], 1, lambda i, r: None)
    finally:
        for fd, copy in zip((1, 2), saved):
            os.dup2(copy, fd)
            os.close(copy)
    assert (tmp_path / "out").read_text() == "from a worker\n"
    assert (tmp_path / "err").read_text() == "FROM A WORKER\n"


def _pool_in_a_fork(server: int, address: str | None = None) -> None:
    import multiprocessing.forkserver

    record = multiprocessing.forkserver._forkserver
    if address is not None:  # as where the parent has ended and its temporary folder is gone
        record._forkserver_address = address
    results, parents = {}, {}
    run_processes(divmod, [(7, 2)], 1, results.__setitem__)
    run_processes(os.getppid, [()], 1, parents.__setitem__)
    own = record._forkserver_pid
    assert results == {0: (3, 1)}, results
    assert parents == {0: own}, (parents, own)  # its workers' parent: the server it uses
    if address is None:
        assert own == server, (own, server)  # the parent's
    else:
        from .conftest import _process_stats

        children = {p for p, fields in _process_stats() if int(fields[1]) == os.getpid()}
        assert own != server and own in children, (own, server)  # its own, its child
    raise SystemExit(0)


def test_a_fork_runs_its_pools_on_its_parents_fork_server():
    from .conftest import fork_server, forked

    child = forked(_pool_in_a_fork, fork_server())
    child.join(60)
    assert child.exitcode == 0


def test_a_fork_whose_parents_fork_server_is_gone_starts_its_own(tmp_path):
    from .conftest import fork_server, forked

    child = forked(_pool_in_a_fork, fork_server(), str(tmp_path / "gone"))
    child.join(60)
    assert child.exitcode == 0
