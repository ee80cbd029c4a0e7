"""Rounds on a Ray cluster: the learners kept on its shards give the local path's queries.

The cluster is a Ray head started by the test on 127.0.0.1 (``ray start --head``, the fixture
that the Ray files share, tests/conftest.py), stopped by signalling its own session only.
"""

from __future__ import annotations

import json
import shutil

import pytest

pytest.importorskip("starlette")

from torchpref.learner.files import DIGESTS_KEY  # noqa: E402
from torchpref.study import Study  # noqa: E402
from torchpref.study.remote import FRESH, STATE, TOLD  # noqa: E402
from torchpref.study.scheduler import Scheduler  # noqa: E402

from .test_study import make_config  # noqa: E402


def run_study(study: Study, scheduler: Scheduler, rounds: int = 10, before=None) -> dict[str, list[tuple]]:
    """Every participant to the end, a round at a time: each one's queries and final state.

    ``before(r, scheduler)`` runs before round ``r`` and may return the scheduler to go on with.
    """
    pids = [p.id for p in study.store.participants()]
    for r in range(rounds):
        if before is not None:
            scheduler = before(r, scheduler) or scheduler
        due = scheduler.due()
        if not due:
            break
        scheduler.round(due)
        for pid in pids:
            for q in study.store.queries(pid):
                if q.answer is None:  # a fixed rule of the pool index: the same answers both ways
                    study.store.record_answer(pid, q.id, "left" if q.pool_index % 3 else "right")
    assert not scheduler.due() and not scheduler._failed
    out = {}
    for pid in pids:
        queries = study.store.queries(pid)
        assert len(queries) == study.config.queries
        out[pid.split("-")[0]] = [(q.batch, q.learner_id, q.pool_index, q.left_side) for q in queries]
        _, answered, meta, tensors = study.store.latest_checkpoint(pid)
        out[pid.split("-")[0] + " state"] = (answered, timeless(json.loads(meta)), tensors)
    return out


def timeless(state):
    """A learner state without its timings (``*_seconds``) and the digests that cover them."""
    if isinstance(state, dict):
        return {k: timeless(v) for k, v in state.items() if not k.endswith("seconds") and k != DIGESTS_KEY}
    if isinstance(state, list):
        return [timeless(v) for v in state]
    return state


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_rounds_on_a_ray_cluster_give_the_local_queries(tmp_path, ray_head, monkeypatch, driver_pool):
    """Whatever a shard holds or loses, every batch and state is the local path's.

    Round 0 builds the learners on the shard from the seeds; round 1 tells them their answers,
    but the shard has forgotten one learner (it is sent whole); before round 2 the shard is
    killed (a new one is sent every state); round 3 is a new scheduler (a restarted worker:
    its learners restored from the database, sent whole) on the same shards.
    """
    import ray  # the ray extra (here, not at collection): a missing package fails, never skips

    address, head, temp = ray_head
    config = make_config(driver_pool, queries=8, batch_size=2, clips=False)  # conftest's pool, read-only
    local, _ = Study.create(tmp_path / "local", config, workers=1, progress=False)
    for i in range(3):
        local.add_participant(f"P{i}")
    local.store.close()
    shutil.copytree(tmp_path / "local", tmp_path / "ray", ignore=shutil.ignore_patterns("*-shm"))
    local, remote = Study(tmp_path / "local"), Study(tmp_path / "ray")
    expected = run_study(local, Scheduler(local))
    monkeypatch.chdir(tmp_path)  # the cluster's workers import the installed torchpref, not ./
    assert not ray.is_initialized()
    first = remote.store.participants()[0].id
    seen = {}

    def upset(r: int, scheduler: Scheduler):
        shards = scheduler.shards()
        seen[r] = (dict(shards.sent), shards.misses, shards.replaced)
        if r == 1:  # the shard forgets a learner the worker thinks it holds
            ray.get(shards.shards[shards.home[first]].ask.remote([], [first]))
        elif r == 2:
            ray.kill(shards.shards[0], no_restart=True)
        elif r == 3:
            restarted = Scheduler(remote, ray_address=address)
            restarted.remote = shards  # the same cluster's shards, the worker's learners new
            return restarted

    scheduler = Scheduler(remote, ray_address=address)
    try:
        got = run_study(remote, scheduler, before=upset)
        assert ray.cluster_resources().get("CPU") == 1  # the head's, joined at its address
        shards = scheduler.remote
        assert len(shards.shards) == 1  # one per CPU of the cluster
        final = (dict(shards.sent), shards.misses, shards.replaced)
        scheduler.close()
    finally:
        ray.shutdown()
    assert seen[1] == ({FRESH: 3, TOLD: 0, STATE: 0}, 0, 0)  # round 0: built from the seeds
    assert seen[2] == ({FRESH: 3, TOLD: 3, STATE: 1}, 1, 0)  # round 1: told, one sent again whole
    assert seen[3] == ({FRESH: 3, TOLD: 6, STATE: 4}, 1, 1)  # round 2: told the lost shard, then whole
    assert final == ({FRESH: 3, TOLD: 6, STATE: 7}, 1, 1)  # round 3: the restarted worker's states
    assert head.poll() is None  # the cluster it joined is left running
    assert got == expected  # every batch, side shown and learner state but its timings
    logs = [p.read_text() for p in temp.glob("session_latest/logs/worker-*")]
    assert any(":actor_name:RoundShard" in text for text in logs)  # the draws ran on that cluster
