"""`torchpref run` and `torchpref pool` refuse what cannot work before any work, in one line,
and a run whose --out fails at the end still saves its records."""

import json
import os
import subprocess
from pathlib import Path

import pytest

from torchpref.cli import main, preflight
from torchpref.resources import cpu_count

from .conftest import installed_command

SMALL = ["--pool-size", "800", "--queries", "20", "--samples", "200", "--holdout", "100", "--quiet"]
GB = 10**9


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture
def machine_22gb(monkeypatch):
    # The messages quote the machine's memory; fix it so the numbers are the same everywhere.
    monkeypatch.setattr(preflight, "available_memory_bytes", lambda: 22 * GB)


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.fixture
def no_simulation(monkeypatch):
    """Fails the test if any trajectory is simulated: "refused before any work", without a clock."""
    import torchpref.pool.simulate

    def refuse(*args, **kwargs):
        raise AssertionError("a pool chunk was simulated before the refusal")

    monkeypatch.setattr(torchpref.pool.simulate, "simulate_chunk", refuse)


def no_pool_was_built(cache) -> bool:
    return not (cache / "pools").exists() or not any((cache / "pools").iterdir())


# ---- output places ---------------------------------------------------------------------------
@pytest.mark.parametrize("flag", ["--out", "--logdir"])
def test_an_unwritable_output_is_refused_before_any_work(flag, tmp_path, cache, capsys):
    # Tests run as root, where chmod does not stop writes: a path under a regular file does.
    blocker = tmp_path / "somefile"
    blocker.write_text("not a folder")
    assert main(["run", *SMALL, flag, str(blocker / "run.json")]) == 2
    err = one_line_error(capsys)
    assert f"{flag} {blocker / 'run.json'} cannot be written" in err and "is a file, not a folder" in err
    assert no_pool_was_built(cache)


def test_out_that_is_a_folder_is_refused(tmp_path, capsys):
    assert main(["run", *SMALL, "--out", str(tmp_path)]) == 2
    assert "is a folder; give a file name" in one_line_error(capsys)


def test_out_parent_folders_are_created(tmp_path):
    out = tmp_path / "a" / "b" / "run.json"
    assert main(["run", *SMALL, "--out", str(out)]) == 0
    assert json.loads(out.read_text())["batches"]


