"""The rounds out of the server's process: the worker starts, stops, dies and restarts with it.

The server (``torchpref study serve`` on 127.0.0.1, in a fork of the test process) and its round
worker (a spawned process, as a participant meets it) share only the database; the worker is
SIGKILLed while its published state says a round is running, and the study must still finish
with every answer stored once and each log replaying.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import time

import pytest

from .conftest import CommandFork, script_module

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")

from torchpref.study import Study  # noqa: E402
from torchpref.study.rounds import RoundProcess, preparing  # noqa: E402
from torchpref.study.scheduler import RoundTimes  # noqa: E402


@pytest.fixture(scope="module")
def crash():
    with script_module("benchmarks/study_crash.py", "study_crash_for_rounds") as module:
        yield module


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (dead, not yet reaped by its parent) counts as gone
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def round_state(db: sqlite3.Connection) -> dict:
    import json

    row = db.execute("SELECT value FROM meta WHERE key = 'round_state'").fetchone()
    return json.loads(row[0]) if row else {}


def wait_for(condition, timeout: float, step: float = 0.01):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"not within {timeout} s")


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_round_worker_killed_mid_round_loses_nothing(crash, tmp_path):
    queries, batch_size = 6, 3
    study_dir = crash.make_study(tmp_path, queries, batch_size, samples=100, seed=0)
    study = Study(study_dir)
    people = [study.add_participant(f"P{i}") for i in range(2)]
    server = crash.Server(study_dir, tmp_path / "server.log", CommandFork)  # no torch import per start
    db = sqlite3.connect(study_dir / "study.sqlite", timeout=30, isolation_level=None)
    acked: dict[str, str] = {}
    try:
        server.start()
        first = wait_for(lambda: round_state(db).get("worker"), 90)
        assert first != server.proc.pid and alive(first)

        def answer_one(p) -> str:
            """Answer the participant's current query: "answered", "done" or "preparing"."""
            status, body = crash.request(server.port, "GET", "/api/query", p["token"])
            assert status == 200, body
            if "query" not in body:
                assert body.get("done") or body["preparing"] and body["retry_after_ms"] >= 100, body
                return "done" if body.get("done") else "preparing"
            answer = crash.answer_for(body["query"])
            status, ack = crash.request(server.port, "POST", "/api/answer", p["token"],
                                        {"query": body["query"], "answer": answer})  # fmt: skip
            assert status == 200 and ack["stored"] and not ack["duplicate"], ack
            acked[body["query"]] = answer
            return "answered"

        # the first batches: answer P0's, then kill the worker while the round of its next runs
        wait_for(lambda: answer_one(people[0]) == "answered", 90, step=0.05)
        while answer_one(people[0]) == "answered":
            pass
        running = wait_for(lambda: round_state(db).get("round"), 30, step=0.001)
        os.kill(first, signal.SIGKILL)
        assert running["participants"] >= 1
        second = wait_for(lambda: (w := round_state(db).get("worker")) != first and w, 90)
        assert alive(second) and not alive(first)
        # the participants go on to the end
        done = set()
        deadline = time.monotonic() + 120
        while len(done) < len(people) and time.monotonic() < deadline:
            for i, p in enumerate(people):
                if i not in done:
                    step = answer_one(p)
                    if step == "done":
                        done.add(i)
                    elif step == "preparing":
                        time.sleep(0.02)
        assert len(done) == len(people)
        wait_for(lambda: not study.store.due_participants(queries), 60)  # the final checkpoints
        # killing the server takes its worker with it (no orphan left computing)
        os.kill(server.proc.pid, signal.SIGKILL)
        wait_for(lambda: not alive(second), 10)
    finally:
        server.kill()
    log = (tmp_path / "server.log").read_text()
    assert f"the round worker (pid {first}) exited with -9; starting it again" in log
    assert "Traceback" not in log
    total, distinct = db.execute("SELECT COUNT(*), COUNT(DISTINCT query) FROM answers").fetchone()
    assert total == distinct == len(acked) == len(people) * queries
    stored = dict(db.execute("SELECT query, answer FROM answers"))
    assert stored == acked
    again = Study(study_dir)
    for participant in again.store.participants():
        learning = [q for q in again.store.queries(participant.id) if q.repeat_of is None]
        again.replay_learner(participant, learning)  # raises unless every batch replays
        assert again.store.checkpointed_answers(participant.id) == queries


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_worker_stops_with_its_server_and_answers_from_the_database(crash, tmp_path):
    study_dir = crash.make_study(tmp_path, 4, 2, samples=100, seed=0)
    study = Study(study_dir)
    p = study.add_participant()
    rounds = RoundProcess(study)
    rounds.start()
    try:
        assert rounds.wait_idle(90)  # the first batch, computed by the worker
        pid = rounds.pid
        assert study.store.round_state()["worker"] == pid != os.getpid()
        assert study.store.current_query(p["participant"]) is not None
    finally:
        rounds.stop()
    assert rounds.process is None and not alive(pid)
    assert rounds.restarts == 0


