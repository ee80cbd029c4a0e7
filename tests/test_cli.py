import json
import subprocess
import sys
from pathlib import Path

import pytest

from torchpref.cli import main

from .conftest import installed_command

SMALL = ["--pool-size", "800", "--queries", "20", "--samples", "200", "--holdout", "100", "--quiet"]


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


def test_run_end_to_end_writes_json(tmp_path, capsys):
    out = tmp_path / "run.json"
    assert main(["run", *SMALL, "--out", str(out), "--w-true=-0.3,0.5,0.2,0.1"]) == 0
    result = json.loads(out.read_text())
    assert set(result) >= {"config", "w_true", "pool_seconds", "batches"}
    from torchpref.parallel import available_cpus

    assert result["config"]["threads"] == available_cpus() and result["config"]["intra_op_threads"] == 1
    assert "torch" in result["config"]["versions"]
    assert result["config"]["method"] == "successive_elimination" and "git" in result["config"]
    batches = result["batches"]
    assert [b["queries"] for b in batches] == [10, 20]
    for key in (
        "alignment",
        "w_hat",
        "sample_seconds",
        "select_seconds",
        "indices",
        "answers",
        "objective",
        "diagnostics",
        "holdout_accuracy",
    ):
        assert key in batches[-1]
    assert len(result["w_true"]) == 4 and abs(sum(w * w for w in result["w_true"]) - 1) < 1e-6
    assert "built in" in capsys.readouterr().err


def test_run_reuses_its_cached_pool_and_prints_a_table(capsys):
    assert main(["run", *SMALL]) == 0
    capsys.readouterr()
    assert main(["run", *SMALL, "--method", "greedy"]) == 0
    captured = capsys.readouterr()
    assert "cached in" in captured.err
    assert "queries  alignment" in captured.out and "greedy: 20 queries" in captured.out


