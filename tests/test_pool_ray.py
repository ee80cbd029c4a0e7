"""The Ray backend builds the same pool as local processes (a local Ray on loopback).

The file's tests share one local Ray: the first build starts it, the module's end shuts it down.
"""

import pytest
import torch

from torchpref import envs
from torchpref.pool import QueryPool

from .test_pool_trajectories import assert_worker_built_chunks_carry_the_trajectories


@pytest.fixture(scope="module")
def local_ray():
    """The ray module (imported here, not at collection); Ray is shut down at the module's end."""
    import ray  # the ray extra: a missing package fails, never skips

    assert not ray.is_initialized()
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_ray_backend_gives_the_same_pool(tmp_path, local_ray):
    task = envs.make("lds", dim=3)
    local = QueryPool.build(task, tmp_path / "local", 90, seed=4, chunk_size=30, progress=False)
    remote = QueryPool.build(
        task, tmp_path / "ray", 90, seed=4, chunk_size=30, workers=2, backend="ray", progress=False
    )
    assert local_ray.is_initialized()  # the build started the Ray it ran on
    assert torch.equal(local.inputs, remote.inputs) and torch.equal(local.features, remote.features)


@pytest.mark.slow
def test_ray_built_chunks_carry_the_trajectories(tmp_path, local_ray):
    assert_worker_built_chunks_carry_the_trajectories(tmp_path, "ray")


def test_unknown_backend_is_named(tmp_path):
    with pytest.raises(ValueError, match="unknown pool backend 'dask'; known: process, ray"):
        QueryPool.build(envs.make("lds", dim=2), tmp_path / "p", 10, backend="dask", progress=False)
