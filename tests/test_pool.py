import json

import pytest
import torch

from torchpref import envs
from torchpref.pool import QueryPool, cache_key, cached_pool, chunk_seed

from .conftest import forked


@pytest.fixture
def lds():
    return envs.make("lds", dim=3)


def test_sample_shapes_psi_and_bounds(lds):
    pool = QueryPool.sample(lds, 250, seed=1, chunk_size=100)
    assert (
        pool.inputs.shape == (250, 2, 3) and pool.features.shape == (250, 2, 3) and pool.psi.shape == (250, 3)
    )
    torch.testing.assert_close(pool.psi, pool.features[:, 0] - pool.features[:, 1])
    assert pool.inputs.abs().max() <= 1
    assert pool.manifest["task"] == "lds" and pool.manifest["seed"] == 1


def test_same_seed_same_pool_other_seed_other_pool(lds):
    a = QueryPool.sample(lds, 120, seed=3, chunk_size=50)
    b = QueryPool.sample(lds, 120, seed=3, chunk_size=50)
    c = QueryPool.sample(lds, 120, seed=4, chunk_size=50)
    assert torch.equal(a.inputs, b.inputs)
    assert not torch.equal(a.inputs, c.inputs)


def test_chunks_are_seeded_by_pool_seed_and_number(lds):
    # a bigger pool with the same seed and chunk size starts with the smaller one
    small = QueryPool.sample(lds, 100, seed=5, chunk_size=50)
    big = QueryPool.sample(lds, 200, seed=5, chunk_size=50)
    assert torch.equal(big.inputs[:100], small.inputs)
    assert len({chunk_seed(0, i) for i in range(100)} | {chunk_seed(1, i) for i in range(100)}) == 200


def test_save_load_round_trip(tmp_path, lds):
    pool = QueryPool.sample(lds, 130, seed=2, chunk_size=50)
    pool.save(tmp_path / "p")
    files = sorted(p.name for p in (tmp_path / "p").iterdir())
    assert files == [
        "chunk_00000.safetensors",
        "chunk_00001.safetensors",
        "chunk_00002.safetensors",
        "manifest.json",
    ]
    manifest = json.loads((tmp_path / "p" / "manifest.json").read_text())
    assert manifest["spec"]["feature_names"] == ["u0", "u1", "u2"] and "torch" in manifest["versions"]
    back = QueryPool.load(tmp_path / "p", spec=lds.spec())
    assert torch.equal(back.inputs, pool.inputs) and torch.equal(back.psi, pool.psi)


def test_refused_for_another_spec(tmp_path, lds):
    QueryPool.sample(lds, 20, seed=0).save(tmp_path / "p")
    with pytest.raises(ValueError, match=r"built for task 'lds' \(dim=3\).*not for task 'lds' \(dim=4\)"):
        QueryPool.load(tmp_path / "p", spec=envs.make("lds", dim=4).spec())


def test_missing_pool_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no pool in"):
        QueryPool.load(tmp_path / "nothing")


def test_build_writes_chunks_and_resumes(tmp_path, lds):
    full = QueryPool.build(lds, tmp_path / "full", 230, seed=7, chunk_size=50, progress=False)
    # simulate a killed build: remove two chunks and mark it incomplete
    part = tmp_path / "part"
    QueryPool.build(lds, part, 230, seed=7, chunk_size=50, progress=False)
    (part / "chunk_00001.safetensors").unlink()
    (part / "chunk_00004.safetensors").unlink()
    manifest = json.loads((part / "manifest.json").read_text())
    manifest["complete"] = False
    (part / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="incomplete"):
        QueryPool.load(part)
    resumed = QueryPool.build(lds, part, 230, seed=7, chunk_size=50, progress=False)
    assert torch.equal(resumed.inputs, full.inputs)
    assert torch.equal(full.inputs, QueryPool.sample(lds, 230, seed=7, chunk_size=50).inputs)


def test_build_refuses_a_directory_with_another_pool(tmp_path, lds):
    QueryPool.build(lds, tmp_path / "p", 40, seed=0, chunk_size=20, progress=False)
    with pytest.raises(ValueError, match="holds another pool"):
        QueryPool.build(lds, tmp_path / "p", 40, seed=1, chunk_size=20, progress=False)


