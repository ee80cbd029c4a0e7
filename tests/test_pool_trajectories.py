"""Pools that store their raw trajectories (``trajectories=True``, ``torchpref pool --trajectories``)."""

import json
import struct

import pytest
import torch

from torchpref import envs
from torchpref.cli import main
from torchpref.envs.base import Task
from torchpref.errors import PoolError, UnsupportedError
from torchpref.features import TaskFeatures, TrajectorySource
from torchpref.pool import PoolPlan, QueryPool, simulate_chunk, verify_pool
from torchpref.pool.assemble import assemble


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


def sides_inputs(pool):
    """``[N, z]`` inputs of the rows of ``pool.raw_trajectories``."""
    if pool.pairs is not None:
        return pool.trajectories.inputs
    return pool.inputs.reshape(2 * len(pool), -1)


def all_states(raw):
    return raw.take(torch.arange(len(raw)))


def assert_matches_rollout(task, pool):
    states, actions, lengths = all_states(pool.raw_trajectories)
    fresh = task.rollout(sides_inputs(pool))
    assert torch.equal(states, fresh.states.float()) and torch.equal(lengths, fresh.lengths)
    assert (actions is None) == (fresh.actions is None)


def chunk_tensors(directory, i):
    """``{name: (dtype, shape, start, end)}`` of a chunk file (absolute byte spans)."""
    data = (directory / f"chunk_{i:05d}.safetensors").read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    header.pop("__metadata__")
    return {
        k: (e["dtype"], e["shape"], 8 + n + e["data_offsets"][0], 8 + n + e["data_offsets"][1])
        for k, e in header.items()
    }


@pytest.mark.parametrize("name", ["lds", "driver"])
@pytest.mark.parametrize("pairs_from", [None, 12])
def test_stored_states_equal_a_fresh_rollout(tmp_path, name, pairs_from):
    task = envs.make(name)
    pool = QueryPool.build(
        task, tmp_path / "p", 20, pairs_from=pairs_from, chunk_size=7, trajectories=True, progress=False
    )
    assert pool.manifest["trajectories"] is True
    assert_matches_rollout(task, pool)
    assert_matches_rollout(task, QueryPool.sample(task, 20, seed=3, chunk_size=7, trajectories=True))


def test_a_pairs_from_pool_stores_its_n_trajectories_not_its_k_pairs(tmp_path):
    pool = QueryPool.build(
        envs.make("driver"), tmp_path / "p", pairs_from=10, chunk_size=4, trajectories=True
    )
    assert len(pool) == 45 and len(pool.raw_trajectories) == 10
    chunk = chunk_tensors(tmp_path / "p", 0)
    assert chunk["states_varying"][1] == [4, 1, 50, 4] and chunk["lengths"][1] == [4, 1]


def test_driver_stores_the_other_car_once_and_take_rebuilds_full_states():
    task = envs.make("driver")
    pool = QueryPool.sample(task, 30, chunk_size=8, trajectories=True)
    raw = pool.raw_trajectories
    assert raw.state_dim == 8 and raw.varying.shape == (60, 50, 4) and raw.constant.shape == (50, 4)
    states, _, _ = raw.take(torch.tensor([5, 0]))
    torch.testing.assert_close(states, task.rollout(pool.inputs.reshape(60, -1)[[5, 0]]).states.float())


def test_columns_constant_within_but_not_across_chunks_are_folded_into_varying(tmp_path):
    task = envs.make("driver")  # a chunk of one trajectory finds every column constant
    pool = QueryPool.build(
        task, tmp_path / "p", pairs_from=5, chunk_size=1, trajectories=True, progress=False
    )
    assert pool.raw_trajectories.varying.shape == (5, 50, 4)  # only the other car stays shared
    assert_matches_rollout(task, pool)


def test_save_and_load_round_trip_exactly(tmp_path):
    task = envs.make("driver")
    built = QueryPool.build(task, tmp_path / "b", 25, chunk_size=10, trajectories=True, progress=False)
    for pool in (built, QueryPool.load(tmp_path / "b")):
        pool.save(tmp_path / "s")
        back = QueryPool.load(tmp_path / "s")
        for key in ("varying", "constant", "columns", "lengths"):
            assert torch.equal(getattr(back.raw_trajectories, key), getattr(built.raw_trajectories, key))
    pairs = QueryPool.build(task, tmp_path / "pf", pairs_from=8, chunk_size=3, trajectories=True)
    pairs.save(tmp_path / "pfs")  # saved as independent pairs: each pair's two rows
    back = QueryPool.load(tmp_path / "pfs")
    assert len(back.raw_trajectories) == 2 * len(pairs) == 56
    assert torch.equal(
        all_states(back.raw_trajectories)[0], pairs.raw_trajectories.take(pairs.pairs.flatten())[0]
    )
    assert verify_pool(tmp_path / "pfs")["trajectories"]


