"""The learner spec: every rule raises one error naming its options, the spec round-trips, and the
spec a saved file carries rebuilds the same learner."""

import json
import subprocess
import sys

import pytest
import torch

from torchpref import QueryPool, SimulatedUser, envs
from torchpref.errors import UnsupportedError, ValidationError
from torchpref.learner import ActiveLearner, load_checkpoint, read_checkpoint
from torchpref.spec import FIELDS, OBJECTIVE_LIKELIHOODS, SYNTHESIS, LearnerSpec, SpecError, keyword


def flags(name, value):
    """How the command line words an option (as torchpref.cli.common.flag_words does)."""
    flag = "--" + name.replace("_", "-")
    return flag if value is None or value is True else f"{flag} {value}"


# (spec options, the message in keyword words, the same in flag words)
RULES = [
    (
        dict(objective="information_gain", likelihood="paper"),
        'objective="information_gain" needs likelihood="softmax" or likelihood="weak", '
        'not likelihood="paper": the paper\'s likelihood does not sum to 1 over the answers',
        "--objective information_gain needs --likelihood softmax or --likelihood weak, "
        "not --likelihood paper",
    ),
    (
        dict(objective="volume_removal", weak=True),
        'objective="volume_removal" has no form for tie answers (weak=True); '
        'use objective="information_gain"',
        "--objective volume_removal has no form for tie answers (--weak); use --objective information_gain",
    ),
    (
        dict(objective="volume_removal", likelihood="weak"),
        'objective="volume_removal" has no form for tie answers (likelihood="weak")',
        "--objective volume_removal has no form for tie answers (--likelihood weak)",
    ),
    (
        dict(weak=True, likelihood="softmax"),
        'weak=True answers need the weak likelihood, not likelihood="softmax"; leave likelihood out',
        "--weak answers need the weak likelihood, not --likelihood softmax; leave --likelihood out",
    ),
    (
        dict(weak=True, method="nonbatch"),
        'weak=True does not work with method="nonbatch"; choose a batch method',
        "--weak does not work with --method nonbatch",
    ),
    (
        dict(delta=0.5, likelihood="softmax"),
        'delta=0.5 is the tie threshold of likelihood="weak"; add that or leave delta out',
        "--delta 0.5 is the tie threshold of --likelihood weak",
    ),
    (dict(delta=0, weak=True), "delta must be a positive finite number, got 0", "--delta must be a positive"),
    (dict(beta=-1.0), "beta must be a positive finite number, got -1.0", "--beta must be a positive"),
    (
        dict(beta=2.0, prior="scaled"),
        'prior="scaled" infers the rationality; leave beta out',
        "--prior scaled infers the rationality; leave --beta out",
    ),
    (
        dict(likelihood="paper", prior="scaled"),
        'prior="scaled" infers the rationality, which likelihood="paper" cannot carry',
        "--prior scaled infers the rationality, which --likelihood paper cannot carry",
    ),
    (
        dict(beta=1.0, beta_prior=(3, 1)),
        "beta_prior is the prior of an inferred rationality; it does not go with beta=1.0",
        "--beta-prior is the prior of an inferred rationality; it does not go with --beta 1.0",
    ),
    (
        dict(prior="ball", beta_prior=(3, 1)),
        'beta_prior is the prior of an inferred rationality; it does not go with prior="ball"',
        "it does not go with --prior ball",
    ),
    (
        dict(likelihood="paper", beta_prior=(3, 1)),
        'beta_prior is the prior of an inferred rationality; it does not go with likelihood="paper"',
        "it does not go with --likelihood paper",
    ),
    (
        dict(beta_prior=(3,)),
        "beta_prior must be a pair of positive numbers (median, sigma), got 3",
        "--beta-prior must be a pair",
    ),
    (
        dict(method="nonbatch", batch_size=10),
        "the nonbatch method asks one query at a time; got batch_size=10",
        "the nonbatch method asks one query at a time; got --batch-size 10",
    ),
    (
        dict(synthesis="surrogate"),
        'synthesis="surrogate" is how the non-batch method searches for its query; '
        'it does not apply to method="successive_elimination"',
        "--synthesis surrogate is how the non-batch method searches for its query",
    ),
    (dict(method="nonbatch", synthesis="newton"), 'unknown synthesis="newton"', "unknown --synthesis newton"),
    (dict(batch_size=0), "batch_size must be positive, got 0", "--batch-size must be positive, got 0"),
    (dict(samples=2.5), "samples must be an integer, got 2.5", "--samples must be an integer"),
    (dict(prefilter=0), "prefilter must be positive, got 0", "--prefilter must be positive"),
    (
        dict(features="learned", method="nonbatch"),
        'features="learned" choose from the pool; method="nonbatch" is not supported',
        "--features learned choose from the pool; --method nonbatch is not supported",
    ),
    (
        dict(features="learned", scoring="two_stage"),
        'features="learned" score exactly; scoring="two_stage" is not supported',
        "--features learned score exactly; --scoring two_stage is not supported",
    ),
    (
        dict(features="neural"),
        "features must be one of task, learned",
        "--features must be one of",
    ),
    (dict(ensemble=0, features="learned"), "ensemble must be positive, got 0", "--ensemble must be positive"),
    (dict(scoring="fast"), 'unknown scoring="fast"; known: exact, two_stage', "unknown --scoring fast"),
    (dict(weak="yes"), "weak must be True or False, got yes", "--weak must be True or False"),
]