def test_run_with_a_saved_pool(tmp_path, capsys):
    pool_dir = tmp_path / "pool"
    assert (
        main(
            [
                "pool",
                "--task",
                "lds",
                "--task-dim",
                "3",
                "--size",
                "500",
                "--seed",
                "2",
                "--out",
                str(pool_dir),
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "run",
                "--pool",
                str(pool_dir),
                "--queries",
                "10",
                "--samples",
                "100",
                "--quiet",
                "--holdout",
                "0",
            ]
        )
        == 0
    )
    assert main(["run", "--pool", str(pool_dir), "--pool-seed", "3", "--queries", "10", "--quiet"]) == 2
    assert "--pool-seed 3 conflicts with the pool" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args,message",
    [
        (["--queries", "25"], "--queries 25 is not a multiple of --batch-size 10"),
        (["--task", "lunar_volcano"], "unknown task 'lunar_volcano'; known: arm, driver, lds"),
        (["--method", "fastest"], "unknown method 'fastest'"),
        (["--objective", "entropy"], "unknown objective 'entropy'"),
        (["--sampler", "gibbs"], "unknown sampler 'gibbs'"),
        (["--user", "grumpy"], "unknown user 'grumpy'"),
        (["--w-true=1,2"], "--w-true has 2 entries but task 'lds' has 4 features"),
        (["--w-true=0,0,0,0"], "w_true is all zeros"),
        (["--batch-size", "0"], "--batch-size must be positive"),
        (["--samples", "0"], "--samples must be positive"),
        (["--pool-size", "5"], "batch size b=10 is larger than the pool (5 queries)"),
        (["--pool-size", "0"], "pool size must be a positive integer"),
        (["--task", "driver", "--task-dim", "3"], "--task-dim applies only to tasks of variable dimension"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(args, message, capsys):
    assert main(["run", "--quiet", "--pool-size", "300", *args]) == 2
    err = capsys.readouterr().err
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_error_from_the_installed_command_has_no_traceback(tmp_path):
    proc = subprocess.run(
        [installed_command(), "run", "--queries", "15"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == "error: --queries 15 is not a multiple of --batch-size 10"


def test_tensorboard_events_read_back(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logdir = tmp_path / "tb"
    assert main(["run", *SMALL, "--logdir", str(logdir), "--task-dim", "3"]) == 0
    acc = EventAccumulator(str(logdir))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {
        "alignment/by_queries",
        "alignment/by_milliseconds",
        "time/sample_seconds",
        "time/select_seconds",
        "w_hat/u0",
        "w_hat/u2",
        "diagnostics/acceptance_rate",
        "objective/mean",
        "holdout/accuracy",
    } <= tags
    assert [e.step for e in acc.Scalars("alignment/by_queries")] == [10, 20]
    assert "objective/batch" in acc.Tags()["histograms"]


def test_nonbatch_run_records_synthesised_queries(tmp_path):
    out = tmp_path / "nb.json"
    args = [
        "run",
        "--method",
        "nonbatch",
        "--queries",
        "3",
        "--samples",
        "100",
        "--pool-size",
        "300",
        "--holdout",
        "50",
        "--quiet",
        "--out",
        str(out),
        "--task-dim",
        "3",
    ]
    assert main(args) == 0
    batches = json.loads(out.read_text())["batches"]
    assert [b["queries"] for b in batches] == [1, 2, 3]
    assert batches[0]["select_seconds"] == 0.0 and batches[0]["indices"] != [-1]  # the first query is random
    for b in batches[1:]:
        assert b["indices"] == [-1] and len(b["inputs"][0]) == 2 and len(b["psi"][0]) == 3
        assert b["synthesis"]["gradient"] == "autograd"
        assert b["synthesis"]["value"] >= b["synthesis"]["pool_value"] - 1e-9
        assert all(abs(v) <= 1 for side in b["inputs"][0] for v in side)


def test_nonbatch_needs_batch_size_one(capsys):
    assert main(["run", "--method", "nonbatch", "--batch-size", "10", "--quiet", "--pool-size", "100"]) == 2
    assert "the nonbatch method asks one query at a time; got --batch-size 10" in capsys.readouterr().err


def test_optimize_recovers_sign_of_w_on_lds(capsys):
    assert main(["optimize", "--task", "lds", "--w=0.5,-0.2,0.1,-0.9"]) == 0
    out = capsys.readouterr().out
    assert "inputs: 1.0000,-1.0000,1.0000,-1.0000" in out and "reward 1.7000" in out


def test_render_writes_a_side_by_side_clip(tmp_path, capsys):
    from PIL import Image

    pool_dir = tmp_path / "driver"
    assert main(["pool", "--task", "driver", "--size", "4", "--out", str(pool_dir)]) == 0
    clip = tmp_path / "q.gif"
    assert main(["render", "--pool", str(pool_dir), "--query", "2", "--out", str(clip), "--frames", "5"]) == 0
    im = Image.open(clip)
    assert im.n_frames == 5 and im.size[0] > im.size[1]  # two panels side by side
    assert main(["render", "--pool", str(pool_dir), "--query", "9", "--out", str(clip)]) == 2
    assert "--query 9 is outside the pool (0 to 3)" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args,used",
    [
        ([], ("information_gain", "softmax", False)),
        (["--objective", "volume_removal"], ("volume_removal", "softmax", False)),  # beta inferred
        (["--objective", "volume_removal", "--beta", "1"], ("volume_removal", "paper", False)),
        (["--likelihood", "paper", "--allow-repeats"], ("volume_removal", "paper", True)),  # the paper's
        (["--objective", "volume_removal", "--likelihood", "softmax"], ("volume_removal", "softmax", False)),
        (["--no-allow-repeats"], ("information_gain", "softmax", False)),
    ],
)
def test_the_json_records_the_objective_and_likelihood_used(args, used, tmp_path):
    # Each follows the other unless given; the record names what ran, never None.
    out = tmp_path / "run.json"
    assert main(["run", *SMALL, "--out", str(out), *args]) == 0
    config = json.loads(out.read_text())["config"]
    assert (config["objective"], config["likelihood"], config["allow_repeats"]) == used


def test_information_gain_with_the_paper_likelihood_is_refused(capsys):
    assert main(["run", *SMALL, "--objective", "information_gain", "--likelihood", "paper"]) == 2
    err = capsys.readouterr().err
    assert (
        "--objective information_gain needs --likelihood softmax or --weak, not --likelihood paper" in err
        and "the paper's likelihood does not sum to 1 over the answers" in err
    )
    assert err.count("\n") == 1


@pytest.mark.parametrize(
    "flags,spec",
    [
        (["--objective", "volume_removal", "--weak"], dict(objective="volume_removal", weak=True)),
        (["--likelihood", "weak", "--objective", "volume_removal"],
         dict(likelihood="weak", objective="volume_removal")),
        (["--beta", "2", "--prior", "scaled"], dict(beta=2.0, prior="scaled")),
        (["--features", "learned", "--scoring", "two_stage"], dict(features="learned", scoring="two_stage")),
        (["--method", "nonbatch", "--batch-size", "10"], dict(method="nonbatch", batch_size=10)),
    ],
)  # fmt: skip
def test_a_learner_rule_is_the_specs_error_in_flag_words(flags, spec, capsys, tmp_path, monkeypatch):
    # The command line states no learner rule of its own: its line is the spec's, in flags.
    from torchpref.spec import LearnerSpec, SpecError

    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    with pytest.raises(SpecError) as info:
        LearnerSpec(**spec)
    queries = ["--queries", "10"] if "nonbatch" in flags else []
    assert main(["run", *SMALL, *queries, *flags]) == 2
    err = capsys.readouterr().err
    words = {"likelihood": "--likelihood weak" if "--likelihood" in flags else "--weak"}

    def flag(name, value):
        if name in words and value == "weak":
            return words[name]
        dashed = "--" + name.replace("_", "-")
        return dashed if value is None or value is True else f"{dashed} {value}"

    assert err == f"error: {info.value.worded(flag)}\n"
    assert not (tmp_path / "cache").exists()  # refused before any pool was built


def test_python_m_and_the_package_layout():
    import torchpref.cli as cli

    names = {"run", "pool", "render", "optimize", "study", "reproduce", "plot"}
    assert {m.NAME for m in cli.SUBCOMMANDS} == names
    proc = subprocess.run(
        [sys.executable, "-m", "torchpref.cli", "--help"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and "{run,pool,render,optimize,study,reproduce,plot}" in proc.stdout


def test_run_with_the_sphere_prior_records_it(tmp_path):
    out = tmp_path / "run.json"
    assert main(["run", *SMALL, "--out", str(out), "--prior", "sphere"]) == 0
    assert json.loads(out.read_text())["config"]["prior"] == "sphere"
    assert main(["run", *SMALL, "--out", str(out)]) == 0
    config = json.loads(out.read_text())["config"]
    assert config["prior"] == "scaled" and config["beta"] is None  # the default: beta inferred, named
    assert config["beta_prior"] == [3.0, 1.5]


def test_an_unknown_prior_is_one_line(capsys):
    assert main(["run", *SMALL, "--prior", "cube"]) == 2
    err = capsys.readouterr().err
    assert "unknown prior 'cube'; known: ball, scaled, sphere" in err and err.count("\n") == 1


# ---- help, version, output -----------------------------------------------------------------
def test_top_level_help_is_a_complete_description(capsys):
    from torchpref.cli import DESCRIPTION

    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert DESCRIPTION.endswith(".") and "``" not in DESCRIPTION  # a sentence, not a docstring line
    assert DESCRIPTION in out
    for command in ("(run)", "(pool)", "(render)", "(optimize)"):
        assert command in DESCRIPTION
    assert out.endswith("and their defaults.")


def test_version_prints_the_package_version():
    import torchpref

    proc = subprocess.run(
        [sys.executable, "-m", "torchpref.cli", "--version"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and proc.stdout.strip() == f"torchpref {torchpref.__version__}"


def test_run_help_shows_defaults_and_the_task_names(capsys):
    # Every option with a default states it, whether or not its help text is written by hand.
    from torchpref.envs import TASKS

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert f"one of {', '.join(TASKS.names())} (default lds)" in out
    for flag, default in (("--queries", 100), ("--seed", 0), ("--holdout", 1000), ("--user-beta", 1.0)):
        after_flag = out.split(f"{flag} {flag[2:].upper().replace('-', '_')} ", 1)[1]
        assert after_flag.split(" --")[0].endswith(f"(default {default})"), (flag, after_flag[:80])


@pytest.mark.parametrize("quiet,table", [(False, True), (True, False)])
def test_out_prints_the_table_too_unless_quiet(tmp_path, capsys, quiet, table):
    args = [a for a in SMALL if a != "--quiet"] + (["--quiet"] if quiet else [])
    out = tmp_path / "run.json"
    assert main(["run", *args, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert ("queries  alignment" in printed) is table and f"wrote {out}" in printed
    assert json.loads(out.read_text())["batches"]


def test_the_json_records_the_task_dim_and_the_pool_folder(tmp_path, capsys):
    out = tmp_path / "run.json"
    assert main(["run", *SMALL, "--out", str(out)]) == 0  # LDS with the default dimension
    first = json.loads(out.read_text())["config"]
    assert first["task_dim"] == 4 and first["pool_source"] == "built"
    folder = Path(first["pool_dir"])
    assert folder.is_absolute() and folder.is_dir() and (folder / "manifest.json").exists()
    assert f"built in {folder}" in capsys.readouterr().err  # the words stay on stderr
    assert main(["run", *SMALL, "--out", str(out), "--task-dim", "4"]) == 0
    again = json.loads(out.read_text())["config"]
    assert (again["task_dim"], again["pool_source"], again["pool_dir"]) == (4, "cached", str(folder))
    assert main(["run", *SMALL, "--out", str(out), "--pool", str(folder)]) == 0
    loaded = json.loads(out.read_text())["config"]
    assert (loaded["task_dim"], loaded["pool_source"], loaded["pool_dir"]) == (4, "loaded", str(folder))
    assert main(["run", *SMALL, "--out", str(out), "--task", "driver", "--pool-size", "200"]) == 0
    assert json.loads(out.read_text())["config"]["task_dim"] is None  # a fixed-dimension task


def test_run_accepts_pairs_from(tmp_path):
    out = tmp_path / "run.json"
    args = ["run", "--pairs-from", "40", "--queries", "20", "--samples", "200", "--holdout", "0", "--quiet"]
    assert main([*args, "--out", str(out)]) == 0
    config = json.loads(out.read_text())["config"]
    assert config["pool_size"] == 40 * 39 // 2 and config["pairs_from"] == 40


def test_run_announces_a_long_pool_build_and_the_faster_routes(monkeypatch, capsys):
    # A slow simulator, faked: the estimate is extrapolated from a timed small chunk.
    import torchpref.pool

    monkeypatch.setattr(torchpref.pool, "estimate_build_seconds", lambda *a, **k: 1200.0)
    assert (
        main(
            [
                "run",
                "--pool-size",
                "800",
                "--queries",
                "10",
                "--samples",
                "100",
                "--holdout",
                "50",
                "--quiet",
                "--yes",
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    pool_note, holdout_note = [line for line in err.splitlines() if line.startswith("note: building")]
    assert (
        "about 20 min" in pool_note
        and "torchpref pool --task lds" in pool_note
        and "--pairs-from" in pool_note
    )
    assert "holdout" in holdout_note and "--holdout 0 skips it" in holdout_note


def test_a_short_build_is_not_announced(capsys):
    assert main(["run", *SMALL]) == 0
    assert "note: building" not in capsys.readouterr().err


def test_the_estimate_times_a_small_chunk_of_a_slow_task(monkeypatch):
    import types

    import torchpref.pool.simulate
    from torchpref import envs
    from torchpref.pool import estimate_build_seconds

    task = envs.make("lds", dim=2)
    features = task.features
    clock = [0.0]  # the pool module's clock, advanced by the simulation alone: no sleep, no load

    def slow(inputs):
        clock[0] += 0.001 * inputs.shape[0]  # 1 ms a trajectory
        return features(inputs)

    monkeypatch.setattr(task, "features", slow)
    monkeypatch.setattr(torchpref.pool.simulate, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    assert estimate_build_seconds(task, 1000) == pytest.approx(2.0)  # 2000 trajectories at 1 ms
    assert clock[0] == pytest.approx(0.008 + 0.064)  # 8 timed, then 64 once 8 took under 0.05 s


def test_the_holdout_progress_bar_is_labelled(capsys):
    from torchpref import envs
    from torchpref.pool import cached_pool

    cached_pool(envs.make("lds", dim=2), 50, 1, progress=True, desc="holdout")
    assert "holdout" in capsys.readouterr().err