def test_a_pool_without_trajectories_loads_with_none(tmp_path):
    pool = QueryPool.build(envs.make("lds"), tmp_path / "p", 20, progress=False)
    assert pool.raw_trajectories is None and QueryPool.load(tmp_path / "p").raw_trajectories is None
    assert verify_pool(tmp_path / "p")["trajectory_bytes"] == 0


def test_a_flipped_byte_in_a_trajectory_tensor_is_refused(tmp_path):
    QueryPool.build(envs.make("driver"), tmp_path / "p", 20, chunk_size=10, trajectories=True, progress=False)
    path = tmp_path / "p" / "chunk_00001.safetensors"
    for key in ("states_varying", "states_constant", "lengths"):
        start = chunk_tensors(tmp_path / "p", 1)[key][2]
        data = bytearray(path.read_bytes())
        data[start + 1] ^= 0x10
        path.write_bytes(bytes(data))
        with pytest.raises(PoolError, match="chunk_00001.safetensors does not match its sha256") as err:
            QueryPool.load(tmp_path / "p")
        assert "\n" not in str(err.value)
        data[start + 1] ^= 0x10
        path.write_bytes(bytes(data))
    QueryPool.load(tmp_path / "p")


def test_dropped_identical_pairs_drop_their_two_rows():
    task = envs.make("lds", dim=2)
    chunk = simulate_chunk(task, 0, 0, 5, 2, trajectories=True)
    chunk["features"][2, 1] = chunk["features"][2, 0]  # pair 2 is dropped
    expected = chunk["states_varying"].flatten(0, 1)[[0, 1, 2, 3, 6, 7, 8, 9]]
    pool = QueryPool(**assemble(PoolPlan(task.spec(), 5, 0, 5, None, True), [chunk], "cpu"))
    assert len(pool) == 4 and torch.equal(pool.raw_trajectories.varying, expected)


def test_a_resumed_build_rebuilds_chunks_without_trajectories(tmp_path, caplog):
    task = envs.make("lds", dim=3)
    QueryPool.build(task, tmp_path / "p", 30, chunk_size=10, progress=False)
    pool = QueryPool.build(task, tmp_path / "p", 30, chunk_size=10, trajectories=True, progress=False)
    assert "holds no trajectories" in caplog.text
    assert_matches_rollout(task, pool)
    assert all("states_varying" in chunk_tensors(tmp_path / "p", i) for i in range(3))
    again = QueryPool.build(task, tmp_path / "p", 30, chunk_size=10, progress=False)  # reused as it is
    assert again.raw_trajectories is not None


def test_a_pool_with_trajectories_refuses_a_chunk_without_them(tmp_path):
    task = envs.make("lds", dim=3)
    QueryPool.build(task, tmp_path / "plain", 30, chunk_size=10, progress=False)
    QueryPool.build(task, tmp_path / "p", 30, chunk_size=10, trajectories=True, progress=False)
    name = "chunk_00001.safetensors"
    (tmp_path / "p" / name).write_bytes((tmp_path / "plain" / name).read_bytes())
    with pytest.raises(PoolError, match=f"{name} holds no trajectories"):
        QueryPool.load(tmp_path / "p")


def test_stored_trajectories_give_the_pools_features(tmp_path):
    task = envs.make("driver")
    pool = QueryPool.build(task, tmp_path / "p", 40, chunk_size=15, trajectories=True, progress=False)
    source = TrajectorySource.from_pool(pool, store="stored")
    assert source.stored and len(source) == 80
    phi = torch.cat([TaskFeatures(task)(*batch) for _, batch in source.chunks(chunk=32)])
    torch.testing.assert_close(phi[source.pairs], pool.features, rtol=1e-4, atol=1e-5)
    with pytest.raises(UnsupportedError, match="stores no raw trajectories"):
        TrajectorySource.from_pool(QueryPool.sample(task, 5), store="stored")


class Flat(Task):
    """A task whose features are its inputs, recording no states."""

    name = "flat"
    feature_names = ("a", "b")

    def __init__(self):
        super().__init__([], [], [-1.0, -1.0], [1.0, 1.0])

    def _features(self, inputs):
        return inputs


def test_a_task_without_rollout_is_refused_in_one_line(tmp_path):
    for build in (
        lambda: QueryPool.sample(Flat(), 10, trajectories=True),
        lambda: QueryPool.build(Flat(), tmp_path / "p", 10, trajectories=True, progress=False),
    ):
        with pytest.raises(
            UnsupportedError, match=r"^task 'flat' records no states .*cannot store trajectories$"
        ):
            build()
    assert len(QueryPool.sample(Flat(), 10)) == 10  # without trajectories it is a fine pool


