"""The study report: figures, the Markdown page, consistency on planted repeats, the CLI, the experiment."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

from torchpref import QueryPool, SimulatedUser  # noqa: E402
from torchpref.cli import main  # noqa: E402
from torchpref.errors import StudyError, ValidationError  # noqa: E402
from torchpref.study import Study, StudyConfig, pool_identity  # noqa: E402
from torchpref.study.report import consistency_counts, participant_results, write_report  # noqa: E402
from torchpref.study.scheduler import Scheduler  # noqa: E402
from torchpref.study.store import Query  # noqa: E402
from torchpref.users import random_w_true  # noqa: E402

from .conftest import SHORT_SAMPLER, script_module  # noqa: E402


def load_experiment():
    with script_module("experiments/population_study.py", "population_study") as module:
        return module


def new_study(root: Path, driver_pool: Path) -> Study:
    pool = QueryPool.load(driver_pool)
    config = StudyConfig(
        task="driver", pool=str(driver_pool), pool_identity=pool_identity(pool), queries=6, batch_size=3,
        samples=100, clips=False, repeats=1, beta=5.0, frames=5, sampler_options=SHORT_SAMPLER,
    )  # fmt: skip
    return Study.create(root, config, workers=1, progress=False)[0]


@pytest.fixture(scope="module")
def answered(tmp_path_factory, driver_pool):
    """A finished study: three simulated participants; ``(study, truth by name)``."""
    study = new_study(tmp_path_factory.mktemp("study") / "s", driver_pool)
    users, truth = {}, {}
    for k in (1, 2, 3):
        pid = study.add_participant(f"sim-{k:02d}")["participant"]
        users[pid] = SimulatedUser(random_w_true(4, seed=k), kind="oracle")
        truth[f"sim-{k:02d}"] = users[pid].w_true.tolist()
    load_experiment().simulate(study, users)
    return study, truth


@pytest.fixture(scope="module")
def cli_report(answered, tmp_path_factory):
    """``torchpref study report`` of the finished study with its truth file, drawn once for the
    page's test and the command's (``write_report`` draws every figure: seconds of CPU): ``(the
    report's folder, what the command printed)``. READ-ONLY."""
    import contextlib
    import io

    study, truth = answered
    folder = tmp_path_factory.mktemp("cli_report")
    good = folder / "truth.json"
    good.write_text(json.dumps(truth))
    out, printed = folder / "cli", io.StringIO()
    with contextlib.redirect_stdout(printed):
        status = main(["study", "report", str(study.directory), "--out", str(out), "--truth", str(good),
                       "--frames", "4"])  # fmt: skip
    assert status == 0
    return out, printed.getvalue()


def test_report_page_embeds_every_figure_and_tables_the_alignment(answered, cli_report):
    study, truth = answered
    page = cli_report[0] / "report.md"  # write_report's page, through the command
    text = page.read_text()
    linked = set(re.findall(r"\]\(([^)]+)\)", text))
    pngs = {p.name for p in page.parent.glob("*.png")}
    assert pngs <= linked  # every figure is on the page ...
    assert all((page.parent / name).is_file() for name in linked)  # ... and every link resolves
    assert {"weights.png", "spread.png", "cosine.png", "alignment.png", "consistency.png"} <= pngs
    assert "behaviour_p01.gif" in linked
    doc = json.loads((page.parent / "report.json").read_text())
    for row in doc["participants"]:
        w_hat, w_true = row["w_hat"], truth[row["name"]]
        assert row["alignment"] == pytest.approx(sum(a * b for a, b in zip(w_hat, w_true)), abs=1e-5)
        assert row["answered"] == 6 and row["repeats"] == 1
        assert f"| {row['name']} |" in text and f"{row['alignment']:.3f}" in text
    header = text.splitlines()[text.splitlines().index("## Participants") + 2]
    assert header.startswith("| participant |") and "| alignment |" in header
    # a study with a fixed beta has no carefulness to report (the inferred-beta study's test has it)
    assert "carefulness" not in text and "rationality β" not in text


def test_truth_by_id_equals_truth_by_name(answered):
    study, truth = answered
    ids = {p.name: p.id for p in study.store.participants()}
    by_id = participant_results(study, {ids["sim-02"]: truth["sim-02"]})
    by_name = participant_results(study, {"sim-02": truth["sim-02"]})
    assert [r.alignment for r in by_id] == [r.alignment for r in by_name]
    assert by_name[0].alignment is None and by_name[1].alignment is not None


def test_a_repeat_answered_with_the_same_side_is_inconsistent(tmp_path, driver_pool):
    # The repeat shows its pool query with the sides swapped: clicking "left" both times picks
    # the other trajectory the second time, so it must count as inconsistent.
    study = new_study(tmp_path / "s", driver_pool)
    always_left = study.add_participant("always-left")["participant"]
    truthful = study.add_participant("truthful")["participant"]
    user = SimulatedUser(random_w_true(4, seed=5), kind="oracle")
    experiment = load_experiment()
    scheduler = Scheduler(study)
    while True:
        scheduler.advance_many([always_left, truthful], errors="raise")
        asked = 0
        while (q := study.store.current_query(always_left)) is not None:
            study.store.record_answer(always_left, q.id, "left")
            asked += 1
        while (q := study.store.current_query(truthful)) is not None:
            preferred = int(user.answer(study.pool.psi[q.pool_index][None])[0])
            study.store.record_answer(truthful, q.id, experiment.answer_side(preferred, q.left_side))
            asked += 1
        if not asked:
            break
    results = {r.name: r for r in participant_results(study)}
    assert (results["always-left"].repeats, results["always-left"].consistent) == (1, 0)
    assert (results["truthful"].repeats, results["truthful"].consistent) == (1, 1)
    assert results["truthful"].consistency == 1.0


def test_same_answers_are_consistent_only_with_same():
    def query(qid, outcome, repeat_of=None):
        return Query(qid, "p", 0, 0, -1 if repeat_of else 0, 0, 0, 0.0, 0.0, repeat_of, "x", outcome, 1.0)

    queries = [
        query("a", 0), query("a2", 0, "a"),     # same, same: consistent
        query("b", 0), query("b2", 1, "b"),     # same, then A: not
        query("c", -1), query("c2", -1, "c"),   # B both times: consistent
        query("d", 1), query("d2", -1, "d"),    # A, then B: not
    ]  # fmt: skip
    assert consistency_counts(queries) == (4, 2)


def test_cli_report_and_clean_truth_errors(answered, cli_report, tmp_path, capsys):
    study, truth = answered
    written, printed = cli_report  # the command's run with a good truth file
    assert printed.strip() == str(written / "report.md")
    assert (written / "report.md").is_file()
    out = tmp_path / "cli"

    cases = {
        "short": ({"sim-01": [1.0, 0.0]}, "has 2 weights but the pool's features have d = 4"),
        "unknown": ({"nobody": [1.0, 0.0, 0.0, 0.0]}, "'nobody', who is not in the study"),
        "zero": ({"sim-01": [0, 0, 0, 0]}, "not all zero"),
    }
    for name, (content, message) in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(content))
        assert main(["study", "report", str(study.directory), "--out", str(out), "--truth", str(path)]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
    (tmp_path / "bad.json").write_text("{not json")
    assert (
        main(
            [
                "study",
                "report",
                str(study.directory),
                "--out",
                str(out),
                "--truth",
                str(tmp_path / "bad.json"),
            ]
        )
        == 2
    )
    assert "is not JSON" in capsys.readouterr().err
    assert (
        main(["study", "report", str(study.directory), "--out", str(out), "--truth", str(tmp_path / "no")])
        == 2
    )
    assert "no such file" in capsys.readouterr().err


def test_a_study_without_answers_is_a_clear_error(tmp_path, driver_pool, capsys):
    study = new_study(tmp_path / "s", driver_pool)
    study.add_participant("P01")
    with pytest.raises(StudyError, match="has answered yet"):
        write_report(study, tmp_path / "r")
    assert main(["study", "report", str(study.directory), "--out", str(tmp_path / "r")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    with pytest.raises(ValidationError, match="unknown behaviour"):
        write_report(study, tmp_path / "r", behaviour="dance")


def test_population_experiment_quick_mode(tmp_path, capsys):
    assert load_experiment().main(["--quick", "--task", "driver", "--out", str(tmp_path)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    rows = [line for line in lines if "participant" in line]
    assert [r["participant"] for r in rows] == ["sim-01", "sim-02", "sim-03"]
    assert all(-1.0 <= r["alignment"] <= 1.0 for r in rows)
    assert lines[-1]["summary"]["participants"] == 3
    assert (tmp_path / "report" / "report.md").is_file() and (tmp_path / "truth.json").is_file()


def test_a_study_that_infers_beta_reports_each_participants_carefulness(tmp_path, driver_pool):
    pool = QueryPool.load(driver_pool)
    config = StudyConfig(
        task="driver",
        pool=str(driver_pool),
        pool_identity=pool_identity(pool),
        queries=9,
        batch_size=3,
        samples=100,
        clips=False,
        repeats=2,
        frames=5,
        sampler_options=SHORT_SAMPLER,
    )  # fmt: skip  (beta left out: each participant's rationality is inferred)
    study = Study.create(tmp_path / "s", config, workers=1, progress=False)[0]
    users = {}
    for k, beta in ((1, 200.0), (2, 1.0), (3, 30.0)):
        pid = study.add_participant(f"sim-{k:02d}")["participant"]
        users[pid] = SimulatedUser(random_w_true(4, seed=k), beta=beta, seed=k)
    load_experiment().simulate(study, users)
    page = write_report(study, tmp_path / "report", max_frames=5)
    text = page.read_text()
    assert "](carefulness.png)" in text and "](carefulness_consistency.png)" in text
    assert "| rationality β (90% interval) |" in text
    doc = json.loads((page.parent / "report.json").read_text())
    for row in doc["participants"]:
        low, high = row["beta_interval"]
        assert low < row["beta_mean"] < high
        assert f"{row['beta_mean']:.3g} ({low:.3g} to {high:.3g})" in text
