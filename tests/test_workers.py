"""Worker processes: a failure stops every worker before it propagates; SIGTERM handling.

(That results reach ``finish`` by call is checked by the pools built with 2 workers, in
``test_pool_golden.py``, against pools built by the code before this module.)
"""

import os
import time

import pytest

from torchpref.workers import run_processes, sigterm_raises


def _fail_on(x: int, bad: int) -> int:
    if x == bad:
        raise ValueError(f"call {x} failed")
    time.sleep(0.05)
    return x


def _spawned_workers() -> set[int]:
    """Process ids of this process's spawned workers (children running ``spawn_main``; Linux /proc)."""
    out = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                parent = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                spawned = b"spawn_main" in f.read()
        except (OSError, IndexError, ValueError):
            continue
        if parent == os.getpid() and spawned:
            out.add(int(entry))
    return out


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="lists child processes through /proc")
def test_a_failing_call_raises_here_and_leaves_no_worker_behind():
    assert not _spawned_workers()
    with pytest.raises(ValueError, match="call 1 failed"):
        run_processes(_fail_on, [(i, 1) for i in range(8)], 2, lambda i, r: None)
    assert not _spawned_workers()  # stopped and joined before the error reached this frame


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