def test_the_cli_builds_and_verifies_a_pool_with_trajectories(tmp_path, capsys):
    out = tmp_path / "pool"
    assert main(["pool", "--task", "lds", "--size", "20", "--out", str(out), "--trajectories"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["trajectories"] is True and summary["trajectory_bytes"] > 0
    assert QueryPool.load(out).raw_trajectories is not None
    assert main(["pool", "--verify", str(out)]) == 0
    assert "trajectories stored (" in capsys.readouterr().out
    assert main(["pool", "--verify", str(out), "--trajectories"]) == 2
    err = capsys.readouterr().err
    assert "--trajectories applies to building a pool from a task, not to --verify" in err
    assert err.strip().count("\n") == 0


def test_the_cache_adds_trajectories_to_an_entry_without_them():
    from torchpref.pool import cached_pool

    task = envs.make("lds", dim=2)
    assert cached_pool(task, 30, 0, progress=False)[0].raw_trajectories is None
    pool, _, reused = cached_pool(task, 30, 0, progress=False, trajectories=True)
    assert not reused and pool.raw_trajectories is not None
    assert cached_pool(task, 30, 0, progress=False)[2]  # and serves runs without them


def assert_worker_built_chunks_carry_the_trajectories(tmp_path, backend):
    task = envs.make("driver")
    local = QueryPool.build(task, tmp_path / "one", 40, chunk_size=10, trajectories=True, progress=False)
    pool = QueryPool.build(
        task, tmp_path / "w", 40, chunk_size=10, workers=2, backend=backend, trajectories=True, progress=False
    )
    assert torch.equal(pool.raw_trajectories.varying, local.raw_trajectories.varying)
    assert torch.equal(pool.raw_trajectories.constant, local.raw_trajectories.constant)
    # the rest of each chunk too (tests/test_pool_golden.py rebuilds its Driver pool in-process)
    assert torch.equal(pool.raw_trajectories.lengths, local.raw_trajectories.lengths)
    assert torch.equal(pool.features, local.features) and torch.equal(pool.inputs, local.inputs)


@pytest.mark.slow
def test_worker_built_chunks_carry_the_trajectories(tmp_path):
    # the Ray backend's case is in test_pool_ray.py, on the Ray that file starts once
    assert_worker_built_chunks_carry_the_trajectories(tmp_path, "process")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_to_cuda_moves_the_trajectories():
    pool = QueryPool.sample(envs.make("driver"), 10, trajectories=True).to("cuda")
    assert pool.raw_trajectories.varying.is_cuda and pool.raw_trajectories.take(torch.arange(3))[0].is_cuda


def test_the_memory_check_counts_the_trajectories(tmp_path, monkeypatch):
    import torchpref.pool.plan
    from torchpref.pool import trajectory_bytes
    from torchpref.resources import estimate_pool_bytes

    task = envs.make("driver")
    assert trajectory_bytes(task) == 50 * 8 * 4 + 8
    need = estimate_pool_bytes(task.input_dim, task.feature_dim, 10_000, None)
    monkeypatch.setattr(torchpref.pool.plan, "available_memory_bytes", lambda: need + 10**6)
    QueryPool.sample(task, 10_000, chunk_size=10_000)  # fits without trajectories
    with pytest.raises(
        PoolError, match=r"^a pool of 10000 pairs with trajectories needs about .*; lower size$"
    ):
        QueryPool.build(task, tmp_path / "p", 10_000, trajectories=True, progress=False)


BLACK_BOX = [
    ("lunar_lander", {}),
    ("mountain_car", {"backend": "gymnasium"}),
    ("swimmer", {}),
    ("tosser", {}),
]


@pytest.mark.parametrize(("name", "options"), [*BLACK_BOX, ("driver", {})])
def test_features_and_rollout_equal_the_two_separate_calls(name, options):
    task = envs.make(name, **options)
    x = task.sample_inputs(3, generator=torch.Generator().manual_seed(0), dtype=torch.float32)
    features, rollout = task.features_and_rollout(x)
    fresh = task.rollout(x)
    assert torch.equal(features, task.features(x)) and features.dtype == torch.float32
    assert torch.equal(rollout.states, fresh.states) and torch.equal(rollout.lengths, fresh.lengths)
    assert (rollout.actions is None) == (fresh.actions is None)


@pytest.mark.parametrize(("name", "options"), BLACK_BOX)
def test_a_chunk_with_trajectories_simulates_once_with_the_same_features(name, options, monkeypatch):
    task = envs.make(name, **options)
    method = "_simulate" if hasattr(task, "_simulate") else "_rollout_float64"
    inner, calls = getattr(task, method), []
    monkeypatch.setattr(task, method, lambda *a, **k: calls.append(1) or inner(*a, **k))
    plain = simulate_chunk(task, 0, 0, 2)
    calls.clear()
    stored = simulate_chunk(task, 0, 0, 2, trajectories=True)
    assert len(calls) == 1  # one simulation gives the features and the stored states
    assert torch.equal(stored["features"], plain["features"])
    assert stored["states_varying"].shape[:2] == (2, 2)
