"""The paired-comparison harness experiments/same_work.py on a tiny setting."""

from __future__ import annotations

import json
import math

import pytest

from .conftest import script_module


@pytest.fixture(scope="module")
def sw():
    with script_module("experiments/same_work.py", "same_work") as module:
        yield module


TINY = {
    "env": "lds",
    "dim": 3,
    "pool_size": 300,
    "pool_seed": 0,
    "batch_size": 10,
    "samples": 50,
    "user": "softmax",
    "user_beta": 1.0,
    "checkpoints": [10, 20],
}
VARIANTS = {"random": {"method": "random"}, "se": {}}


@pytest.fixture
def swept(sw, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "runs"
    result = sw.sweep({"T": TINY}, VARIANTS, [0, 1], out, workers=1, progress=False)
    return sw, out, result


def test_runs_write_json_and_resume(swept):
    sw, out, result = swept
    assert (result["ran"], result["existing"], result["failed"]) == (4, 0, [])
    paths = sorted(out.glob("T/*/seed_*.json"))
    assert [p.relative_to(out).as_posix() for p in paths] == [
        "T/random/seed_0.json",
        "T/random/seed_1.json",
        "T/se/seed_0.json",
        "T/se/seed_1.json",
    ]
    runs = {p: json.loads(p.read_text()) for p in paths}
    for r in runs.values():
        assert set(r["checkpoints"]) == {"10", "20"}
        # each checkpoint is the alignment recorded after that many queries
        assert r["checkpoints"] == {str(n): r["alignment"][r["queries"].index(n)] for n in (10, 20)}
        assert r["ess"] > 0 and r["r_hat"] > 0 and r["seconds"] > 0
        assert (r["asked"], r["repeats"]) == (20, 0)
    # pairing: under a seed both variants ask the same random first batch
    for seed in (0, 1):
        a = json.loads((out / f"T/random/seed_{seed}.json").read_text())
        b = json.loads((out / f"T/se/seed_{seed}.json").read_text())
        assert a["indices"][:10] == b["indices"][:10]
        assert a["checkpoints"]["10"] == b["checkpoints"]["10"]  # same answers, same posterior
    assert not list(out.rglob("*.tmp"))
    mtimes = {p: p.stat().st_mtime_ns for p in paths}
    again = sw.sweep({"T": TINY}, VARIANTS, [0, 1], out, workers=1, progress=False)
    assert (again["ran"], again["existing"]) == (0, 4)
    assert {p: p.stat().st_mtime_ns for p in paths} == mtimes
    with pytest.raises(SystemExit, match="another configuration"):
        sw.plan({"T": {**TINY, "samples": 60}}, VARIANTS, [0], out)


def test_paired_table_and_report(swept, tmp_path):
    from scipy.stats import wilcoxon  # here, not at collection (1.6 CPU s in every worker)

    sw, out, _ = swept
    runs = sw.load_runs(out)["T"]
    table = sw.summary(runs, [10, 20])
    assert list(table) == ["random", "se"] and table["se"][20][2] == 2
    diffs = sw.paired(runs, "se", [10, 20])
    assert list(diffs) == ["random"]
    first = diffs["random"][10]
    assert (first["n"], first["mean"], first["p"]) == (2, 0.0, 1.0)  # identical first batches: all ties
    # at N = 20, the figures against a hand computation and SciPy's exact signed-rank test
    d = [runs["random"][s]["checkpoints"]["20"] - runs["se"][s]["checkpoints"]["20"] for s in (0, 1)]
    assert diffs["random"][20]["n"] == 2 and diffs["random"][20]["mean"] == pytest.approx(sum(d) / 2)
    assert diffs["random"][20]["p"] == pytest.approx(wilcoxon(d, method="exact").pvalue)
    md = sw.write_report(out, tmp_path / "report", baseline="se", command="python experiments/same_work.py x")
    text = md.read_text()
    assert md.name == "same_work.md"
    assert "## T" in text and "| `random` |" in text and "Paired differences against `se`" in text
    assert "(same_work_T.png)" in text and (tmp_path / "report" / "same_work_T.png").stat().st_size > 0
    assert "python experiments/same_work.py x" in text


def test_every_variant_is_a_learner_spec_and_a_bad_one_stops_the_sweep_first(sw, tmp_path):
    from torchpref.spec import SpecError

    for setting in sw.SETTINGS.values():
        for fields in sw.VARIANTS.values():
            spec = sw.variant_spec(setting, fields)
            assert (spec.num_batch, spec.samples) == (setting["batch_size"], setting["samples"])
    spec = sw.variant_spec(sw.SETTINGS["S2"], sw.VARIANTS["dpp_bw1"])
    assert (spec.method, spec.selector_options, spec.likelihood) == ("dpp", {"bandwidth": 1.0}, "paper")
    bad = {"se": {"objective": "information_gain", "likelihood": "paper"}}
    with pytest.raises(SpecError, match='objective="information_gain" needs likelihood="softmax"'):
        sw.sweep({"T": TINY}, bad, [0], tmp_path / "runs", workers=1, progress=False)
    assert not (tmp_path / "runs").exists()


def test_the_committed_runs_keep_their_config(sw):
    """A resumed sweep compares each run's config: every committed run's is the one recomputed today."""
    from pathlib import Path

    runs = sorted(
        (Path(__file__).parents[1] / "docs/results/reproduce/same-work/runs").glob("*/*/seed_*.json")
    )
    assert len(runs) == 360
    for path in runs:
        data = json.loads(path.read_text())
        setting, variant = path.parts[-3], path.parts[-2]
        assert (data["setting"], data["variant"]) == (setting, variant)
        assert data["config"] == sw.run_config(sw.SETTINGS[setting], sw.VARIANTS[variant]), path


def test_wilcoxon_helper_handles_ties(sw):
    assert sw.wilcoxon_p([0.0, 0.0, 0.0]) == 1.0
    assert math.isnan(sw.wilcoxon_p([]))
    p = sw.wilcoxon_p([0.1, 0.1, -0.1, 0.0, 0.2])
    assert 0 < p <= 1
    assert sw.wilcoxon_p([1, 2, 3, 4, 5, 6]) == pytest.approx(2 / 64)


def test_parse_seeds_and_variants(sw):
    assert sw.parse_seeds("3") == [0, 1, 2]
    assert sw.parse_seeds("3-5") == [3, 4, 5]
    assert sw.parse_seeds("4,0") == [0, 4]
    assert {"random", "se", "dpp", "dpp_ig", "se_sphere"} <= set(sw.VARIANTS)
    paper = {"objective": "volume_removal", "likelihood": "paper"}
    # recorded as the runs before the spec were: the selector (with its options) by keyword
    assert sw.recorded_learner(sw.VARIANTS["dpp_bw1"]) == {
        "selector": "Selector('dpp', bandwidth=1.0)",
        **paper,
    }
    assert sw.recorded_learner(sw.VARIANTS["dpp_ig"]) == {"selector": "dpp", "objective": "information_gain",
                                                          "likelihood": "softmax"}  # fmt: skip
    # the paper's variants name its configuration: the learner's defaults are information gain
    assert sw.VARIANTS["se"] == paper and sw.VARIANTS["random"] == {"method": "random", **paper}
