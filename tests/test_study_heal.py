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

from torchpref.errors import StudyError  # noqa: E402
from torchpref.study import Study, StudyConfig  # noqa: E402
from torchpref.study.scheduler import Scheduler  # noqa: E402
from torchpref.study.server import create_app  # noqa: E402

from .test_study import make_config  # noqa: E402


@pytest.fixture(scope="module")
def template(tmp_path_factory, driver_pool):
    config = make_config(driver_pool, queries=9, batch_size=3, samples=100, clips=False, repeats=1)
    directory = tmp_path_factory.mktemp("study") / "template"
    Study.create(directory, config, workers=1, progress=False)
    return directory


def copy_of(template, tmp_path, name):
    shutil.copytree(template, tmp_path / name, ignore=shutil.ignore_patterns("*-shm"))
    return Study(tmp_path / name)


def answer(study, token, limit: int | None = None):
    """Answer (at most ``limit``) queries through the API; returns how many it answered."""
    headers = {"Authorization": f"Bearer {token}"}
    done = 0
    with TestClient(create_app(study, "thread")) as client:
        for _ in range(200):
            if limit is not None and done >= limit:
                return done
            body = client.get("/api/query", headers=headers).json()
            if body.get("done"):
                assert client.app.rounds.wait_idle()  # the final checkpoint, after the last answer
                return done
            if body.get("preparing"):
                client.app.rounds.wait_idle()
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
    untold = learning[restored.num_answered :]  # the scheduler tells a checkpoint the answers after it
    if untold and all(q.answer is not None for q in untold):
        restored.tell([q.learner_id for q in untold], [q.outcome for q in untold])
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
    with TestClient(create_app(restarted, "thread")) as client:
        for _ in range(3):  # the rest of batch 1: the next batch is due
            body = client.get("/api/query", headers=headers).json()
            client.post("/api/answer", headers=headers, json={"query": body["query"], "answer": "left"})
        replies, start = [], time.monotonic()
        for _ in range(60):  # a page polling fast: one attempt, then waits of 1 s, 2 s, 4 s, ...
            client.app.rounds.wait_idle()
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


# ---- damaged databases ---------------------------------------------------------------------------
def raw(study_dir):
    db = sqlite3.connect(study_dir / "study.sqlite", isolation_level=None)
    db.execute("PRAGMA ignore_check_constraints = ON")
    return db


@pytest.fixture
def answered(template, tmp_path):
    """A study copy with one participant who answered 4 queries, closed."""
    study = copy_of(template, tmp_path, "study")
    p = study.add_participant()
    answer(study, p["token"], limit=4)
    study.store.close()
    return study.directory, p


def run_cli(*args):
    from torchpref.cli import main

    return main(list(args))


def one_error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    return err[0]


def test_an_edited_configuration_is_refused(answered, capsys):
    directory, _ = answered
    db = raw(directory)
    text = db.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()[0]
    db.execute(
        "UPDATE meta SET value = ? WHERE key = 'config'", (text.replace('"queries": 9', '"queries": 12'),)
    )
    with pytest.raises(StudyError, match="table meta holds a configuration that does not match its SHA-256"):
        Study(directory)
    assert run_cli("study", "status", str(directory)) == 2
    assert "does not match its SHA-256" in one_error_line(capsys)
    # a study of an older torchpref has no digest: the values are still checked by type
    db.execute("DELETE FROM meta WHERE key = 'config_sha256'")
    db.execute(
        "UPDATE meta SET value = ? WHERE key = 'config'", (text.replace('"queries": 9', '"queries": "9"'),)
    )
    with pytest.raises(StudyError, match=r"damaged \(table meta\): queries is '9', not of type int"):
        Study(directory)
    db.execute(
        "UPDATE meta SET value = ? WHERE key = 'config'", (text.replace('"queries": 9', '"queries": 90'),)
    )
    with pytest.raises(StudyError, match=r"damaged \(table meta\): 90 queries per participant is more"):
        Study(directory).status() and Study(directory).pool  # noqa: B018


def test_an_answer_the_schema_forbids_is_refused_naming_the_table(answered, capsys, tmp_path):
    directory, p = answered
    db = raw(directory)
    db.execute("DROP TRIGGER answers_append_only_update")  # as a byte edit of the file would
    query = db.execute("SELECT query FROM answers LIMIT 1").fetchone()[0]
    db.execute("UPDATE answers SET answer = 'sbme' WHERE query = ?", (query,))
    db.close()
    out = tmp_path / "answers.json"
    assert run_cli("study", "export", str(directory), "--out", str(out)) == 2
    line = one_error_line(capsys)
    assert "damaged: table answers holds the answer 'sbme'" in line and query in line and not out.exists()
    assert run_cli("study", "status", str(directory), "--check") == 1
    assert "table answers holds the answer 'sbme'" in capsys.readouterr().err


def test_a_weak_answer_in_a_study_without_them_is_refused(answered, tmp_path):
    directory, _ = answered
    db = raw(directory)
    db.execute("DROP TRIGGER answers_append_only_update")
    db.execute("UPDATE answers SET answer = 'same', outcome = 0 WHERE rowid = 1")
    db.close()
    with pytest.raises(StudyError, match="holds the answer 'same', which this study does not take"):
        Study(directory, readonly=True).export(tmp_path / "a.csv")