def test_a_late_write_failure_saves_the_run_in_a_fallback_file(tmp_path, cache, monkeypatch, capsys):
    from torchpref.cli import run_output

    real, calls = run_output.write_text, []

    def fail_once(path, text):
        calls.append(path)
        if len(calls) == 1:
            raise OSError(28, "No space left on device")
        real(path, text)

    monkeypatch.setattr(run_output, "write_text", fail_once)
    out = tmp_path / "run.json"
    assert main(["run", *SMALL, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"error: could not write --out {out} (No space left on device); the run is saved in" in err
    saved = err.split("the run is saved in ")[1].splitlines()[0]
    assert saved.startswith(str(cache / "runs" / "torchpref-run-")) and saved.endswith(f"-{os.getpid()}.json")
    result = json.loads(Path(saved).read_text())
    assert [b["queries"] for b in result["batches"]] == [10, 20] and not out.exists()


# ---- the pool must serve the queries ----------------------------------------------------------
def test_more_queries_than_the_pool_holds_are_refused_at_once(cache, no_simulation, capsys):
    assert main(["run", *SMALL, "--queries", "1000"]) == 2
    assert (
        "--queries 1000 is more than the 800 queries the pool holds (--pool-size 800); lower --queries, "
        "build a bigger pool, or pass --allow-repeats" in one_line_error(capsys)
    )
    assert no_pool_was_built(cache)


def test_repeats_let_a_run_ask_more_queries_than_the_pool_holds():
    args = ["run", "--pool-size", "20", "--queries", "30", "--samples", "100", "--holdout", "0", "--quiet"]
    assert main([*args, "--allow-repeats"]) == 0


def test_a_saved_pool_too_small_for_the_queries_is_refused(tmp_path, capsys):
    pool_dir = tmp_path / "pool"
    assert main(["pool", "--task", "lds", "--size", "30", "--out", str(pool_dir)]) == 0
    capsys.readouterr()
    assert main(["run", "--pool", str(pool_dir), "--queries", "40", "--quiet", "--holdout", "0"]) == 2
    assert "--queries 40 is more than the 30 queries the pool holds" in one_line_error(capsys)


# ---- sizes this machine cannot hold -----------------------------------------------------------
@pytest.mark.parametrize(
    "args,message",
    [
        (["--pool-size", "1000000000000"], "--pool-size 1000000000000 needs at least 25 TB of memory"),
        (["--samples", "10000000000"], "--samples 10000000000 needs at least"),
        (["--holdout", "100000000000"], "--holdout 100000000000 needs at least"),
        (["--task-dim", "100000000"], "--task-dim 100000000 needs at least"),
    ],
)
def test_sizes_beyond_the_machine_are_refused_before_any_work(
    args, message, machine_22gb, cache, no_simulation, capsys
):
    assert main(["run", "--quiet", *args]) == 2
    err = one_line_error(capsys)
    assert message in err and "this machine has 22 GB available; lower " + args[0] in err
    assert no_pool_was_built(cache)


def test_task_dim_is_named_when_only_the_dimension_makes_it_too_big(machine_22gb, capsys):
    # 50000 pairs fit at 4 features, not at 100000: the message blames --task-dim, with the task's
    # features alone (a lower bound, made before torch loads).
    assert main(["run", "--quiet", "--task-dim", "100000"]) == 2
    err = one_line_error(capsys)
    assert err.startswith("error: --task-dim 100000 needs at least") and err.endswith("lower --task-dim\n")
    assert "--pool-size 50000:" in err


def test_the_task_sizes_decide_once_the_task_is_known(machine_22gb, capsys):
    # The lower bound (features only) fits; the LDS's inputs are as wide as its features, and with
    # them 50000 pairs of 20000 features do not: the message gives the estimate "about".
    assert main(["run", "--quiet", "--task-dim", "20000"]) == 2
    err = one_line_error(capsys)
    assert err.startswith("error: --task-dim 20000 needs about") and err.endswith("lower --task-dim\n")


@pytest.mark.parametrize(
    "args,message",
    [
        (["--size", "1000000000000"], "--size 1000000000000 needs at least 25 TB"),
        (["--pairs-from", "100000000"], "--pairs-from 100000000 needs at least"),
        (["--pairs-from", "10000000", "--size", "100"], "--pairs-from 10000000 needs at least 1.2 PB"),
    ],
)
def test_pool_sizes_beyond_the_machine_are_refused(args, message, machine_22gb, tmp_path, capsys):
    assert main(["pool", "--task", "lds", "--out", str(tmp_path / "p"), *args]) == 2
    assert message in one_line_error(capsys)
    assert not (tmp_path / "p" / "manifest.json").exists()


def test_a_huge_pool_is_refused_by_the_installed_command_before_any_work(tmp_path):
    # The options come from the registries (so torch loads), but nothing is built or cached.
    env = dict(os.environ, TORCHPREF_CACHE=str(tmp_path / "cache"))
    proc = subprocess.run(
        [installed_command(), "run", "--pool-size", "1000000000000"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert proc.returncode == 2 and not (tmp_path / "cache").exists()
    assert (
        proc.stderr.startswith("error: --pool-size 1000000000000 needs at least")
        and proc.stderr.count("\n") == 1
    )


# ---- values -----------------------------------------------------------------------------------
CPUS = cpu_count()


@pytest.mark.parametrize(
    "args,message",
    [
        (["--threads", str(CPUS + 1)], f"--threads {CPUS + 1} is more than the {CPUS} CPUs of this machine"),
        (["--threads", "99999999999999999999"], "--threads 99999999999999999999 is more than the"),
        (["--threads", "0"], "--threads must be positive, got 0"),
        (["--device", "banana"], "--device 'banana' is not a device torch knows"),
        (["--device", "meta"], "--device meta is not supported by torchpref"),
        (["--task", ""], "unknown task ''; known: arm, driver, lds"),
        (["--seed", "-1"], "--seed must be 0 or positive, got -1"),
        (["--pool-seed", "-1"], "--pool-seed must be 0 or positive, got -1"),
        (["--seed", str(2**64)], f"--seed {2**64} is too large"),
        (["--w-true=1e39,0.5,0.2,0.1"], "--w-true holds 1e+39, which overflows float32"),
        (["--w-true=nan,0.5,0.2,0.1"], "--w-true holds nan, which is not a finite number"),
        (["--beta", "inf"], "--beta must be a positive finite number, got inf"),
        (["--user-beta", "0"], "--user-beta must be a positive finite number, got 0.0"),
        (["--task-dim", "0"], "--task-dim must be positive, got 0"),
    ],
)
def test_bad_values_name_their_option(args, message, cache, capsys):
    assert main(["run", *SMALL, *args]) == 2
    assert message in one_line_error(capsys)
    assert no_pool_was_built(cache)


def test_devices_this_machine_lacks_are_named(capsys):
    import torch

    if torch.cuda.device_count() < 8:
        assert main(["run", *SMALL, "--device", "cuda:7"]) == 2
        assert "--device cuda:7" in one_line_error(capsys)
    if not torch.backends.mps.is_available():
        assert main(["run", *SMALL, "--device", "mps"]) == 2
        assert "--device mps asked for, but MPS is not available here" in one_line_error(capsys)


@pytest.mark.parametrize(
    "args,message",
    [
        (["--chunk-size", "0"], "--chunk-size must be positive, got 0"),
        (["--size", "0"], "--size must be positive, got 0"),
        (["--workers", "0"], "--workers must be positive, got 0"),
        (["--seed", "-1"], "--seed must be 0 or positive, got -1"),
        (["--pairs-from", "1"], "--pairs-from needs at least 2 trajectories, got 1"),
    ],
)
def test_bad_pool_values_name_their_option(args, message, tmp_path, capsys):
    base = ["pool", "--task", "lds", "--out", str(tmp_path / "p")]
    assert main([*base, *(["--size", "10"] if "--size" not in args else []), *args]) == 2
    assert message in one_line_error(capsys)


def test_pool_needs_task_and_out_only_to_build(tmp_path, capsys):
    assert main(["pool", "--size", "10", "--out", str(tmp_path / "p")]) == 2
    assert "--task is required to build a pool (or pass --verify DIR to check one)" in one_line_error(capsys)
    assert main(["pool", "--task", "lds", "--size", "10"]) == 2
    assert "--out is required to build a pool" in one_line_error(capsys)


# ---- saved pools ------------------------------------------------------------------------------
def test_run_with_a_pool_from_an_older_features_version_is_refused(tmp_path, monkeypatch, capsys):
    from torchpref.envs.lds import LDS

    pool_dir = tmp_path / "pool"
    assert main(["pool", "--task", "lds", "--task-dim", "3", "--size", "100", "--out", str(pool_dir)]) == 0
    capsys.readouterr()
    monkeypatch.setattr(LDS, "version", LDS.version + 1)  # the features changed since the build
    assert main(["run", "--pool", str(pool_dir), "--queries", "10", "--quiet", "--holdout", "0"]) == 2
    err = one_line_error(capsys)
    assert f"the pool in {pool_dir} was built for task 'lds' (dim=3) features v{LDS.version - 1}" in err


def test_run_with_a_missing_pool_names_the_flag(tmp_path, capsys):
    assert main(["run", "--pool", str(tmp_path / "nothing"), "--quiet"]) == 2
    assert f"--pool {tmp_path / 'nothing'}: no pool there" in one_line_error(capsys)


def test_pool_verify_reports_a_sound_pool_and_refuses_a_damaged_one(tmp_path, capsys):
    pool_dir = tmp_path / "pool"
    base = ["pool", "--task", "lds", "--size", "30", "--chunk-size", "10"]
    assert main([*base, "--out", str(pool_dir)]) == 0
    capsys.readouterr()
    assert main(["pool", "--verify", str(pool_dir)]) == 0  # neither --task nor --out needed
    out = capsys.readouterr().out
    assert (
        out.startswith(f"pool {pool_dir} is sound: 3 chunks, 30 rows, checked in ") and out.count("\n") == 1
    )
    next(pool_dir.glob("chunk_*.safetensors")).write_bytes(b"damaged")
    assert main(["pool", "--verify", str(pool_dir)]) == 2
    one_line_error(capsys)
    assert main(["pool", "--verify", str(tmp_path / "nothing")]) == 2
    one_line_error(capsys)
