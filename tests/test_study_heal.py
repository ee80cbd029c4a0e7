"""A study heals from damage: checkpoints are a cache, the answer log is the truth."""

from __future__ import annotations

import json
import math
import re
import shutil
import sqlite3
import time

import pytest

pytest.importorskip("starlette")
pytest.importorskip("httpx2")

from starlette.testclient import TestClient  # noqa: E402

from torchpref import QueryPool, envs  # noqa: E402
from torchpref.errors import StudyError  # noqa: E402
from torchpref.study import Study, StudyConfig, pool_identity  # noqa: E402
from torchpref.study.scheduler import Scheduler  # noqa: E402
from torchpref.study.server import create_app  # noqa: E402


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    pool_dir = tmp_path_factory.mktemp("pool") / "driver"
    QueryPool.build(envs.make("driver"), pool_dir, pairs_from=8, seed=0)
    pool = QueryPool.load(pool_dir)
    config = StudyConfig(
        task="driver", pool=str(pool_dir), pool_identity=pool_identity(pool), queries=9, batch_size=3,
        samples=100, clips=False, repeats=1,
    )  # fmt: skip
    directory = tmp_path_factory.mktemp("study") / "template"
    Study.create(directory, config, progress=False)
    return directory


def copy_of(template, tmp_path, name):
    shutil.copytree(template, tmp_path / name)
    return Study(tmp_path / name)


def answer(study, token, limit: int | None = None):
    """Answer (at most ``limit``) queries through the API; returns how many it answered."""
    headers = {"Authorization": f"Bearer {token}"}
    done = 0
    with TestClient(create_app(study)) as client:
        for _ in range(200):
            if limit is not None and done >= limit:
                return done
            body = client.get("/api/query", headers=headers).json()
            if body.get("done"):
                assert client.app.scheduler.wait_idle()  # the final checkpoint, after the last answer
                return done
            if body.get("preparing"):
                client.app.scheduler.wait_idle()
                continue
            choice = "left" if body["answered"] % 3 else "right"
            reply = client.post(
                "/api/answer", headers=headers, json={"query": body["query"], "answer": choice}
            )
            assert reply.status_code == 200, reply.text
            done += 1
    raise AssertionError("the study did not end")


def sequence(study, pid):
    return [
        (q.pool_index, q.learner_id, q.left_side, q.repeat_of is not None) for q in study.store.queries(pid)
    ]


