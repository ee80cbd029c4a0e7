"""`torchpref reproduce` runs through the library entry point (torchpref.experiment), as `run` does."""

from __future__ import annotations

import argparse
import json

import pytest

from torchpref import experiment
from torchpref.cli import main
from torchpref.cli import run as run_cli
from torchpref.reproduce import ConfigError, execute_run, parse_config, plan_runs, run_flags

from .golden.cases import strip


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


def parser_defaults() -> dict:
    parser = argparse.ArgumentParser(prog="torchpref")
    parser.add_argument("--debug", action="store_true")
    run_cli.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["run"])
    return {k: v for k, v in vars(args).items() if k not in ("command", "func")}


def test_the_library_settings_are_the_run_flags_with_their_defaults_in_order():
    want = parser_defaults()
    assert list(experiment.SETTINGS) == list(want)
    assert want == experiment.SETTINGS


def test_an_unknown_setting_is_one_line():
    with pytest.raises(experiment.ValidationError, match="unknown run setting 'samplez'"):
        experiment.run_settings(samplez=3)


def small_config(**more) -> dict:
    return {
        "seeds": 1, "queries": 6, "batch_size": 3, "samples": 60, "pool_seed": 0,
        "tasks": [{"name": "lds", "dim": 3, "pool_size": 200, "holdout": 40}],
        "methods": [{"method": "greedy"}, {"method": "nonbatch", "queries": 2}],
        **more,
    }  # fmt: skip


def comparable(result: dict) -> str:
    """The run JSON as text (NaN equals NaN there) without wall times, commit, paths and quiet."""
    config = {k: v for k, v in result["config"].items() if k not in ("git", "pool_dir", "out", "quiet")}
    return json.dumps(strip({"config": config, "w_true": result["w_true"], "batches": result["batches"]}))


@pytest.mark.parametrize("index", [0, 1])
def test_a_reproduce_run_is_its_command_run_alone(index, tmp_path):
    exp = parse_config(small_config(settings={"prior": "ball", "beta": 1.0}), "small")
    run = plan_runs(exp)[index]
    assert run.args[-4:] == ("--prior", "ball", "--beta", "1.0")
    ran = execute_run(run)
    assert ran["reproduce"]["command"] == run.command
    out = tmp_path / "alone.json"
    assert main(["run", *run.args, "--out", str(out), "--quiet", "--threads", "1"]) == 0
    alone = json.loads(out.read_text())
    assert alone["config"]["pool_source"] == "cached"  # the pool the reproduce run built
    ran["config"]["pool_source"] = "cached"
    assert comparable(ran) == comparable(alone)
    assert ran["config"]["prior"] == "ball" and ran["config"]["beta"] == 1.0


def test_a_failed_run_names_its_command_and_the_reason():
    exp = parse_config(small_config(settings={"w_true": [1.0, 0.0]}), "small")
    run = plan_runs(exp)[0]
    with pytest.raises(RuntimeError) as err:
        execute_run(run)
    assert str(err.value) == f"{run.command} failed: w_true has 2 entries but the pool has 3 features"


@pytest.mark.parametrize(
    "settings,message",
    [
        ({"priorz": "ball"}, "settings: unknown run setting 'priorz'; known: task, task_dim"),
        ({"out": "x"}, "settings: unknown run setting 'out'"),
        ({"prior": {"a": 1}}, "settings: 'prior' must be a value, not a table"),
    ],
)
def test_a_bad_settings_table_is_one_line(settings, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(small_config(settings=settings), "small")


def test_run_flags_spell_settings_as_the_command_line():
    flags = run_flags([("pool_size", 300), ("allow_repeats", True), ("weak", False), ("w_true", [1.0, -0.5])])
    assert flags == ["--pool-size", "300", "--allow-repeats", "--w-true", "1.0,-0.5"]  # False: the default


def test_the_module_example_runs():
    import doctest

    result = doctest.testmod(experiment, optionflags=doctest.ELLIPSIS, verbose=False)
    assert result.failed == 0 and result.attempted >= 2


def test_reproduce_builds_no_parser_and_captures_no_output():
    """A run is a library call: no argparse, no redirected stdout or stderr, in the reproduce package."""
    import ast
    from pathlib import Path

    import torchpref.reproduce

    folder = Path(torchpref.reproduce.__file__).parent
    for path in sorted(folder.glob("*.py")):
        nodes = list(ast.walk(ast.parse(path.read_text())))
        imported = {alias.name for node in nodes if isinstance(node, ast.Import) for alias in node.names}
        imported |= {node.module for node in nodes if isinstance(node, ast.ImportFrom) and node.module}
        names = {node.attr for node in nodes if isinstance(node, ast.Attribute)}
        names |= {node.id for node in nodes if isinstance(node, ast.Name)}
        assert "argparse" not in imported, path.name
        assert not {"redirect_stdout", "redirect_stderr"} & names, path.name


@pytest.mark.parametrize(
    ("address", "env", "in_flight"),
    [(None, None, 2), ("10.0.0.5:6379", None, 5), (None, "10.0.0.5:6379", 5), ("local", None, 2)],
)
def test_a_ray_sweep_puts_every_run_in_flight_only_on_a_cluster(
    address, env, in_flight, tmp_path, monkeypatch
):
    """On a cluster (``--address`` or ``RAY_ADDRESS``) its CPUs set the pace; a local Ray has ``workers``."""
    from torchpref import workers
    from torchpref.reproduce import sweep

    if env is None:
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
    else:
        monkeypatch.setenv("RAY_ADDRESS", env)
    seen = {}

    def fake_run_ray(fn, calls, in_flight, finish, *, address=None, shutdown=False):
        seen["in_flight"] = in_flight

    monkeypatch.setattr(workers, "run_ray", fake_run_ray)
    runs = plan_runs(parse_config(small_config(seeds=5, methods=[{"method": "greedy"}]), "small"))
    assert len(runs) == 5
    sweep(runs, tmp_path / "out", workers=2, backend="ray", address=address, progress=False)
    assert seen == {"in_flight": in_flight}
