"""Pools built today hold what the pools of ``tests/golden/pools/`` held, and those still load.

The fixtures were built by the single-module pool code before it became a package: an LDS
``pairs_from`` pool, a Driver pool built by 2 worker processes, a Driver ``pairs_from`` pool with
recorded trajectories, a saved ``from_features`` pool and a ``torchpref run`` cache entry. Each is
rebuilt here with the same call and compared file by file: manifests equal but for the build time
and the package versions, chunk and pair files equal in every tensor byte and header field
(safetensors writes its header fields in a random order, so headers are compared as JSON).
The Driver pool is rebuilt in this process (``workers=1``): the chunks of worker processes are
written by the same code, and that they hold the tensors this process simulates (features,
inputs, trajectories) is checked on Driver by ``tests/test_pool_trajectories.py`` and on
Swimmer by ``tests/test_pool.py``.
"""

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from torchpref import envs
from torchpref.pool import QueryPool, cached_pool, verify_pool

GOLDEN = Path(__file__).resolve().parent / "golden" / "pools"
CACHE_ENTRY = "lds-K200-seed1-bf48687d65ea"


def _feature_pool() -> QueryPool:
    g = np.random.default_rng(0)
    a, b = g.normal(size=(30, 3)), g.normal(size=(30, 3))
    b[4] = a[4]  # an identical pair, dropped
    return QueryPool.from_features(a, b, ids=[f"q{i}" for i in range(30)], meta={"source": "golden"})


BUILDS = {
    "lds_pf": lambda d: QueryPool.build(
        envs.make("lds"), d, 300, seed=2, pairs_from=40, chunk_size=16, progress=False
    ),
    "driver": lambda d: QueryPool.build(  # the golden one was built by 2 workers
        envs.make("driver"), d, 60, seed=1, chunk_size=20, workers=1, progress=False
    ),
    "driver_pf_traj": lambda d: QueryPool.build(
        envs.make("driver"), d, 20, seed=5, pairs_from=10, chunk_size=4, trajectories=True, progress=False
    ),
    "ff_ab": lambda d: _feature_pool().save(d),
}


def _contents(directory: Path) -> dict[str, object]:
    """Each file of a pool as comparable data (see the module docstring)."""
    out: dict[str, object] = {}
    for path in sorted(directory.iterdir()):
        data = path.read_bytes()
        if path.name == "manifest.json":
            manifest = json.loads(data)
            manifest.pop("build_seconds", None)
            manifest.pop("versions", None)
            out[path.name] = manifest
        elif path.suffix == ".safetensors":
            (n,) = struct.unpack("<Q", data[:8])
            out[path.name] = (json.loads(data[8 : 8 + n]), data[8 + n :])
        elif path.name != ".lock":
            out[path.name] = data
    return out


def _same_tensors(a: QueryPool, b: QueryPool) -> bool:
    pairs = [(a.features, b.features), (a.inputs, b.inputs), (a.pairs, b.pairs)]
    if a.raw_trajectories is not None or b.raw_trajectories is not None:
        ra, rb = a.raw_trajectories, b.raw_trajectories
        pairs += [(ra.varying, rb.varying), (ra.constant, rb.constant), (ra.lengths, rb.lengths)]
    return all(
        (x is None and y is None) or (x is not None and y is not None and torch.equal(x, y)) for x, y in pairs
    )


@pytest.mark.parametrize("name", sorted(BUILDS))
def test_a_pool_built_today_has_the_files_of_the_golden_pool(name, tmp_path):
    BUILDS[name](tmp_path / name)
    assert _contents(tmp_path / name) == _contents(GOLDEN / name)


@pytest.mark.parametrize("name", [*sorted(BUILDS), CACHE_ENTRY])
def test_a_golden_pool_loads_and_verifies(name, tmp_path):
    copy = shutil.copytree(GOLDEN / name, tmp_path / name)
    report = verify_pool(copy)
    assert report["hashed"] and report["chunks"] == len(list(copy.glob("chunk_*.safetensors")))
    pool = QueryPool.load(copy)
    assert len(pool) > 0 and pool.manifest["seed"] == json.loads((copy / "manifest.json").read_text())["seed"]
    assert _contents(copy) == _contents(GOLDEN / name)  # loading wrote nothing


def test_the_cache_entry_of_a_run_is_the_golden_one(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path))
    pool, directory, was_cached = cached_pool(envs.make("lds"), 200, 1, progress=False)
    assert directory.name == CACHE_ENTRY and not was_cached
    assert _contents(directory) == _contents(GOLDEN / CACHE_ENTRY)
    assert _same_tensors(pool, QueryPool.load(GOLDEN / CACHE_ENTRY))
