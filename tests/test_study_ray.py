"""On a Ray cluster: the rounds' learners kept on its shards give the local path's queries, and
every command that joins it keeps its own Ctrl-C and SIGTERM behaviour.

The cluster is a Ray head started by the test on 127.0.0.1 (``ray start --head``, the fixture
that the Ray files share, tests/conftest.py), stopped by signalling its own session only.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("starlette")

from torchpref.learner.files import DIGESTS_KEY  # noqa: E402
from torchpref.study import Study  # noqa: E402
from torchpref.study.remote import STATE, TOLD  # noqa: E402
from torchpref.study.scheduler import Scheduler  # noqa: E402

from .test_study import make_config  # noqa: E402


def run_study(
    study: Study, scheduler: Scheduler, rounds: int = 12, before=None, skip=None
) -> dict[str, list[tuple]]:
    """Every participant to the end, a round at a time: each one's queries and final state.

    ``before(r, scheduler)`` runs before round ``r`` and may return the scheduler to go on with;
    ``skip(r)`` names the participants (by number) who answer nothing after round ``r``.
    """
    pids = [p.id for p in study.store.participants()]
    for r in range(rounds):
        if before is not None:
            scheduler = before(r, scheduler) or scheduler
        due = scheduler.due()
        if not due:
            break
        scheduler.round(due)
        for n, pid in enumerate(pids):
            if skip is not None and n in skip(r):
                continue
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


def twin_studies(tmp_path, pool, participants: int, **config) -> tuple[Study, Study]:
    """Two copies of one new study (``tmp_path/local`` and ``tmp_path/ray``) with ``participants``."""
    config = make_config(pool, clips=False, **config)
    local, _ = Study.create(tmp_path / "local", config, workers=1, progress=False)
    for i in range(participants):
        local.add_participant(f"P{i}")
    local.store.close()
    shutil.copytree(tmp_path / "local", tmp_path / "ray", ignore=shutil.ignore_patterns("*-shm"))
    return Study(tmp_path / "local"), Study(tmp_path / "ray")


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
    """Whatever the shards hold, lose or pass on, every batch and state is the local path's.

    Two shards of half the head's CPU, a shard taking at most 2 participants a round. Round 0
    draws the first batches in the worker (at random: nothing to draw or score); round 1 sends
    the learners to the shards whole (P0, P2 on shard 0, P1 on shard 1); round 2 tells them
    their answers, but shard 0 has forgotten P0's learner (sent whole); P2 skips an answer, so
    round 3 of P0 and P1 goes to one shard (P1's learner sent to shard 0); before round 4
    shard 0 is killed (a new one is sent its states) and 3 participants take both shards again
    (P2 sent to shard 1); round 5 is a new scheduler (a restarted worker: its learners restored
    from the database, sent whole into the shards' learners) on the same shards, and round 6
    (P2's last batch) is told again.
    """
    import ray  # the ray extra (here, not at collection): a missing package fails, never skips

    from torchpref.study.remote import RayRounds

    address, head, temp = ray_head
    local, remote = twin_studies(tmp_path, driver_pool, 3, queries=12, batch_size=2)  # the pool: read-only
    expected = run_study(local, Scheduler(local))
    monkeypatch.chdir(tmp_path)  # the cluster's workers import the installed torchpref, not ./
    assert not ray.is_initialized()
    p0, p1, p2 = (p.id for p in remote.store.participants())
    seen = {}

    def upset(r: int, scheduler: Scheduler):
        shards = scheduler.remote
        seen[r] = (dict(shards.sent), shards.misses, shards.moved, shards.replaced, dict(shards.home))
        if r == 2:  # the shard forgets a learner the worker thinks it holds
            ray.get(shards.shards[shards.home[p0]].ask.remote([], [p0]))
        elif r == 4:
            ray.kill(shards.shards[0], no_restart=True)
        elif r == 5:
            restarted = Scheduler(remote, ray_address=address)
            restarted.remote = shards  # the same cluster's shards, the worker's learners new
            return restarted

    scheduler = Scheduler(remote, ray_address=address)
    handler = signal.getsignal(signal.SIGTERM)
    try:
        scheduler.remote = RayRounds(remote, address, shards=2, cpus=0.5, per_shard=2)
        assert signal.getsignal(signal.SIGTERM) is handler  # Ray's would end a worker mid-round
        got = run_study(remote, scheduler, before=upset, skip=lambda r: {2} if r == 2 else set())
        assert ray.cluster_resources().get("CPU") == 1  # the head's, joined at its address
        shards = scheduler.remote
        final = (dict(shards.sent), shards.misses, shards.moved, shards.replaced, shards.local)
        scheduler.close()
    finally:
        ray.shutdown()
    assert seen[1] == ({TOLD: 0, STATE: 0}, 0, 0, 0, {})  # round 0: the first batches drawn here
    assert seen[2] == ({TOLD: 0, STATE: 3}, 0, 0, 0, {p0: 0, p1: 1, p2: 0})  # round 1: sent whole
    assert seen[3][:4] == ({TOLD: 3, STATE: 4}, 1, 0, 0)  # round 2: told, P0 sent again whole
    assert seen[4] == ({TOLD: 4, STATE: 5}, 1, 1, 0, {p0: 0, p1: 0, p2: 0})  # round 3: P1 moved to shard 0
    # round 4: told the lost shard 0 (P0, P1), then whole; P2 moved to shard 1
    assert seen[5] == ({TOLD: 6, STATE: 8}, 1, 2, 1, {p0: 0, p1: 0, p2: 1})
    assert final == ({TOLD: 7, STATE: 11}, 1, 2, 1, 3)  # round 5 whole, round 6 (P2's last) told
    assert head.poll() is None  # the cluster it joined is left running
    assert got == expected  # every batch, side shown and learner state but its timings
    logs = [p.read_text() for p in temp.glob("session_latest/logs/worker-*")]
    assert any(":actor_name:RoundShard" in text for text in logs)  # the draws ran on that cluster


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_with_no_free_cpu_on_the_cluster_the_rounds_run_here_until_it_has_one(
    tmp_path, ray_head, monkeypatch, driver_pool, capsys
):
    """Another job holds the head's one CPU: no shard is started (it would wait for ever); the
    rounds run here, said in one line; once the CPU is free, the next round goes to a shard.
    When that shard is lost and its CPU taken before a new one starts, the round runs here too.
    Every batch and state is the local path's."""
    import ray
    from ray.util.placement_group import placement_group, remove_placement_group

    from torchpref.workers import join_ray

    address, head, _ = ray_head
    local, remote = twin_studies(tmp_path, driver_pool, 2, queries=8, batch_size=2)
    expected = run_study(local, Scheduler(local))
    monkeypatch.chdir(tmp_path)  # the cluster's workers import the installed torchpref, not ./
    monkeypatch.setattr("torchpref.study.remote.RELEASE_S", 0.5)  # the CPU is taken: no need to wait
    assert not ray.is_initialized()
    held = []

    def hold_the_cpu():  # as another job's tasks would
        deadline = time.monotonic() + 30
        while ray.available_resources().get("CPU", 0) < 1:
            assert time.monotonic() < deadline, "the head's CPU was not free within 30 s"
            time.sleep(0.1)
        held.append(placement_group([{"CPU": 1}]))
        assert held[-1].wait(60)

    try:
        join_ray(address)
        hold_the_cpu()
        used, seen = {}, {}

        def upset(r: int, scheduler: Scheduler):
            used[r] = scheduler.remote is not None
            if r == 2:  # rounds 0 and 1 ran here; the CPU is given back
                remove_placement_group(held.pop())
                while ray.available_resources().get("CPU", 0) < 1:
                    time.sleep(0.1)
                scheduler._cluster_retry_at = time.monotonic()  # not CLUSTER_RETRY_S later
            elif r == 3:  # round 2 ran on a shard; it is lost, and its CPU taken
                seen["shards"] = scheduler.remote
                ray.kill(scheduler.remote.shards[0], no_restart=True)
                hold_the_cpu()

        scheduler = Scheduler(remote, ray_address=address)
        got = run_study(remote, scheduler, before=upset)
        scheduler.close()
    finally:
        for group in held:
            remove_placement_group(group)
        ray.shutdown()
    assert used == {
        0: False,
        1: False,
        2: False,
        3: True,
        4: False,
        5: False,
    }  # before each round (5: none due)
    shards = seen["shards"]
    assert shards.sent == {TOLD: 2, STATE: 2} and shards.replaced == 0  # round 2 whole, round 3 told: lost
    assert got == expected
    said = [line for line in capsys.readouterr().err.splitlines() if line.startswith("torchpref study:")]
    none_free = (
        f"torchpref study: the Ray cluster at {address} has no free CPU for the round shards (1 of 1 "
        "CPU each): 0 of its 1 CPUs free, 1 node; the rounds run here meanwhile (asked again every 30 s)"
    )
    again = f"torchpref study: the Ray cluster at {address} has free CPUs again; the rounds run there"
    assert said == [none_free, again, none_free]
    assert head.poll() is None


def _signalled_when(command, ready, sig, cwd, env=None) -> tuple[int, str]:
    """Run ``command`` (its Ctrl-C left at the default), send ``sig`` once ``ready()``, and wait.

    Returns its exit status and stderr; fails if it is not ready within 120 s or takes more
    than 60 s to stop.
    """
    proc = subprocess.Popen(
        command, cwd=cwd, env=dict(os.environ, OMP_NUM_THREADS="1", **(env or {})),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # a background runner ignores it
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not ready():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "not ready within 120 s"
            time.sleep(0.02)
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    return proc.returncode, stderr


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_reproduce_on_a_ray_cluster_ends_with_143_on_sigterm_keeping_the_runs_done(tmp_path, ray_head):
    """SIGTERM while the runs are out on the cluster: exit 143 like the process backend, at once.

    (Ray's own handler would exit with 15 after its native stack dump.) The runs finished are
    kept whole, and the cluster it joined is left running.
    """
    from torchpref.reproduce.config import config_path

    address, head, _ = ray_head
    config = tmp_path / "tiny.toml"
    text = config_path("batch-size").read_text()
    config.write_text(text.replace('keep = ["b1", "b5", "b10", "b20"]', 'keep = ["b5", "b10"]'))
    out = tmp_path / "out"
    done = lambda: list(out.glob("*/*/seed_*.json"))  # noqa: E731
    status, stderr = _signalled_when(
        [sys.executable, "-m", "torchpref.cli", "reproduce", str(config), "--quick", "--seeds", "3",
         "--backend", "ray", "--address", address, "--out", str(out), "--no-progress"],
        done, signal.SIGTERM, cwd=tmp_path,  # the cluster's workers import the installed torchpref
    )  # fmt: skip
    assert status == 128 + signal.SIGTERM, stderr
    assert "SIGTERM received" not in stderr and "Traceback" not in stderr, stderr
    assert 1 <= len(done()) < 6 and not list(out.rglob("*.tmp"))  # stopped early, nothing half-written
    for path in done():
        assert json.loads(path.read_text())["batches"]
    assert head.poll() is None


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_ray_pool_build_at_ray_address_stops_on_ctrl_c_keeping_its_chunks(tmp_path, ray_head):
    """``pool --backend ray`` joins the cluster that ``RAY_ADDRESS`` names, as ``ray.init`` does;
    Ctrl-C then gives 130 and one line, the chunks written so far kept and no temporary file."""
    address, head, _ = ray_head
    out = tmp_path / "pool"
    chunks = lambda: list(out.glob("chunk_*.safetensors"))  # noqa: E731
    status, stderr = _signalled_when(
        [sys.executable, "-m", "torchpref.cli", "pool", "--task", "lds", "--size", "400000",
         "--chunk-size", "1000", "--out", str(out), "--backend", "ray"],
        chunks, signal.SIGINT, cwd=tmp_path, env={"RAY_ADDRESS": address},
    )  # fmt: skip
    assert status == 130, stderr
    assert stderr.strip().splitlines()[-1] == "error: interrupted", stderr
    assert 1 <= len(chunks()) < 400 and not list(out.glob("*.tmp"))
    assert head.poll() is None
