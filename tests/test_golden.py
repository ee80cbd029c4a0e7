"""Behaviour unchanged while code moves: today's outputs against the golden files in tests/golden/.

Each golden file was written by ``python -m tests.golden.cases`` (which says what is stripped
before comparing: wall times, the commit and temporary paths). A deliberate change of behaviour
regenerates them with that command and says so in its commit.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from .golden import cases

GOLDEN = cases.HERE


def test_the_suite_runs_the_kernels_the_golden_files_were_written_with():
    # where this fails, every byte-for-byte comparison below may fail in the last digits alone
    assert torch.backends.cpu.get_cpu_capability() == cases.CAPABILITY, "set ATEN_CPU_CAPABILITY=avx2"


def golden(name: str) -> str:
    return (GOLDEN / name).read_text()


@pytest.mark.parametrize("name", list(cases.RUNS))
def test_run_json_is_byte_identical(name, tmp_path):
    text, save = cases.run_case(name, tmp_path)
    assert text == golden(f"{name}.json"), f"torchpref run {name}: the --out JSON changed"
    if name in cases.SAVES:
        fixture = GOLDEN / cases.SAVES[name]
        # the same tensors bit for bit, and the same JSON (without wall times and paths)
        want, got = cases.file_tensors(fixture), cases.file_tensors(save)
        assert sorted(got) == sorted(want)
        for key in want:
            assert got[key].dtype == want[key].dtype and torch.equal(got[key], want[key]), key
        assert cases.dumps(cases.file_meta(save)) == golden(cases.SAVES[name] + ".json")


def test_population_batch_is_byte_identical():
    assert cases.population_case() == golden("population.json")


def lds_pool():
    from torchpref import QueryPool, envs

    return QueryPool.sample(envs.make("lds", dim=4), 300, seed=0)


def test_the_saved_active_learner_loads():
    from torchpref import ActiveLearner

    learner = ActiveLearner.load(GOLDEN / cases.SAVES["run_successive_elimination"], lds_pool())
    assert learner.num_answered == 10
    runs = json.loads(golden("run_successive_elimination.json"))["batches"]
    assert learner.w_hat().tolist() == runs[-1]["w_hat"]
    asked = set(sum((b["indices"] for b in runs), []))
    batch = learner.ask()
    assert len(batch) == 5 and not asked & set(batch.indices.tolist())


def test_the_saved_neural_learner_loads():
    from torchpref.learner.neural import NeuralActiveLearner

    pool = lds_pool()
    learner = NeuralActiveLearner.load(GOLDEN / cases.SAVES["run_learned"], pool)
    assert learner.num_answered == 10
    runs = json.loads(golden("run_learned.json"))["batches"]
    asked = set(sum((b["indices"] for b in runs), []))
    batch = learner.ask()
    assert len(batch) == 5 and not asked & set(batch.indices.tolist())


@pytest.mark.parametrize("name", list(cases.SAVES))
def test_the_cli_resumes_a_golden_file(name, tmp_path, monkeypatch):
    """--resume of the kept file continues the run as the saved flags say (the CLI reads its format)."""
    from torchpref.cli import main

    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    saved = tmp_path / "learner.safetensors"
    shutil.copyfile(GOLDEN / cases.SAVES[name], saved)
    out = tmp_path / "more.json"
    assert main(["run", "--resume", str(saved), "--queries", "15", "--quiet", "--out", str(out)]) == 0
    batches = json.loads(out.read_text())["batches"]
    first = json.loads(golden(f"{name}.json"))["batches"]
    assert [b["queries"] for b in batches] == [5, 10, 15]
    # the saved batches come back as they were, wall times aside
    assert cases.strip(batches[:2]) == first
