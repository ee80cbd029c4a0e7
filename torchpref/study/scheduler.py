"""Compute participants' next batches in rounds, off the request path.

A round takes every participant whose batch is due at its start (a batch is due when all the
participant's queries are answered and fewer than N were asked, or the last answers are not
yet in a checkpoint) and, for each, tells the learner the new answers, asks the next batches
of all of them together (computing as much as the study's ``population`` setting says:
:class:`~torchpref.population.PopulationScoring`), renders any clips they lack and stores each
participant's queries with their learner's checkpoint in one transaction.
:meth:`Scheduler.run_rounds` runs rounds back to back for as long as anyone is due (continuous
batching) and otherwise waits for another connection's commit (``PRAGMA data_version``): it
learns of answers from the database alone, so it can run in a process of its own
(:mod:`torchpref.study.rounds`). It publishes its state in the database (the round running,
the measured round times, the back-offs), from which the server tells a waiting page when to
ask again.

A learner is kept in memory between batches; after a restart it is restored from its latest
checkpoint (its content digests checked, and checked against the answer log) and told the
answers after it. The checkpoint is only a cache: when it is damaged, unreadable or disagrees
with the log, the learner is rebuilt by replaying the whole answer log with the participant's
seed, which gives the very learner an uninterrupted run would have.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import sys
import time
import traceback
from collections import deque

from ..errors import TorchprefError
from .store import Participant, Query, StaleBatch
from .study import Study, learner_checkpoint, left_side

MAX_BACKOFF_S = 60.0  # the longest wait between two attempts at a participant's failing batch
POLL_S = 0.02  # how often an idle round loop looks for another connection's commit
STORE_AT_ONCE = 32
"""A round stores this many participants' batches in one transaction (one sync to disk), so that
the server's writes wait behind no long one."""
CLUSTER_RETRY_S = 30.0
"""While the Ray cluster has no free CPU for the shards, the rounds run here and the cluster is
asked again this often (seconds)."""
ROUND_LOG_ENV = "TORCHPREF_STUDY_ROUND_LOG"
"""An environment variable: a file to which every round appends one JSON line (its size, its
seconds and where they went: ``prepare``, ``ask``, ``store``; on Ray the ask's parts too)."""


class RoundTimes:
    """The measured times of recent rounds, fitted as ``fixed + per_participant * n`` seconds.

    Args:
        keep: how many recent rounds the fit uses.
    """

    def __init__(self, keep: int = 32):
        self.rounds: deque[tuple[int, float]] = deque(maxlen=keep)

    def add(self, participants: int, seconds: float) -> None:
        """Record a round of ``participants`` that took ``seconds``."""
        self.rounds.append((max(1, participants), seconds))

    def fit(self) -> tuple[float, float] | None:
        """``(fixed_s, per_participant_s)``, both at least 0, by least squares; None before any round.

        >>> times = RoundTimes()
        >>> for n in (1, 2, 4):
        ...     times.add(n, 0.1 + 0.05 * n)
        >>> [round(x, 3) for x in times.fit()]
        [0.1, 0.05]
        """
        if not self.rounds:
            return None
        ns = [float(n) for n, _ in self.rounds]
        ss = [s for _, s in self.rounds]
        mean_n, mean_s = sum(ns) / len(ns), sum(ss) / len(ss)
        var = sum((n - mean_n) ** 2 for n in ns)
        if var > 0:
            per = sum((n - mean_n) * (s - mean_s) for n, s in zip(ns, ss)) / var
            fixed = mean_s - per * mean_n
            if per >= 0 and fixed >= 0:
                return fixed, per
            if per < 0:
                return mean_s, 0.0
        # one size of round only, or a negative intercept: proportional to the participants
        return 0.0, sum(n * s for n, s in zip(ns, ss)) / sum(n * n for n in ns)