def test_retry_after_comes_from_the_measured_rounds(tmp_path, crash):
    study_dir = crash.make_study(tmp_path, 4, 2, samples=100, seed=0)
    study = Study(study_dir)
    p = study.add_participant()
    participant = study.store.participant(p["participant"])
    assert preparing(study.store, participant)["retry_after_ms"] == 500  # nothing measured yet
    first = {"started": 100.0, "participants": 500, "expected_s": None}  # the first round, unmeasured
    study.store.set_round_state({"round": first, "fixed_s": None, "per_participant_s": None})
    assert preparing(study.store, participant, now=100.4)["retry_after_ms"] == 500
    assert preparing(study.store, participant, now=103.0)["retry_after_ms"] == 1500 + 20  # half of 3 s so far
    assert preparing(study.store, participant, now=160.0)["retry_after_ms"] == 2000 + 20  # at most 2 s
    times = RoundTimes()
    for n, s in ((1, 0.3), (4, 0.6), (8, 1.0)):
        times.add(n, s)
    fixed, per = times.fit()
    assert fixed == pytest.approx(0.2) and per == pytest.approx(0.1)
    state = {"fixed_s": fixed, "per_participant_s": per, "last_participants": 8, "backing_off": {}}
    study.store.set_round_state({**state, "round": None})
    assert preparing(study.store, participant)["retry_after_ms"] == int(1000 * 1.0 / 2 + 20)  # half of it
    c = participant.created_at
    running = {"started": c + 0.5, "participants": 10, "expected_s": 1.2}
    # due before the round started (added before it, no answer yet): the rest of this round
    study.store.set_round_state({**state, "round": running})
    reply = preparing(study.store, participant, now=c + 1.0)
    assert reply["retry_after_ms"] == pytest.approx(1000 * 0.7 / 2 + 20, abs=1)
    # due after it started: the rest of it and one more round of its size
    study.store.set_round_state({**state, "round": {**running, "started": c - 5}})
    reply = preparing(study.store, participant, now=c - 4.5)
    assert reply["retry_after_ms"] == pytest.approx(1000 * (0.7 + 0.2 + 0.1 * 10) / 2 + 20, abs=1)
    # a round later than expected: a tenth of its expected time left, then the next round
    reply = preparing(study.store, participant, now=c + 10)
    assert reply["retry_after_ms"] == pytest.approx(1000 * (0.12 + 1.2) / 2 + 20, abs=1)
    # little left: all of it
    study.store.set_round_state({**state, "round": {**running, "expected_s": 0.3}})
    reply = preparing(study.store, participant, now=c + 0.6)
    assert reply["retry_after_ms"] == pytest.approx(1000 * 0.2 + 20, abs=1)
    now = time.time()
    study.store.set_round_state({**state, "round": None, "backing_off": {participant.id: [now + 30, "boom"]}})
    reply = preparing(study.store, participant, now=now)
    assert reply["problem"] and reply["retry_after_ms"] == 10_000  # at most 10 s


def test_ray_rounds_split_where_the_shards_own_times_say():
    """Participants per shard: PER_SHARD until the shards' calls fit a fixed and a per-participant
    time, then their ratio (a round shares out once its participants' part passes the fixed part)."""
    from torchpref.study.remote import PER_SHARD, RayRounds

    rounds = RayRounds.__new__(RayRounds)  # its routing alone: no cluster joined
    rounds.fixed_per_shard, rounds.shard_times = None, RoundTimes()
    rounds.shards, rounds.home = [object(), object()], {}
    assert rounds.per_shard == PER_SHARD
    rounds.shard_times.add(1, 0.31)
    assert rounds.per_shard == PER_SHARD  # one size of call: no fixed part to go on
    rounds.shard_times.add(21, 0.51)
    assert rounds.per_shard == pytest.approx(0.30 / 0.01)
    assert set(rounds.route([f"p{i}" for i in range(30)]).values()) == {0}  # 30 on one shard
    route = rounds.route([f"p{i}" for i in range(31)])  # 31: two shards of at most 16 each
    assert [route[f"p{i}"] for i in range(31)] == [0] * 16 + [1] * 15