@pytest.mark.parametrize("options,words,in_flags", RULES, ids=[str(r[0]) for r in RULES])
def test_each_rule_raises_one_line_naming_its_options(options, words, in_flags):
    with pytest.raises(SpecError) as info:
        LearnerSpec(**options)
    err = info.value
    assert words in str(err) and "\n" not in str(err), str(err)
    assert in_flags in err.worded(flags), err.worded(flags)
    assert isinstance(err, ValidationError) and isinstance(err, UnsupportedError)
    assert set(err.terms) <= set(FIELDS)  # every option it names is one a caller can word


def test_the_study_and_the_pool_rules():
    with pytest.raises(SpecError, match='a study cannot use method="nonbatch"'):
        LearnerSpec(method="nonbatch").check_study()
    with pytest.raises(SpecError, match=r'likelihood="weak" is the model of .* offers with weak=True'):
        LearnerSpec(likelihood="weak").check_study()
    LearnerSpec(weak=True).check_study()
    with pytest.raises(SpecError, match='features="learned" re-simulate trajectories'):
        LearnerSpec(features="learned").check_pool(has_task=False)
    LearnerSpec().check_pool(has_task=False)


def test_a_spec_that_fits_every_rule_resolves_its_ties():
    spec = LearnerSpec(weak=True, delta=0.5, method="dpp", beta_prior=[2, 1])
    assert (spec.likelihood, spec.delta, spec.beta_prior, spec.num_batch) == ("weak", 0.5, (2.0, 1.0), 10)
    assert (
        spec.infers_beta and not LearnerSpec(beta=1).infers_beta and not LearnerSpec(prior="ball").infers_beta
    )
    assert LearnerSpec(method="nonbatch").num_batch == 1
    with pytest.raises(dataclasses_frozen_error()):
        spec.method = "greedy"


def dataclasses_frozen_error():
    import dataclasses

    return dataclasses.FrozenInstanceError


def test_round_trips_through_a_dict_and_json():
    spec = LearnerSpec(method="dpp", objective="volume_removal", beta=1.0, prior="ball", samples=200,
                       batch_size=5, allow_repeats=True, features="learned", ensemble=2)  # fmt: skip
    assert LearnerSpec.from_dict(spec.to_dict()) == spec
    assert LearnerSpec.from_json(spec.to_json()) == spec
    # the sampler's and selector's options are left out when None (a spec made before them)
    assert json.loads(spec.to_json())["beta"] == 1.0
    assert set(spec.to_dict()) == set(FIELDS) - {"sampler_options", "selector_options"}
    inferred = LearnerSpec(beta_prior=(3, 1.5))
    assert LearnerSpec.from_json(inferred.to_json()) == inferred  # the pair comes back as a tuple
    with pytest.raises(SpecError, match="unknown learner option 'selector'; known: method, "):
        LearnerSpec.from_dict({"selector": "dpp"})
    with pytest.raises(SpecError, match="a learner spec must be JSON"):
        LearnerSpec.from_json("{not json")
    with pytest.raises(SpecError, match="must be a mapping"):
        LearnerSpec.from_json("[1, 2]")


def test_from_settings_reads_a_runs_settings():
    from torchpref.experiment import run_settings

    spec = LearnerSpec.from_settings(run_settings(method="greedy", weak=True, queries=20))
    assert (spec.method, spec.likelihood, spec.delta) == ("greedy", "weak", None)  # the default delta
    assert LearnerSpec.from_settings(run_settings(weak=True, delta=0.5)).delta == 0.5


def test_the_objective_table_is_the_objectives_own():
    from torchpref.objectives import OBJECTIVES

    assert set(OBJECTIVE_LIKELIHOODS) == set(OBJECTIVES.names())
    for name, likelihoods in OBJECTIVE_LIKELIHOODS.items():
        assert tuple(OBJECTIVES.get(name).likelihoods) == likelihoods


def test_an_error_pickles_with_its_terms():
    import pickle

    with pytest.raises(SpecError) as info:
        LearnerSpec.from_dict({"method": "dpp", "weak": {"not": "a bool"}})
    again = pickle.loads(pickle.dumps(info.value))
    assert str(again) == str(info.value) and again.terms == info.value.terms
    assert again.worded(flags) == info.value.worded(flags)


