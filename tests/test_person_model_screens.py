"""The person-model grid's screens of what knowing beta is worth: their learners and their table."""

from __future__ import annotations

import json

import pytest

from torchpref.reproduce.person_model import applies, learner_options, learner_spec, unknown_name
from torchpref.reproduce.person_model_report import load_runs, summarise, write_report
from torchpref.spec import SpecError


def test_told_and_centred_learners_take_the_users_beta():
    assert learner_options("told_2", "agree85", 0.75) == {"beta": 1.5, "prior": "sphere"}
    # centred: the prior median in the pool's reference units, so that it lands on the true beta
    assert learner_options("centred_0.3", "agree70", 2.0, reference=4.0) == {"beta_prior": (0.5, 0.3)}
    weak = learner_options("centred_0.1", "weak", 1.0)
    assert weak["weak"] is True and weak["beta_prior"] == (1.0, 0.1)
    assert learner_spec("told_0.5", "agree70", 2.0).beta == 1.0
    assert applies("told_0.5", "agree70") and applies("centred_0.3", "weak")
    assert not applies("told_0.5", "oracle") and not applies("centred_0.3", "oracle")
    with pytest.raises(SpecError, match="needs the user's beta"):
        learner_options("told_2", "oracle", None)
    assert unknown_name(["lds4"], ["agree70"], ["told_0.5", "centred_0.3"]) is None
    assert "unknown learner 'told_x'" in unknown_name(["lds4"], ["agree70"], ["told_x"])


def _run(learner: str, seed: int, alignment: float) -> dict:
    return {
        "task": "lds4", "user": "agree70", "learner": learner, "seed": seed, "user_beta": 1.0,
        "queries": [50, 100], "alignment": [alignment - 0.1, alignment],
        "beta_mean": [None, None], "beta_interval": [None, None],
    }  # fmt: skip


def test_the_screens_are_paired_against_the_informed_learner(tmp_path):
    values = {"informed": (0.9, 0.8), "default": (0.7, 0.7)}
    values.update({"told_0.5": (0.85, 0.6), "centred_0.1": (0.9, 0.9)})
    for learner, per_seed in values.items():
        for seed, alignment in enumerate(per_seed):
            path = tmp_path / "runs" / "lds4" / "agree70" / learner / f"seed_{seed}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(_run(learner, seed, alignment)))
    (row,) = summarise(load_runs(tmp_path))["cells"]
    assert row["knowledge"] == ["centred_0.1", "told_0.5"]
    # per-seed differences (-0.05, -0.2) and (0.0, 0.1): mean and standard error
    assert row["told_0.5-informed@late"] == pytest.approx((-0.125, 0.075))
    assert row["centred_0.1-informed@late"] == pytest.approx((0.05, 0.05))
    table = write_report(tmp_path).splitlines()
    head = next(line for line in table if "told 0.5 − informed" in line)
    assert head.index("centred 0.1") < head.index("told 0.5")
    assert table[-1] == "| lds4 | agree70 | 0.850 ± 0.050 | -0.150 ± 0.050 | 0.050 ± 0.050 | -0.125 ± 0.075 |"
