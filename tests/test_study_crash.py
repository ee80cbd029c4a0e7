"""The study server survives SIGKILLs and damaged checkpoints: benchmarks/study_crash.py, 10 kills."""

from __future__ import annotations

import pytest

from .conftest import script_module

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")


@pytest.fixture(scope="module")
def crash():
    with script_module("benchmarks/study_crash.py", "study_crash_harness") as module:
        yield module


def test_answer_is_deterministic(crash):
    assert crash.answer_for("q0123456789abcdef") == crash.answer_for("q0123456789abcdef")
    assert {crash.answer_for(f"q{i:016x}") for i in range(16)} == {"left", "right"}


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_ten_kills_lose_nothing(crash, tmp_path):
    queries, batch_size = 10, 3
    study = crash.make_study(tmp_path, queries, batch_size, samples=100, seed=0)
    harness = crash.Harness(
        study, tmp_path, queries, batch_size, seed=0, post_fraction=0.5, damage_fraction=0.5
    )
    try:
        summary = harness.run(participants=2, kills=10)
    finally:
        harness.stopping.set()
        harness.server.kill()  # never leave a server behind
    assert harness.server.proc is None
    assert summary["problems"] == []
    assert summary["ok"]
    assert summary["kills"] == 10 and summary["restarts"] == 10
    assert summary["answers_lost"] == 0 and summary["duplicates"] == 0
    assert summary["conflicts"] == 0 and summary["batch_failures"] == 0
    assert summary["integrity_check"] == "ok"
    assert summary["answers_acknowledged"] > 0
    # damaged checkpoints were rebuilt from the log, and every participant finished
    assert summary["checkpoints_damaged"] > 0 and summary["tracebacks_in_log"] == 0
    # (a learner rebuilt and killed before its next checkpoint is rebuilt again on the restart)
    assert summary["learners_rebuilt_from_log"] >= 1
    assert all("checkpoint of P" in reason for reason in summary["rebuild_reasons"])
    assert summary["participants_done"] == summary["participants"] == summary["logs_that_replay"], summary
    # every acknowledged answer (and a settled pending one) is in the database
    assert summary["answers_in_db"] == summary["answers_acknowledged"]
