"""`torchpref reproduce` and `torchpref plot`: every experiment's quick mode, resume, configs, Ray."""

import json
import shutil
import socket

import pytest

from torchpref.cli import main
from torchpref.reproduce import EXPERIMENTS, config_path, load_config, plan_runs, reproduce


@pytest.fixture(scope="module", autouse=True)
def pool_cache(tmp_path_factory):
    # one cache for the module: the quick experiments share their tiny pools
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TORCHPREF_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield


@pytest.fixture(scope="module")
def batch_size_runs(tmp_path_factory):
    """The quick batch-size experiment, run once for the tests that only read it."""
    out = tmp_path_factory.mktemp("batch_size")
    assert reproduce("batch-size", quick=True, out=out, workers=1, progress=False)["failed"] == []
    return out


def labels(name: str) -> list[str]:
    return [m.label for m in load_config(name, quick=True).methods]


def assert_plots(folder, stem: str) -> None:
    for suffix in (".png", ".svg"):
        path = folder / f"{stem}{suffix}"
        assert path.exists() and path.stat().st_size > 1000, path


def run_quick(name: str, out) -> dict:
    return reproduce(name, quick=True, out=out, workers=1, progress=False)


def test_every_experiment_has_a_config_and_a_quick_section():
    for name in EXPERIMENTS:
        assert config_path(name).exists()
        assert "[quick]" in config_path(name).read_text()
        load_config(name), load_config(name, quick=True)


def test_lds_quick_writes_plots_and_tables_with_every_method_and_resumes(tmp_path, monkeypatch):
    import importlib

    report_module = importlib.import_module("torchpref.reproduce.report")  # the module, not the function
    first = run_quick("lds", tmp_path)
    runs = plan_runs(load_config("lds", quick=True))
    assert first["failed"] == [] and first["ran"] == len(runs) == 2 * 9
    folder = tmp_path / "lds"
    for x in ("queries", "seconds"):
        assert_plots(folder, f"alignment_vs_{x}")
    report = (folder / "README.md").read_text()
    wilcoxon = (folder / "wilcoxon.md").read_text()
    for label in labels("lds"):
        assert f"| {label} |" in report and f"**{label}**" in wilcoxon
        assert (folder / label / "seed_1.json").exists()
    assert "from worst to best" in report
    # each run's JSON is `torchpref run --out`'s, with the command line that reruns it alone
    run = json.loads((folder / "successive_elimination" / "seed_0.json").read_text())
    assert {"config", "batches", "w_true"} <= set(run)
    assert run["reproduce"]["command"].startswith("torchpref run --task lds")
    # resume: a second call finds every run and does no work. Its report and the --report-only
    # one ask for the same two plots, of the same runs read back the same way as the first's
    # (drawn and checked above): they are recorded here, not drawn again (~2 CPU s each)
    asked = []
    record = lambda curves, path, **kw: asked.append((path, kw["x"]))  # noqa: E731
    monkeypatch.setattr(report_module, "plot_curves", record)
    again = run_quick("lds", tmp_path)
    assert again["ran"] == 0 and again["existing"] == len(runs)
    (folder / "wilcoxon.md").unlink()
    assert main(["reproduce", "lds", "--quick", "--out", str(tmp_path), "--report-only"]) == 0
    assert (folder / "wilcoxon.md").read_text() == wilcoxon
    plots = [(folder / f"alignment_vs_{x}.png", x) for x in ("queries", "seconds")]
    assert asked == plots + plots


def test_runs_under_one_seed_are_paired(batch_size_runs):
    folder = batch_size_runs / "batch-size"  # four batch sizes, same seed: same w_true and pool
    a, b = (json.loads((folder / m / "seed_0.json").read_text()) for m in ("b5", "b10"))
    assert a["w_true"] == b["w_true"] and a["config"]["pool_dir"] == b["config"]["pool_dir"]
    report = (folder / "README.md").read_text()
    for label in labels("batch-size"):
        assert f"| {label} |" in report
    for x in ("queries", "seconds"):
        assert_plots(folder, f"alignment_vs_{x}")


@pytest.mark.slow
def test_tasks_quick_plots_every_task_against_queries(tmp_path):
    # the quick config draws the queries axis only (its x): the per-task plots against seconds
    # are query-times quick's (same plotting path), lds quick draws both axes
    result = run_quick("tasks", tmp_path)
    assert result["failed"] == []
    folder = tmp_path / "tasks"
    report = (folder / "README.md").read_text()
    for task in ("driver", "mountain_car"):
        assert_plots(folder, f"{task}_alignment_vs_queries")
        assert not list(folder.glob(f"{task}_alignment_vs_seconds*"))
        assert f"## {task}" in report
    for label in labels("tasks"):
        assert f"| {label} |" in report
    assert (folder / "driver" / "nonbatch" / "seed_0.json").exists()
    assert not (folder / "driver" / "nonbatch" / "seed_1.json").exists()  # nonbatch: one seed


@pytest.mark.slow
def test_query_times_quick_writes_table_1_beside_the_paper(tmp_path):
    assert run_quick("query-times", tmp_path)["failed"] == []
    folder = tmp_path / "query-times"
    table = (folder / "query_times.md").read_text()
    for label in labels("query-times"):
        assert f"{label} (ours / paper)" in table
    assert "/ 79.2" in table and "/ 3.8" in table  # the paper's Driver non-batch, MountainCar greedy
    assert_plots(folder, "driver_alignment_vs_seconds")