class Scheduler:
    """The study's batch worker.

    Args:
        study: the open study.
        ray_address: draw the posteriors and score the pool on the Ray cluster at this
            address, the learners kept there between batches (:mod:`torchpref.study.remote`);
            None: here.
    """

    def __init__(self, study: Study, ray_address: str | None = None):
        self.study = study
        self.ray_address = ray_address
        self.learners: dict[str, object] = {}
        self._failed: dict[str, str] = {}
        self._retry_at: dict[str, tuple[float, int]] = {}  # pid -> (monotonic time, failures in a row)
        self.rebuilt: dict[str, str] = {}  # pid -> why its learner was last rebuilt from the log
        self.times = RoundTimes()
        self.rounds_run = 0
        self.planted_repeats = study.config.planted_repeats  # fixed for the study's life
        self.population = study.config.population_scoring()  # how much each round computes
        self.remote = None  # the Ray shards (remote.RayRounds), started at the first round
        self._cluster_retry_at: float | None = None  # rounds run here until then: no free CPU there
        self.phases: dict = {}  # where the last round's time went (ROUND_LOG_ENV)

    # ---- the round loop ----------------------------------------------------------------------
    def due(self) -> list[str]:
        """The participants due now (from the database), less those backing off after a failure."""
        now = time.monotonic()
        return [
            pid
            for pid in self.study.store.due_participants(self.study.config.queries)
            if pid not in self._retry_at or self._retry_at[pid][0] <= now
        ]

    def run_rounds(self, stop) -> None:
        """Run rounds until ``stop.is_set()``: each takes everyone due at its start.

        Between rounds it waits, polling every :data:`POLL_S`, for another connection to
        commit (an answer, a new participant) or for a back-off to end; the state it publishes
        (:meth:`publish`) says when a round started and how long rounds take.

        Args:
            stop: a ``threading.Event`` (or anything with ``is_set()`` and ``wait(seconds)``).
        """
        store = self.study.store
        self.publish(None)
        try:
            try:
                self.shards()  # on a Ray cluster: its actors start (and open the pool) before any round
            except Exception as err:  # the first round tries again, and logs what fails then
                print(f"torchpref study: the Ray cluster at {self.ray_address}: {type(err).__name__}: {err}",
                      file=sys.stderr, flush=True)  # fmt: skip
            while not stop.is_set():
                version = store.data_version()
                due = self.due()
                if due:
                    self.round(due)
                    continue
                now = time.monotonic()
                wake = min((t for t, _ in self._retry_at.values() if t > now), default=None)
                while not stop.wait(POLL_S):
                    if store.data_version() != version or (wake is not None and time.monotonic() >= wake):
                        break
        finally:
            self.close()

    def close(self) -> None:
        """Stop the Ray shards, if any (the learners here stay; shards start again when needed)."""
        if self.remote is not None:
            self.remote.close()
            self.remote = None

    def round(self, due: list[str]) -> None:
        """One round: the next batches of ``due``, chosen together and stored; its time recorded."""
        fit = self.times.fit()
        expected = None if fit is None else fit[0] + fit[1] * len(due)
        self.publish({"started": time.time(), "participants": len(due), "expected_s": expected})
        start = time.perf_counter()
        self.phases = {}
        try:
            self.advance_many(due)
        except Exception:  # a bug, not one participant's problem: log it, retry after a back-off
            print("torchpref study: computing the next batches failed:", file=sys.stderr)
            traceback.print_exc()
            for pid in due:
                self._failed[pid] = "internal error"
                self.learners.pop(pid, None)
                self._back_off(pid)
        seconds = time.perf_counter() - start
        if self.rounds_run:  # the first round of a loop pays for warming up: not a measure
            self.times.add(len(due), seconds)
        self.rounds_run += 1
        self._log_round(len(due), seconds)
        stuck = set(due) & set(self.due()) - set(self._failed)
        for pid in stuck:  # nothing stored and no error: do not spin on them
            self._back_off(pid)
        self.publish(None)

    def _log_round(self, participants: int, seconds: float) -> None:
        path = os.environ.get(ROUND_LOG_ENV)
        if not path:
            return
        line = {"at": time.time(), "participants": participants, "seconds": round(seconds, 4)}
        line.update({k: round(v, 4) if isinstance(v, float) else v for k, v in self.phases.items()})
        with contextlib.suppress(OSError), open(path, "a") as out:
            out.write(json.dumps(line) + "\n")

    def shards(self):
        """The Ray shards that hold the learners (:class:`~torchpref.study.remote.RayRounds`); None: here.

        While the cluster has no free CPU for them, None (the rounds run here, which gives
        the very same batches), with one line on stderr when that starts and one when it
        ends; the cluster is asked again every :data:`CLUSTER_RETRY_S` seconds.
        """
        if self.ray_address is None or self.remote is not None:
            return self.remote
        now = time.monotonic()
        if self._cluster_retry_at is not None and now < self._cluster_retry_at:
            return None
        from .remote import NoFreeCPU, RayRounds

        try:
            self.remote = RayRounds(self.study, self.ray_address, times=RoundTimes(keep=64))
        except NoFreeCPU as err:
            self._without_cluster(err)
            return None
        if self._cluster_retry_at is not None:
            self._cluster_retry_at = None
            print(f"torchpref study: the Ray cluster at {self.ray_address} has free CPUs again; "
                  "the rounds run there", file=sys.stderr, flush=True)  # fmt: skip
        return self.remote

    def _without_cluster(self, err: Exception) -> None:
        """Run the rounds here for :data:`CLUSTER_RETRY_S` (said once until the cluster is back)."""
        if self._cluster_retry_at is None:
            print(f"torchpref study: {err}; the rounds run here meanwhile (asked again every "
                  f"{CLUSTER_RETRY_S:g} s)", file=sys.stderr, flush=True)  # fmt: skip
        self._cluster_retry_at = time.monotonic() + CLUSTER_RETRY_S

    def publish(self, running: dict | None) -> None:
        """Store the loop's state in the database (:meth:`Store.round_state` reads it).

        ``{"worker": pid, "round": running, "fixed_s", "per_participant_s", "last_participants",
        "backing_off": {participant: [until (UNIX time), problem]}, "at": UNIX time}``.
        """
        fit = self.times.fit()
        now, wall = time.monotonic(), time.time()
        backing = {
            pid: [wall + (t - now), self._failed.get(pid, "no progress")]
            for pid, (t, _) in self._retry_at.items()
            if t > now
        }
        self.study.store.set_round_state(
            {
                "worker": os.getpid(),
                "round": running,
                "fixed_s": None if fit is None else fit[0],
                "per_participant_s": None if fit is None else fit[1],
                "last_participants": self.times.rounds[-1][0] if self.times.rounds else None,
                "backing_off": backing,
                "at": wall,
            }
        )

    def advance(self, pid: str) -> list[Query]:
        """Compute and store ``pid``'s next batch (nothing when it is not due).

        Returns:
            The queries handed out.
        """
        return self.advance_many([pid], errors="raise").get(pid, [])

    def advance_many(self, pids: list[str], errors: str = "log") -> dict[str, list[Query]]:
        """Compute and store the next batches of every due participant in ``pids``, together.

        Each participant's learner takes the answers it has not seen; then the batches of all
        of them are chosen in one call (posteriors sampled and the pool scored as batched
        tensors), and each is stored with its learner's checkpoint, up to :data:`STORE_AT_ONCE`
        of them in one transaction (a stale batch is left out alone: :meth:`Store.add_batches`).
        With ``errors="log"`` (the server's way) a participant whose step fails is logged and
        left for the next request to retry; ``errors="raise"`` raises it.

        Returns:
            The queries handed out, by participant (those with none are left out).
        """
        ready = []  # (participant, learner, learning queries, all queries, b, queries just told)
        began = time.perf_counter()
        self.shards()  # on Ray: the shards (a participant done is forgotten there)
        for pid in pids:
            try:
                step = self._prepare(pid)
            except Exception as err:
                self._fail(pid, err, errors)
                continue
            if step is not None:
                ready.append(step)
        out: dict[str, list[Query]] = {}
        if not ready:
            return out
        asked = time.perf_counter()
        batches = self._ask(ready)
        stored = time.perf_counter()
        self.phases = {"prepare": asked - began, "ask": stored - asked, "asked": len(ready)}
        if self.remote is not None:
            self.phases.update(self.remote.last)
        todo = []  # (participant, learner, add_batches' arguments)
        for (participant, _, learning, queries, *_), (ids, indices, learner, checkpoint) in zip(
            ready, batches
        ):
            try:
                args = self._batch(participant, learner, learning, queries, ids, indices, checkpoint)
                todo.append((participant, learner, args))
            except Exception as err:
                self._fail(participant.id, err, errors)
        for start in range(0, len(todo), STORE_AT_ONCE):
            group = todo[start : start + STORE_AT_ONCE]
            try:
                results = self.study.store.add_batches([args for *_, args in group])
            except Exception as err:
                for participant, *_ in group:
                    self._fail(participant.id, err, errors)
                continue
            for (participant, learner, _), added in zip(group, results):
                if isinstance(added, StaleBatch):  # the next attempt rebuilds it from the database
                    self.learners.pop(participant.id, None)
                else:
                    self.learners[participant.id] = learner
                    if added:
                        out[participant.id] = added
                self._succeeded(participant.id)
        self.phases["store"] = time.perf_counter() - stored
        return out

    def _fail(self, pid: str, err: Exception, errors: str) -> None:
        message = f"{type(err).__name__}: {err}"
        repeated = self._failed.get(pid) == message
        self._failed[pid] = message
        self.learners.pop(pid, None)
        delay = self._back_off(pid)
        if errors == "raise":
            raise err
        if repeated:
            return  # logged already: the same failure again, later and later
        print(f"torchpref study: the next batch of {pid} failed ({message}); retrying in "
              f"{delay:g} s, then less often", file=sys.stderr, flush=True)  # fmt: skip
        if not isinstance(err, TorchprefError):  # a bug: its traceback, once
            traceback.print_exception(err)

    def _back_off(self, pid: str) -> float:
        """Put the next attempt at ``pid``'s batch off (1 s, doubling, at most MAX_BACKOFF_S)."""
        failures = self._retry_at.get(pid, (0.0, 0))[1] + 1
        delay = min(MAX_BACKOFF_S, 2.0 ** (failures - 1))
        self._retry_at[pid] = (time.monotonic() + delay, failures)
        return delay

    def _succeeded(self, pid: str) -> None:
        self._failed.pop(pid, None)
        self._retry_at.pop(pid, None)

    def _prepare(self, pid: str):
        """The participant's learner, told every answer, and the size of the batch it owes.

        Returns None when nothing is due; stores the final checkpoint when the study is over.
        """
        store, config = self.study.store, self.study.config
        participant = store.participant(pid)
        if participant is None or participant.revoked:
            if self.remote is not None:
                self.remote.forget(pid)
            return None
        queries = store.queries(pid)
        if any(q.answer is None for q in queries):
            return None
        learning = [q for q in queries if q.repeat_of is None]
        learner = self._learner(participant, learning)
        untold = learning[learner.num_answered :]
        if untold:
            learner.tell([q.learner_id for q in untold], [q.outcome for q in untold])
        b = min(config.batch_size, config.queries - len(learning))
        if b <= 0:
            if untold:
                batch_no = queries[-1].batch + 1 if queries else 0
                store.put_checkpoint(pid, batch_no, learner_checkpoint(learner))
            self.learners.pop(pid, None)
            if self.remote is not None:
                self.remote.forget(pid)
            return None
        return participant, learner, learning, queries, b, untold

    def _ask(self, ready) -> list[tuple[list[int], list[int], object, tuple | None]]:
        """``(learner ids, pool indices, learner, checkpoint)`` of each ready participant's next batch.

        The checkpoint is the learner's state after the batch when the Ray shards computed it
        (None here: it is taken when the batch is stored).
        """
        learners, sizes = [r[1] for r in ready], [r[4] for r in ready]
        remote = self.shards()
        if remote is not None:
            from .remote import NoFreeCPU

            try:
                return remote.ask([r[0] for r in ready], learners, sizes, [r[5] for r in ready])
            except NoFreeCPU as err:  # a lost shard's CPU was taken: here, with the learners as they are
                self.close()
                self._without_cluster(err)
        from ..learner.batched import ask_together

        batches = ask_together(learners, sizes, self.population)
        return [(b.ids.tolist(), b.indices.tolist(), learner, None) for b, learner in zip(batches, learners)]

    def _batch(
        self, participant: Participant, learner, learning, queries, ids, indices, checkpoint=None
    ) -> tuple:
        """:meth:`Store.add_batches`' arguments for one participant's batch.

        Its rows (a planted repeat among them, every side drawn, clips rendered where missing)
        and the learner's checkpoint after it.
        """
        config = self.study.config
        batch_no = queries[-1].batch + 1 if queries else 0
        rows = [{"learner_id": q, "pool_index": i} for q, i in zip(ids, indices)]
        repeat = self._repeat(participant, learning, queries, batch_no)
        if repeat is not None:
            rows.insert(repeat[0], repeat[1])
        for i, row in enumerate(rows):
            row.setdefault("left_side", left_side(config.seed, participant.number, len(queries) + i))
        if config.clips:
            self._ensure_clips([row["pool_index"] for row in rows])
        return participant.id, batch_no, rows, checkpoint or learner_checkpoint(learner), len(queries)

    def _repeat(self, participant: Participant, learning, queries, batch_no: int):
        """``(position, row)`` of the repeat planted in this batch, or None.

        Batches 1 .. ``planted_repeats`` get one each: an answered learning query not repeated
        yet, shown with its sides swapped, at a position drawn from the study seed.
        """
        config = self.study.config
        if not 1 <= batch_no <= self.planted_repeats:
            return None
        repeated = {q.repeat_of for q in queries if q.repeat_of is not None}
        candidates = [q for q in learning if q.answer is not None and q.id not in repeated]
        if not candidates:
            return None
        rng = random.Random(f"{config.seed}/{participant.number}/repeat/{batch_no}")
        original = rng.choice(candidates)
        row = {
            "learner_id": -1,
            "pool_index": original.pool_index,
            "left_side": 1 - original.left_side,
            "repeat_of": original.id,
        }
        return rng.randrange(config.batch_size + 1), row

    def _learner(self, participant: Participant, learning: list[Query]):
        """The participant's learner: from memory, its checkpoint, or replayed from the log.

        A checkpoint is a cache: one that is damaged, unreadable or disagrees with the answer
        log is passed over and the learner rebuilt from the log (logged once, one line).
        """
        learner = self.learners.get(participant.id)
        if learner is not None and learner.num_answered + learner.num_pending == len(learning):
            return learner  # else another process moved on: rebuild from the database
        learner, reason = self.study.learner_for(participant, learning)
        if reason is not None:
            self.rebuilt[participant.id] = reason
            print(
                f"torchpref study: rebuilt the learner of {participant.id} from the answer log "
                f"({len(learning)} queries replayed): {reason}",
                file=sys.stderr,
                flush=True,
            )
        return learner

    def _ensure_clips(self, indices: list[int]) -> None:
        """Render the clips of these pool queries that have none yet (pools of independent pairs)."""
        from .clips import render_clips

        study = self.study
        needed = sorted({t for i in indices for t in study.trajectories(i) if study.store.clip_of(t) is None})
        if not needed:
            return
        inputs = study.pool.inputs.reshape(-1, study.pool.inputs.shape[-1])[needed]
        ids = render_clips(
            study.task, inputs, study.clip_store(),
            max_frames=study.config.frames, fps=study.config.fps, workers=1, progress=False,
        )  # fmt: skip
        study.store.set_clips(dict(zip(needed, ids)))
