"""Where the study's rounds run: a worker process beside the server, or a thread inside it.

The server and the rounds share nothing but the study's database. The server stores answers
and reads queries; the round loop (:meth:`Scheduler.run_rounds`) learns of answers by polling
the database, stores each participant's next batch in one transaction and publishes its state
there (:meth:`Store.round_state`): when the round running started, how many participants it
holds, and the measured round times. Both runners below answer the server's questions from
the database alone:

- :class:`RoundProcess` (what ``torchpref study serve`` runs): one worker process (forked
  from torchpref's fork server, :mod:`torchpref.workers`, so a restart takes no import of torch)
  that holds its own interpreter lock, so a round never delays a request. It has one torch
  thread and a lower CPU priority than the server (:data:`WORKER_NICE`), ignores Ctrl-C (the
  server stops it), dies with the server (SIGKILL included), ends after its round on SIGTERM
  (killed if that takes more than ``stop_timeout`` seconds) and is started again when it dies
  unexpectedly, after 1 s, then 2 s, ... up to a minute while it keeps dying within a minute
  of its start. Killing it at any moment loses nothing: answers
  are stored by the server alone, and a batch is stored with its checkpoint in one
  transaction that refuses a batch already handed out.
- :class:`RoundThread`: the same loop in a thread of this process (tests, and a study served
  where a second process is not wanted).

:func:`preparing` is the reply to a page whose next batch is being computed: ``retry_after_ms``
is the time until the participant's batch should be stored, from the round running (when it
started and its expected time) and the fit of recent rounds' times, so a page asks again about
when its queries are there.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from .store import Participant, Store

DEFAULT_RETRY_MS = 500  # before any round was measured
UNMEASURED_MAX_S = 2.0  # the longest wait asked for while the first measured round is still to come
MIN_RETRY_MS, MAX_RETRY_MS = 100, 10_000
STOP_TIMEOUT_S = 10.0  # a stopping worker's round may take this long before it is killed
MAX_RESTART_DELAY_S = 60.0
STEADY_S = 60.0  # a worker that ran this long before it died is restarted at once
WORKER_NICE = 5  # the worker's CPU priority below the server's (added to its nice value)


def preparing(store: Store, participant: Participant, now: float | None = None) -> dict[str, Any]:
    """``{"retry_after_ms"}`` (and ``"problem"`` while a failing batch backs off) for ``participant``.

    Before any round was measured it is :data:`DEFAULT_RETRY_MS`, or, while a round has been
    running for longer than twice that, half the time it has run so far (at most
    :data:`UNMEASURED_MAX_S`): nothing tells how long it takes, and hundreds of pages asking
    every half second for a minute-long first round would take the CPU it needs. Then the
    published state gives
    the time left until the participant's batch is stored: the rest of the round running when
    the participant was due before it started, else that and one more round of its size; with
    no round running, one round of the last one's size. A page is asked back after half of it
    (all of it below 0.4 s), so that it comes back soon after its batch is stored even when a
    round is quicker than predicted; behind a back-off, when that ends. Plus 20 ms, between
    :data:`MIN_RETRY_MS` and :data:`MAX_RETRY_MS`.
    """
    state = store.round_state()
    now = time.time() if now is None else now
    backing = (state.get("backing_off") or {}).get(participant.id)
    fixed, per = state.get("fixed_s"), state.get("per_participant_s")
    reply: dict[str, Any] = {}
    if backing:
        reply["problem"] = "the next queries could not be prepared yet; retrying"
        wait_s = backing[0] - now
    elif fixed is None or per is None:  # nothing measured yet: back off as the running round goes on
        running = state.get("round")
        ran_s = now - running["started"] if running else 0.0
        wait_s = max((DEFAULT_RETRY_MS - 20) / 1000, min(UNMEASURED_MAX_S, ran_s / 2))
    else:
        running = state.get("round")
        if running:
            size = int(running.get("participants") or 1)
            expected = running.get("expected_s")
            expected = fixed + per * size if expected is None else float(expected)
            left = running["started"] + expected - now
            if left <= 0:  # later than expected: ask again soon
                left = 0.1 * expected
            since = store.last_answer_at(participant.id) or participant.created_at
            left = left if since < running["started"] else left + fixed + per * size
        else:
            left = fixed + per * int(state.get("last_participants") or 1)
        wait_s = left / 2 if left > 0.4 else left
    reply["retry_after_ms"] = int(min(MAX_RETRY_MS, max(MIN_RETRY_MS, 1000 * wait_s + 20)))
    return reply


def is_idle(store: Store, queries: int, now: float | None = None) -> bool:
    """Whether no participant is due, but those whose failing batch backs off."""
    due = store.due_participants(queries)
    if not due:
        return True
    now = time.time() if now is None else now
    backing = store.round_state().get("backing_off") or {}
    return all(pid in backing and backing[pid][0] > now for pid in due)


class _Runner:
    """What the server asks of either runner (the study's ``store`` and ``queries`` set)."""

    store: Store
    queries: int

    def preparing(self, participant: Participant) -> dict[str, Any]:
        """The ``preparing`` reply's ``retry_after_ms`` (and ``problem``): :func:`preparing`."""
        return preparing(self.store, participant)

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Wait until no batch is due (but those backing off); False on timeout."""
        deadline = time.monotonic() + timeout
        while not is_idle(self.store, self.queries):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return True


class RoundThread(_Runner):
    """The round loop in a thread of this process.

    Args:
        study: the open study (its learners compute here, on its device).
        ray_address: a Ray cluster for the rounds' draws and scoring (None: here).
    """

    def __init__(self, study, ray_address: str | None = None):
        from .scheduler import Scheduler

        self.study, self.store, self.queries = study, study.store, study.config.queries
        self.scheduler = Scheduler(study, ray_address=ray_address)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the loop (it takes everyone due at once)."""
        self._stop.clear()
        self._thread = threading.Thread(
            target=self.scheduler.run_rounds, args=(self._stop,), name="torchpref-rounds", daemon=True
        )
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop after the round in progress."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)


class RoundProcess(_Runner):
    """The round loop in a worker process, supervised from a thread of this one.

    Args:
        study: the open study (the worker opens its folder again, on ``device``).
        device: where the worker's learners compute (default: the study's device).
        stop_timeout: seconds a stopping worker may take to finish its round.
        ray_address: a Ray cluster for the rounds' draws and scoring (None: in the worker).
    """

    def __init__(
        self, study, device=None, stop_timeout: float = STOP_TIMEOUT_S, ray_address: str | None = None
    ):
        self.directory = Path(study.directory)
        self.ray_address = ray_address
        self.store, self.queries = study.store, study.config.queries
        self.device = str(study.device if device is None else device)
        self.stop_timeout = stop_timeout
        self.restarts = 0
        self.process = None  # the running worker (a multiprocessing.Process)
        self._stopping = threading.Event()
        self._started = threading.Event()
        self._supervisor: threading.Thread | None = None

    @property
    def pid(self) -> int | None:
        """The worker's process id (None while none runs)."""
        proc = self.process
        return None if proc is None else proc.pid

    def start(self) -> None:
        """Start the worker (and the thread that starts it again when it dies); once only."""
        if self._supervisor is not None and self._supervisor.is_alive():
            return
        self._stopping.clear()
        self._started.clear()
        self._supervisor = threading.Thread(
            target=self._supervise, name="torchpref-rounds-watch", daemon=True
        )
        self._supervisor.start()
        self._started.wait(60)

    def _start_worker(self):
        from ..workers import worker_args, worker_context

        args = (str(self.directory), self.device, self.ray_address, worker_args())
        proc = worker_context().Process(target=round_worker, args=args, name="torchpref-rounds", daemon=True)
        proc.start()
        return proc

    def _supervise(self) -> None:
        # the worker dies with this process (it watches its pid), not with this thread
        delay = 1.0
        while not self._stopping.is_set():
            began = time.monotonic()
            self.process = self._start_worker()
            self._started.set()
            while self.process.is_alive() and not self._stopping.is_set():
                self.process.join(0.2)
            if self._stopping.is_set():
                break
            code = self.process.exitcode
            delay = 1.0 if time.monotonic() - began >= STEADY_S else delay
            print(
                f"torchpref study: the round worker (pid {self.process.pid}) exited with {code}; "
                f"starting it again in {delay:g} s",
                file=sys.stderr,
                flush=True,
            )
            self.restarts += 1
            if self._stopping.wait(delay):
                break
            delay = min(MAX_RESTART_DELAY_S, 2 * delay)
        self._halt()

    def _halt(self) -> None:
        proc = self.process
        if proc is None:
            return
        if proc.is_alive():
            proc.terminate()  # SIGTERM: the worker ends after its round
            proc.join(self.stop_timeout)
            if proc.is_alive():
                proc.kill()
                proc.join(5)
        self.process = None

    def stop(self, timeout: float | None = None) -> None:
        """Stop the worker after its round (killed beyond ``stop_timeout``), and its supervisor."""
        self._stopping.set()
        if self._supervisor is not None:
            self._supervisor.join(self.stop_timeout + 10 if timeout is None else timeout)


class _Flag:
    """A stop flag a signal handler may set (``threading.Event.set`` may not run in one)."""

    def __init__(self):
        self.flag = False

    def set(self, *_) -> None:
        self.flag = True

    def is_set(self) -> bool:
        return self.flag

    def wait(self, seconds: float) -> bool:
        if not self.flag:
            time.sleep(seconds)
        return self.flag


def round_worker(directory: str, device: str, ray_address: str | None = None, init: tuple = ()) -> None:
    """The worker process's body: the round loop of the study in ``directory`` until SIGTERM.

    Args:
        directory: the study folder.
        device: where the learners compute.
        ray_address: a Ray cluster for the rounds' draws and scoring (None: here).
        init: the server's :func:`~torchpref.workers.worker_args` (its pid: the worker dies with
            it; its environment, stdout and stderr); empty: this process's own.
    """
    from ..workers import worker_init
    from .scheduler import Scheduler
    from .study import Study

    worker_init(*init)
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICE)  # on a busy machine requests come first, then rounds
    stop = _Flag()
    signal.signal(signal.SIGTERM, stop.set)
    study = Study(directory, device=device)
    study.pool  # noqa: B018 (load and verify it before the first round)
    Scheduler(study, ray_address=ray_address).run_rounds(stop)


__all__ = ["RoundProcess", "RoundThread", "is_idle", "preparing", "round_worker"]