def flip_blob_byte(study, pid):
    db = sqlite3.connect(study.directory / "study.sqlite")
    batch, blob = db.execute(
        "SELECT batch, tensors FROM checkpoints WHERE participant = ? ORDER BY batch DESC LIMIT 1", (pid,)
    ).fetchone()
    blob = bytearray(blob)
    blob[len(blob) // 2] ^= 0x01
    db.execute(
        "UPDATE checkpoints SET tensors = ? WHERE participant = ? AND batch = ?", (bytes(blob), pid, batch)
    )
    db.commit()
    db.close()


@pytest.fixture(scope="module")
def control(template, tmp_path_factory):
    """The undamaged run: one participant answers everything, one server."""
    study = copy_of(template, tmp_path_factory.mktemp("control"), "study")
    p = study.add_participant()
    answer(study, p["token"])
    return sequence(study, p["participant"])


def damage_blob(study, pid):
    flip_blob_byte(study, pid)


def damage_meta(study, pid):
    db = sqlite3.connect(study.directory / "study.sqlite")
    db.execute(
        "UPDATE checkpoints SET meta = substr(meta, 1, length(meta) - 7) WHERE participant = ?", (pid,)
    )
    db.commit()
    db.close()


def damage_state(study, pid):
    # valid JSON, but not what was written: the digests catch it
    db = sqlite3.connect(study.directory / "study.sqlite")
    for batch, meta in db.execute(
        "SELECT batch, meta FROM checkpoints WHERE participant = ?", (pid,)
    ).fetchall():
        state = json.loads(meta)
        state["state"]["next_id"] += 1
        db.execute("UPDATE checkpoints SET meta = ? WHERE participant = ? AND batch = ?",
                   (json.dumps(state), pid, batch))  # fmt: skip
    db.commit()
    db.close()


def damage_count(study, pid):
    db = sqlite3.connect(study.directory / "study.sqlite")
    db.execute("UPDATE checkpoints SET answered = answered + 1 WHERE participant = ?", (pid,))
    db.commit()
    db.close()


@pytest.mark.parametrize(
    "damage, reason",
    [
        (damage_blob, "is unreadable|does not match its SHA-256"),
        (damage_meta, "is unreadable"),
        (damage_state, "its JSON metadata does not match its SHA-256"),
        (damage_count, "disagrees with the answer log"),
    ],
)
def test_a_damaged_checkpoint_is_rebuilt_from_the_log_with_the_same_queries(
    template, tmp_path, capsys, control, damage, reason
):
    study = copy_of(template, tmp_path, "study")
    p = study.add_participant()
    assert answer(study, p["token"], limit=4) == 4  # mid-study: batch 1 (with its repeat) is pending
    damage(study, p["participant"])
    capsys.readouterr()
    restarted = Study(study.directory)
    answer(restarted, p["token"])
    err = capsys.readouterr().err
    assert sequence(restarted, p["participant"]) == control
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err  # one line, no traceback, no failure
    assert "rebuilt the learner of " + p["participant"] + " from the answer log" in lines[0]
    assert re.search(reason, lines[0]), lines[0]
    assert restarted.store.latest_checkpoint(p["participant"])[1] == 9  # the final state, sound again
    assert restarted.learner_for(restarted.store.participant(p["participant"]),
                                 [q for q in restarted.store.queries(p["participant"]) if q.repeat_of is None]
                                 )[1] is None  # fmt: skip


def test_the_replayed_learner_equals_the_checkpointed_one(template, tmp_path):
    study = copy_of(template, tmp_path, "study")
    p = study.add_participant()
    answer(study, p["token"], limit=7)
    participant = study.store.participant(p["participant"])
    learning = [q for q in study.store.queries(participant.id) if q.repeat_of is None]
    restored, reason = study.learner_for(participant, learning)
    assert reason is None
    replayed = study.replay_learner(participant, learning)
    a, b = restored.state_dict(), replayed.state_dict()
    assert sorted(k for k in a if hasattr(a[k], "shape")) == sorted(k for k in b if hasattr(b[k], "shape"))
    for key, value in a.items():
        if hasattr(value, "shape"):
            assert value.equal(b[key]), key
    assert a["state"]["next_id"] == b["state"]["next_id"]


def test_a_log_that_does_not_replay_backs_off_and_logs_once(template, tmp_path, capsys, monkeypatch):
    study = copy_of(template, tmp_path, "study")
    p = study.add_participant()
    answer(study, p["token"], limit=4)
    damage_blob(study, p["participant"])
    restarted = Study(study.directory)
    attempts = []

    def refuse(participant, learning):
        attempts.append(1)
        raise StudyError(f"the answer log of {participant.id} does not replay: batch 1 comes out otherwise")

    monkeypatch.setattr(restarted, "replay_learner", refuse)
    headers = {"Authorization": f"Bearer {p['token']}"}
    capsys.readouterr()
    with TestClient(create_app(restarted)) as client:
        for _ in range(3):  # the rest of batch 1: the next batch is due
            body = client.get("/api/query", headers=headers).json()
            client.post("/api/answer", headers=headers, json={"query": body["query"], "answer": "left"})
        replies, start = [], time.monotonic()
        for _ in range(60):  # a page polling fast: one attempt, then waits of 1 s, 2 s, 4 s, ...
            client.app.scheduler.wait_idle()
            replies.append(client.get("/api/query", headers=headers).json())
        elapsed = time.monotonic() - start
    err = capsys.readouterr().err
    assert 1 <= len(attempts) <= 1 + math.floor(math.log2(1 + elapsed)), (attempts, elapsed)
    assert all(r.get("preparing") for r in replies) and replies[-1]["problem"]
    assert len([line for line in err.splitlines() if line.strip()]) == 1
    assert "the next batch of " + p["participant"] + " failed (StudyError: the answer log" in err
    assert "retrying in 1 s" in err and "Traceback" not in err


def test_backoff_doubles_and_a_success_clears_it(template, tmp_path, monkeypatch):
    study = copy_of(template, tmp_path, "study")
    sched = Scheduler(study)
    clock = [100.0]
    monkeypatch.setattr("torchpref.study.scheduler.time.monotonic", lambda: clock[0])
    delays = [sched._back_off("p") for _ in range(9)]
    assert delays == [1, 2, 4, 8, 16, 32, 60, 60, 60]
    sched._succeeded("p")
    assert sched._back_off("p") == 1
