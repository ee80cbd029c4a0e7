"""Long pool builds: the estimate counts writing and hashing; above 10 minutes run refuses unless --yes."""

from pathlib import Path

import pytest

from torchpref.cli import main, preflight, run_pool
from torchpref.experiment import NONBATCH_STARTS

SMALL = ["--pool-size", "800", "--queries", "10", "--samples", "100", "--holdout", "0", "--quiet"]


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    preflight.store_seconds_per_byte.cache_clear()  # timed once per process: not under a fake estimate
    yield tmp_path / "cache"
    preflight.store_seconds_per_byte.cache_clear()


def _fake_estimate(monkeypatch, seconds):
    import torchpref.pool

    monkeypatch.setattr(torchpref.pool, "estimate_build_seconds", lambda *a, **k: seconds)


def test_an_hours_long_build_is_refused_with_the_faster_routes(monkeypatch, capsys, cache):
    _fake_estimate(monkeypatch, 2.5 * 3600)
    assert main(["run", *SMALL]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: building the pool (800 pairs of task 'lds')")
    assert "would take about 2.5 h; pass --yes to build it anyway" in err[0]
    assert "torchpref pool --task lds --task-dim 4 --size 800 --out DIR" in err[0]
    assert "--pairs-from" in err[0]
    assert not any(p.name == "manifest.json" for p in Path(cache).rglob("*")), "nothing was built"


def test_yes_builds_it_after_the_note(monkeypatch, capsys):
    _fake_estimate(monkeypatch, 2.5 * 3600)
    assert main(["run", *SMALL, "--yes"]) == 0
    err = capsys.readouterr().err
    assert "note: building the pool (800 pairs of task 'lds') will take about 2.5 h, once" in err


def test_a_build_under_the_limit_only_gets_the_note(monkeypatch, capsys):
    _fake_estimate(monkeypatch, 5 * 60)
    assert main(["run", *SMALL]) == 0
    assert "will take about 5 min" in capsys.readouterr().err


def test_the_estimate_adds_writing_and_hashing_to_the_simulation(monkeypatch):
    from torchpref import envs
    from torchpref.resources import estimate_pool_bytes

    per_byte = preflight.store_seconds_per_byte()
    assert per_byte > 0  # timed on a real build of a small pool
    task = envs.make("lds", dim=4)
    _fake_estimate(monkeypatch, 0.0)  # no simulation: what is left is storing the pool
    stored = estimate_pool_bytes(task.input_dim, task.feature_dim, 10**8, None)
    assert preflight.build_seconds(task, 10**8) == pytest.approx(stored * per_byte)


def test_nonbatch_on_a_simulator_builds_a_small_pool_of_starts(monkeypatch):
    import torchpref.pool

    asked = []

    def fake_cached_pool(task, size, seed, **kw):
        asked.append((task.name, size, kw.get("pairs_from")))
        raise KeyboardInterrupt  # stop before any simulation

    monkeypatch.setattr(torchpref.pool, "cached_pool", fake_cached_pool)
    monkeypatch.setattr(run_pool, "warn_slow_build", lambda *a, **k: None)
    assert main(["run", "--task", "lunar_lander", "--method", "nonbatch", "--queries", "2", "--quiet"]) == 130
    assert asked == [("lunar_lander", NONBATCH_STARTS, None)]
    assert main(["run", "--task", "lunar_lander", "--method", "nonbatch", "--pool-size", "5000"]) == 130
    assert asked[-1][1] == 5000  # a size given is kept
