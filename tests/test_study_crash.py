"""The study server survives SIGKILLs and damaged checkpoints: benchmarks/study_crash.py, 3 chosen kills."""

from __future__ import annotations

import pytest

from .conftest import CommandFork, script_module

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")


@pytest.fixture(scope="module")
def crash():
    with script_module("benchmarks/study_crash.py", "study_crash_harness") as module:
        yield module


def test_answer_is_deterministic(crash):
    assert crash.answer_for("q0123456789abcdef") == crash.answer_for("q0123456789abcdef")
    assert {crash.answer_for(f"q{i:016x}") for i in range(16)} == {"left", "right"}


# Three chosen kills instead of many random ones (benchmarks/study_crash.py runs 200): as a POST's
# bytes are written, at a quiet moment, and 5 ms after a POST (while the answer is committed and
# replied); a checkpoint damaged before the second restart and before the final one, each time a
# learner's that still has a batch to choose, so that it must be rebuilt from the log.
SCHEDULE = ["after_post", "timed", "after_post_delayed"]
DAMAGE_AT = {2, 3}


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_chosen_kills_lose_nothing(crash, tmp_path):
    queries, batch_size = 10, 3
    study = crash.make_study(tmp_path, queries, batch_size, samples=100, seed=0)
    # each (re)start of the server is a fork of this process, SIGKILLed as a real server (no
    # interpreter start and torch import per restart); benchmarks/study_crash.py starts new ones
    harness = crash.Harness(
        study, tmp_path, queries, batch_size, seed=0, post_wait=60.0, schedule=SCHEDULE, damage_at=DAMAGE_AT,
        start_command=CommandFork,
    )  # fmt: skip
    try:
        summary = harness.run(participants=2, kills=len(SCHEDULE))
    finally:
        harness.stopping.set()
        harness.server.kill()  # never leave a server behind
    assert harness.server.proc is None
    assert summary["problems"] == []
    assert summary["ok"]
    assert summary["kills"] == 3 and summary["restarts"] == 3
    # each kill came at its moment (a POST always came within post_wait)
    modes = {"timed": 1, "after_post": 1, "after_post_delayed": 1, "post_wait_expired": 0}
    assert summary["kill_modes"] == modes
    assert summary["answers_lost"] == 0 and summary["duplicates"] == 0
    assert summary["conflicts"] == 0 and summary["batch_failures"] == 0
    assert summary["integrity_check"] == "ok"
    assert summary["answers_acknowledged"] > 0
    # damaged checkpoints were rebuilt from the log, and every participant finished
    assert summary["checkpoints_damaged"] == 2 and summary["tracebacks_in_log"] == 0
    assert summary["learners_rebuilt_from_log"] >= 2
    assert all("checkpoint of P" in reason for reason in summary["rebuild_reasons"])
    assert summary["participants_done"] == summary["participants"] == summary["logs_that_replay"], summary
    # every acknowledged answer (and a settled pending one) is in the database
    assert summary["answers_in_db"] == summary["answers_acknowledged"]


def test_an_unknown_kill_moment_is_refused(crash, tmp_path):
    harness = crash.Harness(tmp_path, tmp_path, 4, 2, seed=0, schedule=["at_noon"])
    with pytest.raises(ValueError, match="unknown kill moment 'at_noon'"):
        harness.kill_once()
