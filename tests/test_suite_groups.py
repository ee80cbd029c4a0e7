"""The suite's scheduling (tests/conftest.py) names real files, and every file that shares a
costly process is in the group that starts it once per xdist worker; the benchmark that times
the suite on a fresh clone reads what it reports."""

import json
import re
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest

from .conftest import (
    GROUPS,
    LONGEST_FIRST,
    pytest_collection_modifyitems,
    pytest_xdist_make_scheduler,
    script_module,
)

TESTS = Path(__file__).resolve().parent
USES = {  # group -> what its files call or ask for
    "fresh": re.compile(r"\brun_fresh\("),
    "ray": re.compile(r"\bray_head\b"),
    "browser": re.compile(r"\bdef test_\w+\([^)]*\bbrowser\b"),
}


def test_every_scheduled_file_exists():
    missing = sorted(name for name in {*LONGEST_FIRST, *GROUPS} if not (TESTS / name).is_file())
    assert not missing, missing


def test_every_file_that_shares_a_costly_process_is_in_its_group():
    for group, use in USES.items():
        users = {p.name for p in TESTS.glob("test_*.py") if use.search(p.read_text(encoding="utf-8"))}
        members = {name for name, g in GROUPS.items() if g == group}
        assert users, group  # the pattern still finds its files
        assert users <= members, (group, sorted(users - members))


def test_the_fresh_clone_benchmark_times_each_commit_in_turn(tmp_path, capsys):
    # a repository whose .ci/run prints a pytest summary (or fails): the benchmark clones each
    # commit, runs it, reads pytest's time from the log and keeps the log, not the clone
    repo = tmp_path / "repo"
    (repo / ".ci").mkdir(parents=True)
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    passing = "echo '3 passed, 1 skipped in 1.25s (0:00:01)'"
    for last in (passing, "echo '1 failed, 2 passed in 0.50s'; exit 1"):
        (repo / ".ci" / "run").write_text(f"echo installing\n{last}\n")
        subprocess.run([*git, "add", "."], check=True)
        subprocess.run([*git, "commit", "-q", "-m", "x"], check=True)
    old, new = (
        subprocess.run([*git, "rev-parse", "--short", rev], capture_output=True, text=True).stdout.strip()
        for rev in ("HEAD~1", "HEAD")
    )
    with script_module("benchmarks/suite_fresh_clone.py", "suite_fresh_clone") as bench:
        out = tmp_path / "out"
        code = bench.main(["--repo", str(repo), "--out", str(out), "--rounds", "2", "HEAD~1", "HEAD"])
        rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
        assert code == 1  # the failing commit's exit status
        assert [(r["round"], r["commit"], r["rc"], r["pytest_s"]) for r in rows] == [
            (1, old, 0, 1.25), (1, new, 1, 0.5), (2, old, 0, 1.25), (2, new, 1, 0.5)
        ]  # fmt: skip
        assert rows[1]["tests"] == "1 failed, 2 passed"
        assert all(r["ci_run_s"] >= 0 and r["steal"] >= 0 and Path(r["log"]).is_file() for r in rows)
        assert not (out / f"{old}-1" / "clone").exists()
        with pytest.raises(SystemExit):
            bench.main(["--repo", str(repo), "no-such-commit"])
        assert "'no-such-commit' is not a commit of" in capsys.readouterr().err


class Worker:
    """What xdist's scheduler asks of a worker: the first node id of each unit it is sent."""

    shutting_down = False

    def __init__(self, name: str, collection: list[str]):
        self.gateway, self.collection, self.sent = SimpleNamespace(id=name), collection, []

    def send_runtest_some(self, indexes: list[int]) -> None:
        self.sent.append(self.collection[indexes[0]].split("::")[0].removeprefix("tests/"))

    def shutdown(self) -> None:
        pass


def test_the_scheduler_hands_out_the_longest_files_first_not_the_most_tests(pytestconfig):
    # xdist's own order is by number of tests: test_selectors' 272 before the Ctrl-C test's 2
    counts = [("test_selectors.py", 272), ("test_cli_interrupt.py", 2), ("test_posterior.py", 65)]
    counts += [("test_readme.py", 1), ("test_study_ray.py", 4), ("test_reproduce.py", 17)]
    counts += [("test_docs_examples.py", 20)]
    items = [SimpleNamespace(path=Path(f), nodeid=f"tests/{f}::t{i}") for f, n in counts for i in range(n)]
    pytest_collection_modifyitems(pytestconfig, items)
    options = {"dist": "loadfile", "tx": ["3*popen"]}
    config = SimpleNamespace(getvalue=options.__getitem__, option=SimpleNamespace(loadscopereorder=True))
    scheduler = pytest_xdist_make_scheduler(config, None)
    workers = [Worker(f"gw{k}", [item.nodeid for item in items]) for k in range(3)]
    for worker in workers:
        scheduler.add_node(worker)
        scheduler.add_node_collection(worker, worker.collection)
    scheduler.schedule()
    # the Ray group (at its first file), the run_fresh group (test_readme in it), then the files
    # in LONGEST_FIRST's order and the others after them; by test count, test_selectors would lead
    assert [w.sent for w in workers] == [
        ["test_reproduce.py"],
        ["test_posterior.py"],
        ["test_docs_examples.py"],
    ]
    assert [scope.removeprefix("tests/") for scope in scheduler.workqueue] == [
        "test_cli_interrupt.py",
        "test_selectors.py",
    ]
