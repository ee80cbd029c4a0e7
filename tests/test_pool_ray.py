"""The Ray backend builds the same pool as local processes (a local Ray on loopback)."""

import pytest
import torch

from torchpref import envs
from torchpref.pool import QueryPool

ray = pytest.importorskip("ray")


@pytest.mark.slow
def test_ray_backend_gives_the_same_pool(tmp_path):
    task = envs.make("lds", dim=3)
    local = QueryPool.build(task, tmp_path / "local", 90, seed=4, chunk_size=30, progress=False)
    try:
        remote = QueryPool.build(
            task, tmp_path / "ray", 90, seed=4, chunk_size=30, workers=2, backend="ray", progress=False
        )
    finally:
        ray.shutdown()
    assert torch.equal(local.inputs, remote.inputs) and torch.equal(local.features, remote.features)


def test_unknown_backend_is_named(tmp_path):
    with pytest.raises(ValueError, match="unknown pool backend 'dask'; known: process, ray"):
        QueryPool.build(envs.make("lds", dim=2), tmp_path / "p", 10, backend="dask", progress=False)
