"""Saving and resuming a learner: the records of a resumed run equal an uninterrupted run's."""

import functools
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from torchpref import QueryPool, SimulatedUser, envs
from torchpref.cli import main
from torchpref.errors import PoolError, UnsupportedError
from torchpref.learner import ActiveLearner, load_checkpoint, read_checkpoint
from torchpref.objectives import VolumeRemoval

W_TRUE = [0.3, -0.5, 0.2, 0.7]
SMALL_RUN = ["--task", "lds", "--pool-size", "500", "--samples", "100", "--holdout", "0", "--queries", "60"]


def make_pool(size: int = 300, seed: int = 0) -> QueryPool:
    return QueryPool.sample(envs.make("lds", dim=4), size, seed=seed)


def make_learner(pool: QueryPool, **options) -> ActiveLearner:
    options = {"batch_size": 5, "num_samples": 100, "w_true": torch.tensor(W_TRUE), "seed": 1, **options}
    return ActiveLearner(pool, **options)


def numbers(batches) -> str:
    """The records as JSON without their timings (JSON, so that NaN equals NaN)."""
    rows = [b.to_json() if hasattr(b, "to_json") else b for b in batches]
    return json.dumps([{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in rows])


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


def test_five_batches_saved_and_loaded_in_a_new_process_continue_exactly(tmp_path):
    # The acceptance test: 5 batches, save, load elsewhere, 5 more == 10 in one go.
    pool = make_pool()
    whole = make_learner(pool).run(SimulatedUser(torch.tensor(W_TRUE), seed=5), 50)
    learner, user = make_learner(pool), SimulatedUser(torch.tensor(W_TRUE), seed=5)
    first = learner.run(user, 25)
    path, out = tmp_path / "learner.safetensors", tmp_path / "rest.json"
    learner.save(path, user=user, records=first)
    script = textwrap.dedent(
        f"""
        import json, torch
        torch.set_num_threads(1)
        from torchpref import QueryPool, envs
        from torchpref.learner import load_checkpoint
        pool = QueryPool.sample(envs.make("lds", dim=4), 300, seed=0)
        saved = load_checkpoint({str(path)!r}, pool)
        rest = saved.learner.run(saved.user, 50)
        json.dump([r.to_json() for r in saved.records + rest], open({str(out)!r}, "w"))
        """
    )
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run([sys.executable, "-c", script], check=True, env=env, timeout=120)
    assert numbers(json.loads(out.read_text())) == numbers(whole)


def test_pending_queries_and_the_posterior_survive_a_save(tmp_path):
    pool = make_pool()
    learner, user = make_learner(pool), SimulatedUser(torch.tensor(W_TRUE), seed=2)
    learner.run(user, 10)
    batch = learner.ask()
    path = tmp_path / "learner.safetensors"
    learner.save(path)
    loaded = ActiveLearner.load(path, pool)
    assert loaded.num_pending == 5 and loaded.num_answered == 10
    assert torch.equal(loaded.posterior().samples, learner.posterior().samples)
    answers = user.answer(batch.psi)
    for each in (learner, loaded):
        each.tell(batch.ids, answers)
    assert torch.equal(loaded.ask().indices, learner.ask().indices)


def test_the_file_is_safetensors_with_its_json_in_the_metadata(tmp_path):
    pool = make_pool()
    learner = make_learner(pool)
    learner.run(SimulatedUser(torch.tensor(W_TRUE), seed=0), 5)
    path = tmp_path / "learner.safetensors"
    learner.save(path, extra={"note": 1})
    meta, tensors = read_checkpoint(path)
    assert meta["config"]["selector"]["name"] == "successive_elimination" and meta["extra"] == {"note": 1}
    assert meta["pool"]["spec"] == pool.spec and len(meta["pool"]["digest"]) == 64
    assert tensors["rng.sampler"].dtype == torch.uint8 and tensors["answered.psi"].shape == (5, 4)
    assert [p.name for p in tmp_path.iterdir()] == ["learner.safetensors"]  # no temporary left


def test_a_pool_of_another_spec_or_content_is_refused(tmp_path):
    pool = make_pool()
    learner = make_learner(pool)
    path = tmp_path / "learner.safetensors"
    learner.save(path)
    with pytest.raises(PoolError, match="another pool"):
        ActiveLearner.load(path, make_pool(seed=1))
    with pytest.raises(PoolError, match="task 'lds'"):
        ActiveLearner.load(path, QueryPool.sample(envs.make("lds", dim=3), 300, seed=0))


def test_a_part_that_cannot_be_named_makes_save_raise(tmp_path):
    learner = make_learner(make_pool(), objective=functools.partial(VolumeRemoval, chunk=512))
    with pytest.raises(UnsupportedError, match="objective"):
        learner.save(tmp_path / "learner.safetensors")
    assert not list(tmp_path.iterdir())


def test_sigkilled_run_resumes_to_the_uninterrupted_result(tmp_path):
    whole, cut, resumed = tmp_path / "whole.json", tmp_path / "cut.json", tmp_path / "resumed.json"
    save = tmp_path / "run.safetensors"
    assert main(["run", *SMALL_RUN, "--quiet", "--out", str(whole)]) == 0  # also builds the cached pool
    env = dict(os.environ, OMP_NUM_THREADS="1")
    command = [sys.executable, "-m", "torchpref.cli", "run", *SMALL_RUN, "--quiet", "--save", str(save)]
    proc = subprocess.Popen([*command, "--out", str(cut)], env=env, stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not save.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.001)
    time.sleep(random.Random(0).uniform(0.0, 0.05))
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL and len(read_checkpoint(save)[0]["records"]) < 6  # mid-run
    assert main(["run", "--resume", str(save), "--quiet", "--out", str(resumed)]) == 0
    expected, got = json.loads(whole.read_text()), json.loads(resumed.read_text())
    assert got["w_true"] == expected["w_true"] and len(got["batches"]) == 6
    assert numbers(got["batches"]) == numbers(expected["batches"])


def test_resume_refuses_a_conflicting_flag(tmp_path, capsys):
    save = tmp_path / "run.safetensors"
    small = [*SMALL_RUN[:-1], "20"]
    assert main(["run", *small, "--quiet", "--save", str(save)]) == 0
    assert main(["run", "--resume", str(save), "--method", "greedy", "--quiet"]) == 2
    assert "--method greedy conflicts with the run saved in" in capsys.readouterr().err
    saved = load_checkpoint(save, make_pool_like_cli())
    assert len(saved.records) == 2 and saved.learner.num_answered == 20


def make_pool_like_cli() -> QueryPool:
    from torchpref.pool import cached_pool

    return cached_pool(envs.make("lds"), 500, 0, progress=False)[0]
