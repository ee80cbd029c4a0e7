"""Compute participants' next batches off the request path.

One worker thread takes every participant whose batch is due at that moment (a batch is due
when all the participant's queries are answered and fewer than N were asked) and, for each,
tells the learner the new answers, asks the next batch, renders any clips it lacks and stores
the queries together with the learner's checkpoint in one transaction. The request handlers
only look at the database and say ``preparing`` meanwhile.

A learner is kept in memory between batches; after a restart it is restored from its latest
checkpoint (its content digests checked, and checked against the answer log) and told the
answers after it. The checkpoint is only a cache: when it is damaged, unreadable or disagrees
with the log, the learner is rebuilt by replaying the whole answer log with the participant's
seed, which gives the very learner an uninterrupted run would have.
"""

from __future__ import annotations

import random
import sys
import threading
import time
import traceback

from ..errors import TorchprefError
from .store import Participant, Query, StaleBatch
from .study import Study, learner_checkpoint, left_side

MAX_BACKOFF_S = 60.0  # the longest wait between two attempts at a participant's failing batch


class Scheduler:
    """The study's batch worker.

    Args:
        study: the open study.
    """

    def __init__(self, study: Study):
        self.study = study
        self.learners: dict[str, object] = {}
        self._due: set[str] = set()
        self._busy: set[str] = set()
        self._failed: dict[str, str] = {}
        self._retry_at: dict[str, tuple[float, int]] = {}  # pid -> (monotonic time, failures in a row)
        self.rebuilt: dict[str, str] = {}  # pid -> why its learner was last rebuilt from the log
        self._cond = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.batch_seconds = 0.2  # a round's running time (all due batches together), for retry_after_ms

    # ---- control ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start the worker and queue every participant whose batch is already due."""
        self._thread = threading.Thread(target=self._run, name="torchpref-scheduler", daemon=True)
        self._thread.start()
        for p in self.study.store.participants():
            if not p.revoked:
                self.request(p.id)

    def stop(self, timeout: float = 30.0) -> None:
        """Stop after the batch in progress."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)

    def request(self, pid: str) -> bool:
        """Queue ``pid`` if their batch is due; True when it is due or being computed.

        After a failed attempt the next one waits (1 s, doubling with each failure in a row, at
        most :data:`MAX_BACKOFF_S`), however often the participant's page asks.
        """
        with self._cond:
            if pid in self._busy or pid in self._due:
                return True
        if not self.is_due(pid):
            return False
        retry = self._retry_at.get(pid)
        if retry is not None and time.monotonic() < retry[0]:
            return True  # backing off after a failure
        with self._cond:
            self._due.add(pid)
            self._cond.notify_all()
        return True

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Wait until no batch is due or being computed; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._due or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def retry_after_ms(self) -> int:
        """A polling interval for a participant whose batch is being computed.

        Everyone due is computed in the next round together, so a participant waits for at
        most the round in progress and their own: poll at half a recent round's time, between
        0.1 and 1 s.
        """
        return int(min(1_000, max(100, 1000 * self.batch_seconds / 2)))

    def failure(self, pid: str) -> str | None:
        """The error of the last failed attempt at ``pid``'s batch, if it failed."""
        return self._failed.get(pid)

    def is_due(self, pid: str) -> bool:
        """All the participant's queries answered, and fewer than N asked or the last answers untold.

        After the last answer the learner takes it too, so its final state is kept.
        """
        store = self.study.store
        answered, asked = store.counts(pid)
        if answered != asked:
            return False
        learning = store.learning_count(pid)
        if learning < self.study.config.queries:
            return True
        return store.checkpointed_answers(pid) < learning

    # ---- the worker ------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._due and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                due = sorted(self._due)  # everyone due now is computed together
                self._due.clear()
                self._busy.update(due)
            start = time.perf_counter()
            try:
                self.advance_many(due)
            except Exception:  # a bug, not one participant's problem: log it, retry on request
                print("torchpref study: computing the next batches failed:", file=sys.stderr)
                traceback.print_exc()
                for pid in due:
                    self._failed[pid] = "internal error"
                    self.learners.pop(pid, None)
                    self._back_off(pid)
            finally:
                with self._cond:
                    self._busy.difference_update(due)
                    self._cond.notify_all()
            elapsed = time.perf_counter() - start
            self.batch_seconds = 0.8 * self.batch_seconds + 0.2 * elapsed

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
        tensors), and each is stored with its learner's checkpoint in its own transaction.
        With ``errors="log"`` (the server's way) a participant whose step fails is logged and
        left for the next request to retry; ``errors="raise"`` raises it.

        Returns:
            The queries handed out, by participant (those with none are left out).
        """
        from ..learner.batched import ask_together

        ready = []  # (participant, learner, learning queries, all queries, b)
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
        batches = ask_together([r[1] for r in ready], [r[4] for r in ready])
        for (participant, learner, learning, queries, _), batch in zip(ready, batches):
            try:
                added = self._store_batch(participant, learner, learning, queries, batch)
            except Exception as err:
                self._fail(participant.id, err, errors)
                continue
            self._succeeded(participant.id)
            if added:
                out[participant.id] = added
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
            return None
        return participant, learner, learning, queries, b

    def _store_batch(self, participant: Participant, learner, learning, queries, batch) -> list[Query]:
        config = self.study.config
        batch_no = queries[-1].batch + 1 if queries else 0
        rows = [
            {"learner_id": q, "pool_index": i} for q, i in zip(batch.ids.tolist(), batch.indices.tolist())
        ]
        repeat = self._repeat(participant, learning, queries, batch_no)
        if repeat is not None:
            rows.insert(repeat[0], repeat[1])
        for i, row in enumerate(rows):
            row.setdefault("left_side", left_side(config.seed, participant.number, len(queries) + i))
        if config.clips:
            self._ensure_clips([row["pool_index"] for row in rows])
        try:
            added = self.study.store.add_batch(
                participant.id, batch_no, rows, learner_checkpoint(learner), expected=len(queries)
            )
        except StaleBatch:
            self.learners.pop(participant.id, None)  # the next attempt rebuilds it from the database
            return []
        self.learners[participant.id] = learner
        return added

    def _repeat(self, participant: Participant, learning, queries, batch_no: int):
        """``(position, row)`` of the repeat planted in this batch, or None.

        Batches 1 .. ``planted_repeats`` get one each: an answered learning query not repeated
        yet, shown with its sides swapped, at a position drawn from the study seed.
        """
        config = self.study.config
        if not 1 <= batch_no <= config.planted_repeats:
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