@pytest.mark.slow
def test_same_work_quick_regenerates_its_report(tmp_path):
    # two workers: the worker processes must be able to import the experiment's functions
    result = reproduce("same-work", quick=True, out=tmp_path, workers=2, progress=False)
    assert result["failed"] == []
    folder = tmp_path / "same-work"
    md = (folder / "same_work.md").read_text()
    for variant in load_config("same-work", quick=True).same_work["variants"]:
        assert f"`{variant}`" in md
    assert (folder / "same_work_S2.png").exists()
    assert_plots(folder, "alignment_vs_queries_S2")


BAD_CONFIGS = {
    "frobnicate = 1\n": "unknown key 'frobnicate'",
    'seeds = "ten"\n': "'seeds' must be an integer",
    '[[tasks]]\nname = "lds"\n[[methods]]\nmethod = "fastest"\n': "unknown method 'fastest'; known:",
    '[[tasks]]\nname = "lunar_volcano"\n': "unknown task 'lunar_volcano'; known:",
    '[[tasks]]\nname = "lds"\n[[methods]]\nmethod = "dpp"\nobjective = "luck"\n': "unknown objective 'luck'",
    "seeds = [\n": "not valid TOML",
    '[[tasks]]\nname = "lds"\n[[methods]]\nmethod = "dpp"\nsynthesis = "surrogate"\n': "does not apply to",
}


@pytest.mark.parametrize("text", list(BAD_CONFIGS))
def test_a_config_mistake_is_one_line(tmp_path, capsys, text):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["reproduce", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert BAD_CONFIGS[text] in err and err.count("\n") == 1, err


def test_an_unknown_experiment_names_the_known_ones(capsys):
    assert main(["reproduce", "fig9"]) == 2
    err = capsys.readouterr().err
    assert "unknown experiment 'fig9'; known: lds, tasks, batch-size, query-times, same-work" in err


def test_a_run_made_by_another_command_is_not_reused(tmp_path, batch_size_runs):
    shutil.copytree(batch_size_runs / "batch-size", tmp_path / "batch-size")
    path = tmp_path / "batch-size" / "b1" / "seed_0.json"
    data = json.loads(path.read_text())
    data["reproduce"]["command"] += " --beta 2"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="was made by another command"):
        run_quick("batch-size", tmp_path)


def test_plot_reads_run_json_against_queries_and_seconds(tmp_path, batch_size_runs):
    files = sorted(str(p) for p in (batch_size_runs / "batch-size").glob("b*/seed_*.json"))
    for x in ("queries", "seconds"):
        out = tmp_path / f"fig_{x}.png"
        assert main(["plot", *files, "--out", str(out), "--x", x]) == 0
        assert out.exists() and out.with_suffix(".svg").exists()
    svg = (tmp_path / "fig_queries.svg").read_text()
    assert "b = 5" in svg and "queries answered" in svg  # labelled by method, objective and b
    assert main(["plot", *files, "--out", str(tmp_path / "h.png"), "--y", "holdout"]) == 0
    assert main(["plot", str(tmp_path / "nothing.json"), "--out", str(tmp_path / "x.png")]) == 2


@pytest.mark.slow
def test_the_ray_backend_runs_on_a_cluster_at_an_address_and_gives_the_runs_of_processes(
    tmp_path, ray_head, monkeypatch
):
    # on the Ray head the Ray files share (tests/conftest.py): a Ray start each costs seconds; a
    # local Ray that a build starts for itself is tests/test_pool_ray.py's
    import ray  # the ray extra: a missing package fails, never skips

    from torchpref.reproduce import prebuild_pools, sweep

    address, head, temp = ray_head
    config = tmp_path / "tiny.toml"
    text = config_path("batch-size").read_text()
    config.write_text(text.replace('keep = ["b1", "b5", "b10", "b20"]', 'keep = ["b5", "b10"]'))
    exp = load_config(config, quick=True)
    runs = plan_runs(exp, seeds=1)
    prebuild_pools(exp, progress=False)  # into the module's cache, which the cluster shares
    local = sweep(runs, tmp_path / "processes", workers=2, progress=False)  # spawned processes
    alone = sweep(runs[:1], tmp_path / "in_process", workers=1, progress=False)  # this process
    assert alone["failed"] == [] and alone["ran"] == 1
    monkeypatch.chdir(tmp_path)  # the cluster's workers import the installed torchpref, not ./
    assert not ray.is_initialized()
    try:
        remote = sweep(runs, tmp_path / "ray", workers=1, backend="ray", address=address, progress=False)
        assert not ray.is_initialized()  # the sweep closed its connection...
    finally:
        ray.shutdown()
    assert head.poll() is None  # ...and left the cluster it joined running
    with socket.create_connection(("127.0.0.1", int(address.rsplit(":", 1)[1])), timeout=5):
        pass  # its GCS still answers
    logs = [p.read_text() for p in temp.glob("session_latest/logs/worker-*")]
    assert any(":task_name:_safe_run" in text for text in logs)  # the runs ran on that cluster
    assert local["failed"] == remote["failed"] == [] and local["ran"] == remote["ran"] == len(runs) == 2
    for i, run in enumerate(runs):
        folders = ("processes", "ray", "in_process")[: 3 if i == 0 else 2]
        a, *others = (json.loads((tmp_path / d / run.path).read_text()) for d in folders)
        strip = lambda r: [{k: v for k, v in x.items() if "seconds" not in k} for x in r["batches"]]  # noqa: E731
        for b in others:
            assert strip(a) == strip(b) and a["reproduce"]["command"] == b["reproduce"]["command"]
        for r in (a, *others):
            del r["batches"], r["reproduce"], r["config"]["out"]  # out: each run's own temporary file
        for b in others:
            assert {k: v for k, v in a.items() if "seconds" not in k} == {
                k: v for k, v in b.items() if "seconds" not in k
            }