def test_a_damaged_page_is_refused_on_open_naming_the_table(answered, capsys):
    directory, _ = answered
    db = raw(directory)
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    page_size = db.execute("PRAGMA page_size").fetchone()[0]
    (page,) = db.execute("SELECT rootpage FROM sqlite_master WHERE name = 'queries'").fetchone()
    db.close()
    path = directory / "study.sqlite"
    data = bytearray(path.read_bytes())
    start = (page - 1) * page_size
    data[start + 1 : start + 5] = b"\xff\xff\xff\xff"  # the page's first freeblock and cell count
    path.write_bytes(bytes(data))
    assert run_cli("study", "status", str(directory)) == 2
    line = one_error_line(capsys)
    assert line.startswith(f"error: {path} is damaged (") and "restore it from a backup" in line
    assert "queries" in line
    with pytest.raises(StudyError, match="is damaged"):
        Study(directory)


def test_a_damaged_page_count_is_one_line_not_an_internal_error(answered, capsys):
    directory, _ = answered
    raw(directory).execute("PRAGMA wal_checkpoint(TRUNCATE)")
    path = directory / "study.sqlite"
    data = bytearray(path.read_bytes())
    data[28:32] = (3).to_bytes(4, "big")  # the header's page count
    path.write_bytes(bytes(data))
    for command in (
        ["status", str(directory)],
        ["export", str(directory), "--out", str(directory / "a.json")],
    ):
        assert run_cli("study", *command) == 2
        line = one_error_line(capsys)
        assert "is damaged (SQLite cannot read it:" in line and "internal error" not in line


def test_status_check_names_an_index_that_disagrees_with_its_table(answered, capsys):
    directory, _ = answered
    db = raw(directory)
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    try:
        pages = [r[0] for r in db.execute("SELECT pageno FROM dbstat WHERE name = 'answers_by_participant'")]
    except sqlite3.OperationalError:
        pytest.fail("this SQLite has no dbstat table; the test needs it to find the index's page")
    pid = db.execute("SELECT participant FROM answers LIMIT 1").fetchone()[0].encode()
    page_size = db.execute("PRAGMA page_size").fetchone()[0]
    db.close()
    path = directory / "study.sqlite"
    data = bytearray(path.read_bytes())
    start = (pages[0] - 1) * page_size
    at = data.rfind(pid, start, start + page_size)
    data[at + len(pid) - 1] ^= 0x01  # one index entry now names no participant
    path.write_bytes(bytes(data))
    assert run_cli("study", "status", str(directory), "--check") == 1
    out = capsys.readouterr()
    assert "integrity_check: table answers:" in out.err and "answers_by_participant" in out.err
    assert json.loads(out.out)["check"]["ok"] is False


def test_status_export_and_report_open_a_read_only_study(answered, capsys, tmp_path, monkeypatch):
    directory, _ = answered
    raw(directory).execute("PRAGMA wal_checkpoint(TRUNCATE)")
    for extra in ("-wal", "-shm"):
        (directory / f"study.sqlite{extra}").unlink(missing_ok=True)
    before, listing = (directory / "study.sqlite").read_bytes(), sorted(directory.iterdir())
    # the tests run as root, whom permissions do not stop: the folder is read-only as os.access says
    real_access = __import__("os").access
    monkeypatch.setattr(
        "torchpref.study.store.os.access",
        lambda p, mode: False if mode & __import__("os").W_OK else real_access(p, mode),
    )
    assert run_cli("study", "status", str(directory)) == 0
    assert json.loads(capsys.readouterr().out)["answers"] == 4
    assert run_cli("study", "export", str(directory), "--out", str(tmp_path / "a.csv")) == 0
    assert run_cli("study", "status", str(directory), "--check") == 0
    assert sorted(directory.iterdir()) == listing  # no -wal or -shm made
    assert (directory / "study.sqlite").read_bytes() == before
    with pytest.raises(StudyError, match="opened read-only"):
        Study(directory, readonly=True).add_participant()


def test_files_and_folders_are_the_owners_alone(answered, tmp_path):
    directory, _ = answered
    assert directory.stat().st_mode & 0o777 == 0o700
    for name in ("study.sqlite", "study.sqlite-wal", "study.sqlite-shm"):
        if (directory / name).exists():
            assert (directory / name).stat().st_mode & 0o777 == 0o600, name


def test_a_create_interrupted_is_finished_by_running_it_again(template, tmp_path, capsys):
    study = Study(template)
    config = study.config
    target = tmp_path / "again"
    Study.create(target, config, workers=1, progress=False)
    db = raw(target)
    db.execute("DELETE FROM meta WHERE key = 'complete'")  # as a crash before the end would leave it
    db.close()
    with pytest.raises(StudyError, match="run the same torchpref study create again"):
        Study(target)
    again, _ = Study.create(target, config, workers=1, progress=False)
    assert again.status()["participants"] == []
    other = StudyConfig(**{**json.loads(config.to_json()), "queries": 6})
    db = raw(target)
    db.execute("DELETE FROM meta WHERE key = 'complete'")
    db.close()
    with pytest.raises(StudyError, match="creation was interrupted, with another configuration"):
        Study.create(target, other, workers=1, progress=False)
    Study.create(tmp_path / "fresh", config, workers=1, progress=False)
    with pytest.raises(StudyError, match="already holds a study; choose another folder"):
        Study.create(tmp_path / "fresh", config, workers=1, progress=False)