def test_the_synthesis_names_are_the_optimisers():
    from torchpref.optim import GRADIENTS

    assert sorted(SYNTHESIS) == sorted(("auto", *GRADIENTS))


def test_a_nonbatch_learner_searches_as_its_spec_says_and_saves_it(tmp_path):
    task = envs.make("lds", dim=2)
    pool = QueryPool.sample(task, 40, seed=0)
    w_true = torch.tensor([1.0, 0.0])
    spec = LearnerSpec(method="nonbatch", synthesis="finite_difference", samples=30)
    learner = ActiveLearner(pool, **spec.learner_kwargs(), task=task, w_true=w_true)
    records = learner.run(SimulatedUser(w_true, seed=0), 2)
    assert records[-1].extra["synthesis"]["gradient"] == "finite_difference"
    learner.save(tmp_path / "n.safetensors")
    meta, _ = read_checkpoint(tmp_path / "n.safetensors")
    assert meta["config"]["synthesis"] == "finite_difference"
    assert LearnerSpec.from_config(meta["config"]).synthesis == "finite_difference"
    assert (
        load_checkpoint(tmp_path / "n.safetensors", pool, task=task).learner.synthesis == "finite_difference"
    )
    assert "synthesis" not in ActiveLearner(pool, selector="nonbatch", task=task).config()  # auto: as before


def test_keyword_words():
    assert keyword("objective", "volume_removal") == 'objective="volume_removal"'
    assert keyword("beta", 2.0) == "beta=2.0" and keyword("weak", True) == "weak=True"
    assert keyword("delta", None) == "delta"


def test_the_spec_module_imports_no_torch():
    code = "import sys, torchpref.spec; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


@pytest.fixture(scope="module")
def pool():
    return QueryPool.sample(envs.make("lds", dim=3), 60, seed=0)


@pytest.mark.parametrize(
    "spec",
    [
        LearnerSpec(batch_size=2, samples=40),
        LearnerSpec(method="dpp", objective="volume_removal", likelihood="paper", batch_size=2, samples=40,
                    allow_repeats=True),
        LearnerSpec(method="greedy", weak=True, delta=0.5, batch_size=2, samples=40, beta_prior=(2.0, 1.0),
                    scoring="two_stage", beta_scoring="joint"),
    ],
    ids=["default", "paper", "weak"],
)  # fmt: skip
def test_the_spec_a_saved_file_carries_rebuilds_the_same_learner(spec, pool, tmp_path):
    w_true = torch.tensor([1.0, 0.0, 0.0])
    learner = ActiveLearner(pool, **spec.learner_kwargs(), seed=3, w_true=w_true)
    user = SimulatedUser(w_true, kind="weak" if spec.weak else "softmax", seed=0)
    learner.run(user, 4)
    learner.save(tmp_path / "l.safetensors")
    meta, _ = read_checkpoint(tmp_path / "l.safetensors")
    carried = LearnerSpec.from_config(meta["config"])
    # what the learner resolved: its objective, likelihood, prior, beta (prior) and batch size
    resolved = dict(
        objective=learner.objective_name,
        likelihood=learner.likelihood,
        prior=learner.prior,
        beta=learner.beta,
        beta_prior=learner.beta_prior if learner.infers_beta else None,
        batch_size=learner.batch_size,
        weak=False,
    )  # fmt: skip  (ties: the weak likelihood)
    assert carried == LearnerSpec.from_dict({**spec.to_dict(), **resolved})
    rebuilt = ActiveLearner(pool, **carried.learner_kwargs(), seed=3, w_true=w_true)
    assert rebuilt.config() == learner.config()
    loaded = load_checkpoint(tmp_path / "l.safetensors", pool).learner
    assert loaded.config() == learner.config() and loaded.num_answered == 4


def test_a_saved_config_that_breaks_a_rule_is_refused():
    config = {
        "selector": {"name": "greedy", "prefilter": None, "options": {}}, "objective": "volume_removal",
        "likelihood": "weak", "beta": 1.0, "sampler": {"name": "adaptive_metropolis", "options": {}},
        "batch_size": 2, "num_samples": 40, "scoring": "exact", "allow_repeats": False,
    }  # fmt: skip
    with pytest.raises(SpecError, match='objective="volume_removal" has no form for tie answers'):
        LearnerSpec.from_config(config)


def test_the_study_config_takes_its_learner_from_the_spec():
    from torchpref.study.config import StudyConfig

    config = StudyConfig(
        task="lds", pool="/p", pool_identity={}, method="dpp", weak=True, delta=0.5, samples=50
    )
    assert config.learner_spec() == LearnerSpec(method="dpp", weak=True, delta=0.5, samples=50, batch_size=5)
    assert config.learner_options() == config.learner_spec().learner_kwargs()
    with pytest.raises(SpecError, match='a study cannot use method="nonbatch"'):
        StudyConfig(task="lds", pool="/p", pool_identity={}, method="nonbatch", batch_size=1)
