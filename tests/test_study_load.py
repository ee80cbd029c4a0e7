"""The study server under load: benchmarks/study_load.py with 3 fast participants, a tiny study."""

from __future__ import annotations

import pytest

from .conftest import CommandFork, script_module

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")


@pytest.fixture(scope="module")
def load():
    with script_module("benchmarks/study_load.py", "study_load_harness") as module:
        yield module


def test_percentile_is_nearest_rank(load):
    assert load.percentile([], 50) is None
    assert load.percentile([3.0, 1.0, 2.0], 50) == 2.0
    assert load.percentile([float(i) for i in range(1, 101)], 99) == 99.0
    assert load.figures([1.0, 2.0])["max"] == 2.0


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_three_fast_participants_lose_nothing(load, tmp_path):
    pool = load.make_pool(tmp_path, trajectories=8, size=None, seed=0)
    # the server is a fork of this process (CommandFork): no interpreter start or torch import
    r = load.run_config(tmp_path, pool, participants=3, mode="fast", queries=6, batch_size=3, samples=100,
                        seed=0, duration_s=60, retry_fraction=0.34, reload_fraction=0.34,
                        start_command=CommandFork)  # fmt: skip
    assert r["problems"] == [] and r["ok"]
    assert r["participants_done"] == 3 and not r["truncated_by_duration"]
    assert r["answers_acknowledged"] == 3 * 6 == r["answers_in_db"]
    assert r["answers_lost"] == 0 and r["duplicates_stored"] == 0
    assert r["errors"] == 0 and r["batch_failures"] == 0
    assert r["reloads"] >= 1 and r["reloads_same_query"] == r["reloads"]
    assert r["duplicate_posts"] >= 3 and r["duplicate_acks_ok"] == r["duplicate_posts"]
    assert r["post_answer_ms"]["n"] == 18
    assert r["next_query_ready_ms"]["after_batch"]["n"] == 3  # one boundary (after 3 of 6) each
    assert r["server_cpu_s"] is not None and r["server_cpu_s"] > 0
    rounds = r["rounds"]  # the round worker's log: the first batches, then at least the second ones
    assert rounds["count"] >= 2 and rounds["first_participants"] == 3
    assert rounds["participants"]["n"] == rounds["count"] - 1
    assert {"prepare", "ask", "store"} <= set(rounds["phases_s"])


def test_study_rounds_quick_mode_prints_each_round(capsys):
    """benchmarks/study_rounds.py in this process: one JSON line a round, with where its time went."""
    import json

    with script_module("benchmarks/study_rounds.py", "study_rounds_bench") as bench:
        code = bench.main(["--participants", "2", "--rounds", "3", "--queries", "4", "--batch-size", "2",
                           "--samples", "50", "--pool-trajectories", "6"])  # fmt: skip
    assert code == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["round"] for r in lines] == [0, 1, 2] and [r["participants"] for r in lines] == [2, 2, 2]
    assert all(r["asked"] == 2 for r in lines[:2]) and "asked" not in lines[2]  # round 2: last checkpoints
    assert all({"prepare", "ask", "store"} <= set(r) for r in lines[:2])