def test_pairs_from_forms_all_pairs(tmp_path, lds):
    pool = QueryPool.build(lds, tmp_path / "pf", pairs_from=30, seed=0, chunk_size=8, progress=False)
    assert len(pool) == 30 * 29 // 2
    sides = torch.cat([pool.inputs[:, 0], pool.inputs[:, 1]]).unique(dim=0)
    assert sides.shape[0] == 30
    sub = QueryPool.build(lds, tmp_path / "pf2", 100, seed=0, pairs_from=30, chunk_size=8, progress=False)
    assert len(sub) == 100
    rows = {tuple(r) for r in pool.inputs.reshape(len(pool), -1).tolist()}
    assert all(tuple(r) in rows for r in sub.inputs.reshape(100, -1).tolist())
    with pytest.raises(ValueError, match="exceeds the 435 pairs of 30 trajectories"):
        QueryPool.build(lds, tmp_path / "pf3", 500, seed=0, pairs_from=30, progress=False)


def test_identical_pairs_are_dropped(tmp_path, lds):
    pool = QueryPool.sample(lds, 10, seed=0)
    inputs = pool.inputs.clone()
    inputs[3, 1] = inputs[3, 0]
    features = torch.stack([lds.features(inputs[:, 0]), lds.features(inputs[:, 1])], 1)
    from torchpref.pool import PoolPlan
    from torchpref.pool.assemble import assemble

    plan = PoolPlan(lds.spec(), 10, 0, 10, None)
    cleaned = QueryPool(**assemble(plan, [{"inputs": inputs, "features": features}], "cpu"))
    assert len(cleaned) == 9 and cleaned.manifest["dropped_identical"] == 1
    assert (cleaned.psi.norm(dim=1) > 0).all()


def test_bad_sizes_are_named(lds):
    with pytest.raises(ValueError, match="pool size must be a positive integer, got 0"):
        QueryPool.sample(lds, 0)
    with pytest.raises(ValueError, match="pool seed must be a non-negative integer"):
        QueryPool.sample(lds, 10, seed=-1)


def test_cache_reuses_pools(tmp_path, monkeypatch, lds):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path))
    pool, directory, cached = cached_pool(lds, 60, 0, progress=False)
    assert not cached and directory.name == cache_key(lds.spec(), 60, 0)
    again, _, cached = cached_pool(lds, 60, 0, progress=False)
    assert cached and torch.equal(again.inputs, pool.inputs)


@pytest.mark.slow
@pytest.mark.slow
def test_simulator_pool_is_the_same_for_one_and_two_workers_and_resumes(tmp_path):
    # Two worker processes give the pool one process gives (chunk seeds and assembly do not depend
    # on the workers: this was also checked on LDS, by the same build path, costing two more
    # worker processes), and the workers can import and simulate a MuJoCo task.
    task = envs.make("swimmer")  # mujoco: the envs extra
    one = QueryPool.build(task, tmp_path / "w1", 30, seed=1, chunk_size=10, workers=1, progress=False)
    two = QueryPool.build(task, tmp_path / "w2", 30, seed=1, chunk_size=10, workers=2, progress=False)
    assert torch.equal(one.features, two.features) and torch.equal(one.inputs, two.inputs)
    (tmp_path / "w2" / "chunk_00001.safetensors").unlink()
    resumed = QueryPool.build(task, tmp_path / "w2", 30, seed=1, chunk_size=10, workers=2, progress=False)
    assert torch.equal(resumed.features, one.features)


def test_a_killed_build_resumes_where_it_stopped(tmp_path):
    import signal
    import time

    from torchpref.cli import main

    out = tmp_path / "pool"
    args = ["pool", "--task", "swimmer", "--size", "80", "--seed", "2", "--chunk-size", "10"]
    args += ["--out", str(out)]
    proc = forked(main, args)  # the build that is killed: a fork of this process, no new interpreter
    deadline = time.time() + 60
    while not list(out.glob("chunk_*.safetensors")) and time.time() < deadline:
        time.sleep(0.05)
    proc.kill()
    proc.join()
    assert proc.exitcode == -signal.SIGKILL
    written = len(list(out.glob("chunk_*.safetensors")))
    assert 1 <= written < 8, written
    assert not json.loads((out / "manifest.json").read_text())["complete"]
    assert main(args) == 0  # the resume in this process
    resumed = QueryPool.load(out)
    fresh = QueryPool.sample(envs.make("swimmer"), 80, seed=2, chunk_size=10)
    assert torch.equal(resumed.features, fresh.features)


def test_nan_features_are_refused():
    inputs = torch.zeros(3, 2, 2)
    features = torch.rand(3, 2, 2)
    features[1, 0, 1] = float("nan")
    with pytest.raises(ValueError, match="pool features holds 1 NaN or infinite values"):
        QueryPool(inputs, features, {"task": "lds"})
