"""The study database's writers: group commits of one process, and a queue across processes.

Answers that threads queue while a commit is in progress go into the next transaction together
(each is answered only once it is committed); a write that fails leaves the others of its group
stored; the writers of every process queue on one ``flock`` beside the database, while SQLite's
own lock still keeps out a writer that does not take it.
"""

from __future__ import annotations

import contextlib
import fcntl
import multiprocessing
import os
import sqlite3
import threading
import time

import pytest

from torchpref.errors import StudyError
from torchpref.study import database
from torchpref.study.store import LOCK_SUFFIX, AnswerConflict, Store, UnknownQuery


def make_store(tmp_path, participants: int = 3, queries: int = 4) -> tuple[Store, dict[str, list[str]]]:
    """A bare study database with ``participants`` who each hold ``queries`` unanswered queries."""
    store = Store(tmp_path / "study.sqlite", create=True)
    asked = {}
    for i in range(participants):
        p, _ = store.add_participant(f"P{i}", lambda n: n)
        rows = [{"learner_id": j, "pool_index": j, "left_side": j % 2} for j in range(queries)]
        asked[p.id] = [q.id for q in store.add_batch(p.id, 0, rows, (0, "{}", b"x"), expected=0)]
    return store, asked


@contextlib.contextmanager
def writers_lock(store: Store):
    """Hold the writers' flock from a description of our own, as another process would."""
    with open(str(store.path) + LOCK_SUFFIX, "ab") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def stored(path) -> list[tuple]:
    db = sqlite3.connect(path)
    try:
        return db.execute("SELECT query, participant, answer FROM answers ORDER BY answered_at").fetchall()
    finally:
        db.close()


def test_answers_queued_during_a_commit_are_committed_together_and_only_then_acknowledged(tmp_path):
    store, asked = make_store(tmp_path)
    (a, qa), (b, qb), (c, qc) = asked.items()
    with writers_lock(store):  # the first write waits for the lock; the rest queue behind it
        first = store.submit_answer(a, qa[0], "left")
        time.sleep(0.1)
        group = [
            store.submit_answer(b, qb[0], "right"),
            store.submit_answer(c, qc[0], "same"),
            store.submit_answer(c, "q0123456789abcdef", "left"),  # not one of c's queries
            store.submit_answer(a, qa[0], "right"),  # a different answer to a's first query
            store.submit_answer(a, qa[0], "left"),  # the same answer again
            store.submit_answer(b, qb[1], "left"),
        ]
        time.sleep(0.2)
        assert not first.done() and not any(f.done() for f in group)  # nothing acknowledged yet
        assert stored(store.path) == []  # and nothing committed
    assert first.result(10).answered == 1
    assert group[0].result(10).answered == 1 and not group[0].result().duplicate
    assert group[1].result(10).answered == 1
    with pytest.raises(UnknownQuery):
        group[2].result(10)
    with pytest.raises(AnswerConflict, match="already answered 'left'"):
        group[3].result(10)
    again = group[4].result(10)
    assert again.duplicate and again.answered == 1 and again.query.answer == "left"
    assert group[5].result(10).answered == 2  # counts the answer committed in its own group
    # every write that did not raise is stored once; the failed ones left nothing behind
    assert sorted(stored(store.path)) == sorted(
        [(qa[0], a, "left"), (qb[0], b, "right"), (qc[0], c, "same"), (qb[1], b, "left")]
    )


def test_many_threads_answering_at_once_store_every_answer_once(tmp_path):
    store, asked = make_store(tmp_path, participants=6, queries=8)
    replies: dict[str, list] = {pid: [] for pid in asked}

    def participant(pid: str) -> None:
        for qid in asked[pid]:
            replies[pid].append(store.record_answer(pid, qid, "left"))
            replies[pid].append(store.record_answer(pid, qid, "left"))  # the retry of a lost reply

    threads = [threading.Thread(target=participant, args=(pid,)) for pid in asked]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for got in replies.values():
        assert [r.answered for r in got] == [n for n in range(1, 9) for _ in range(2)]
        assert [r.duplicate for r in got] == [False, True] * 8
    rows = stored(store.path)
    assert len(rows) == 6 * 8 == len({q for q, _, _ in rows})


def test_a_shown_mark_not_waited_for_is_committed_before_the_answer_after_it(tmp_path):
    store, asked = make_store(tmp_path, participants=1)
    ((pid, qids),) = asked.items()
    with writers_lock(store):
        query = store.current_query(pid, wait=False)  # returns while the mark cannot be written
        assert query.id == qids[0] and query.shown_at is None
        answer = store.submit_answer(pid, query.id, "right")
    answer.result(10)
    shown = store.queries(pid)[0]
    assert shown.shown_at is not None and shown.shown_at <= shown.answered_at


def test_a_writer_outside_the_queue_is_still_kept_out_by_sqlites_lock(tmp_path):
    store, asked = make_store(tmp_path, participants=1)
    ((pid, qids),) = asked.items()
    raw = sqlite3.connect(store.path, isolation_level=None)
    raw.execute("BEGIN IMMEDIATE")  # SQLite's write lock, without the writers' flock
    try:
        future = store.submit_answer(pid, qids[0], "left")
        time.sleep(0.3)
        assert not future.done()
    finally:
        raw.execute("COMMIT")
        raw.close()
    assert future.result(10).answered == 1


def test_the_queue_is_a_file_of_the_owner_alone_and_a_read_only_store_makes_none(tmp_path):
    store, _ = make_store(tmp_path, participants=1)
    lock = tmp_path / ("study.sqlite" + LOCK_SUFFIX)
    assert lock.stat().st_mode & 0o777 == 0o600
    store.close()
    lock.unlink()
    readonly = Store(tmp_path / "study.sqlite", readonly=True)
    assert readonly.progress()[0][1] == 0
    with pytest.raises(StudyError, match="read-only"):
        readonly.submit(lambda db: None)
    assert not lock.exists()


def test_the_committing_thread_ends_when_idle_and_comes_back(tmp_path, monkeypatch):
    monkeypatch.setattr(database, "COMMITTER_IDLE_S", 0.05)
    # the committing threads of earlier tests' stores (still in a 2 s wait) are not this store's
    earlier = set(threading.enumerate())
    store, asked = make_store(tmp_path, participants=1)
    ((pid, qids),) = asked.items()

    def committers() -> int:
        return sum(
            t.name == "torchpref-commits" and t.is_alive() and t not in earlier for t in threading.enumerate()
        )

    assert store.record_answer(pid, qids[0], "left").answered == 1
    deadline = time.monotonic() + 5
    while committers() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert committers() == 0
    assert store.record_answer(pid, qids[1], "left").answered == 2


def _answer_in_child(store: Store, pid: str, qid: str, out) -> None:
    out.put(store.record_answer(pid, qid, "right").answered)


def test_a_forked_child_commits_with_its_own_thread(tmp_path):
    store, asked = make_store(tmp_path, participants=1)
    ((pid, qids),) = asked.items()
    assert store.record_answer(pid, qids[0], "left").answered == 1  # the parent's thread runs now
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    child = ctx.Process(target=_answer_in_child, args=(store, pid, qids[1], out))
    child.start()
    try:
        assert out.get(timeout=30) == 2
    finally:
        child.join(30)
        if child.is_alive():
            os.kill(child.pid, 9)
    assert child.exitcode == 0
    assert store.record_answer(pid, qids[2], "left").answered == 3
