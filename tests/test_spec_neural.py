"""The learner spec of learned features: its own options, their rules once, and every caller using them.

torchpref run's flags, a study's config and the spec name the options alike; each rule raises
one error that the command line words in flags.
"""

import dataclasses
import json

import pytest

from torchpref.errors import UnsupportedError, ValidationError
from torchpref.spec import FIELDS, LEARNED_OPTIONS, TRAIN_OPTIONS, LearnerSpec, SpecError, check_train

# (spec options, the message in keyword words, the same in flag words)
RULES = [
    (
        dict(train="legacy"),
        'train="legacy" is an option of learned features; add features="learned" or leave train out',
        "--train legacy is an option of learned features; add --features learned or leave --train out",
    ),
    (
        dict(disagreement=False),
        "disagreement=False is an option of learned features",
        "--no-disagreement is an option of learned features; add --features learned or leave "
        "--disagreement out",
    ),
    (
        dict(features="learned", disagreement=True, likelihood="paper"),
        "disagreement=True adds the ensemble's disagreement term to information gain under "
        'likelihood="softmax"; it does not go with likelihood="paper"',
        "--disagreement adds the ensemble's disagreement term to information gain under --likelihood "
        "softmax; it does not go with --likelihood paper",
    ),
    (
        dict(features="learned", disagreement=True, objective="volume_removal"),
        'disagreement=True adds the ensemble\'s disagreement term to objective="information_gain"; '
        'it does not go with objective="volume_removal"',
        "--disagreement adds the ensemble's disagreement term to --objective information_gain; it does "
        "not go with --objective volume_removal",
    ),
    (
        dict(features="learned", beta_prior=(1.0, 0.5)),
        "features=\"learned\" fix the rationality (each member's head carries the person's scale); "
        "beta_prior=[1.0, 0.5] is about an inferred one, leave it out",
        "--features learned fix the rationality (each member's head carries the person's scale); "
        "--beta-prior 1.0,0.5 is about an inferred one, leave it out",
    ),
    (
        dict(features="residual", prior="scaled"),
        'prior="scaled" is about an inferred one',
        "--features residual fix the rationality (each member's head carries the person's scale); "
        "--prior scaled is about an inferred one, leave it out",
    ),
    (
        dict(features="learned", beta_scoring="joint"),
        'beta_scoring="joint" is about an inferred one',
        "--beta-scoring joint is about an inferred one",
    ),
    (
        dict(features="learned", train="epoch=3"),
        "unknown train option 'epoch'; known: epochs, lr,",
        "unknown --train option 'epoch'; known: epochs, lr,",
    ),
    (
        dict(features="learned", train="epochs=-3"),
        "train option epochs must be a whole number, 0 or more, got -3",
        "--train option epochs must be a whole number, 0 or more, got -3",
    ),
    (
        dict(features="learned", train="bootstrap=2"),
        "train option bootstrap must be true or false, got 2",
        "--train option bootstrap must be true or false, got 2",
    ),
    (
        dict(features="learned", feature_net_options="hidden"),
        "feature_net_options must be key=value pairs separated by commas (each key once), got 'hidden'",
        "--feature-net-options must be key=value pairs separated by commas (each key once), got 'hidden'",
    ),
    (
        dict(features="learned", bayesian_head="yes"),
        "bayesian_head must be True or False, got yes",
        "--bayesian-head must be True or False, got yes",
    ),
]


def cli_words(name, value):
    """How torchpref run words an option (torchpref.cli.common.flag_words)."""
    from argparse import Namespace

    from torchpref.cli.common import flag_words

    return flag_words(Namespace(likelihood=None, weak=False))(name, value)


@pytest.mark.parametrize("options, words, in_flags", RULES)
def test_each_rule_of_learned_features_raises_one_line_naming_its_options(options, words, in_flags):
    from torchpref.cli.common import flag

    with pytest.raises(SpecError) as err:
        LearnerSpec(**options)
    assert "\n" not in str(err.value)
    assert words in str(err.value)
    assert in_flags in err.value.worded(cli_words, flag)


def test_the_learned_options_are_fields_defaulting_to_none_and_round_trip():
    spec = LearnerSpec(
        features="residual", ensemble=2, train=" legacy, holdout=0, epochs=30", disagreement=False,
        bayesian_head=False, feature_net_options="layers=1,hidden=8",
    )  # fmt: skip
    assert set(LEARNED_OPTIONS) <= set(FIELDS)
    assert all(getattr(LearnerSpec(), name) is None for name in LEARNED_OPTIONS)
    # the texts in their one written form, so equal recipes compare equal
    assert spec.train == "legacy,epochs=30,holdout=0.0"
    assert spec.feature_net_options == "hidden=8,layers=1"
    assert LearnerSpec.from_json(spec.to_json()) == spec
    assert LearnerSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    assert hash(spec) == hash(LearnerSpec.from_json(spec.to_json()))
    assert not spec.infers_beta  # learned features fix it


def test_the_train_options_are_train_configs_fields():
    from torchpref.features.training import TrainConfig

    fields = {f.name: f.type for f in dataclasses.fields(TrainConfig)}
    assert fields == {name: kind.__name__ for name, kind in TRAIN_OPTIONS.items()}
    assert TrainConfig.from_text(TrainConfig.legacy().text()) == TrainConfig.legacy()
    assert TrainConfig().text() is None
    assert check_train(TrainConfig(epochs=40, shared_folds=False).text()) == "epochs=40,shared_folds=false"


def test_the_spec_makes_the_learned_features_it_names():
    from torchpref.features import Learned, Residual
    from torchpref.features.training import TrainConfig

    spec = LearnerSpec(
        features="residual", ensemble=2, train="legacy,epochs=30", disagreement=False, bayesian_head=False,
        feature_net_options="hidden=8,layers=1",
    )  # fmt: skip
    made = spec.features_object()
    assert made == Residual(
        ensemble=2, train=dataclasses.replace(TrainConfig.legacy(), epochs=30), disagreement=False,
        bayesian_head=False, net_options={"hidden": 8, "layers": 1},
    )  # fmt: skip
    # options left None are the kind's defaults
    assert LearnerSpec(features="learned").features_object() == Learned()
    assert LearnerSpec(features="residual").features_object() == Residual()


def test_the_run_settings_record_a_learned_option_only_when_given():
    from torchpref.experiment import SETTINGS, learner_spec, recorded, run_settings

    assert all(name in SETTINGS and SETTINGS[name] is None for name in LEARNED_OPTIONS)
    settings = run_settings(features="learned", train="epochs=20")
    left_out = {"feature_net_options", "disagreement", "bayesian_head", "beta_scoring", "sampler_options",
                "selector_options"}  # fmt: skip
    assert set(recorded(settings)) == set(SETTINGS) - left_out
    assert learner_spec(settings).train == "epochs=20"
    assert learner_spec(recorded(run_settings())) == LearnerSpec(feature_dim=4)  # the flag's default


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--train", "legacy"], "error: --train legacy is an option of learned features; add --features"),
        (
            ["--features", "learned", "--likelihood", "paper", "--disagreement"],
            "error: --disagreement adds the ensemble's disagreement term to information gain under "
            "--likelihood softmax; it does not go with --likelihood paper",
        ),
        (
            ["--features", "learned", "--beta-scoring", "joint"],
            "error: --features learned fix the rationality (each member's head carries the person's scale); "
            "--beta-scoring joint is about an inferred one, leave it out",
        ),
        (
            ["--features", "learned", "--beta-prior", "1,1"],
            "error: --features learned fix the rationality (each member's head carries the person's scale); "
            "--beta-prior 1.0,1.0 is about an inferred one, leave it out",
        ),
    ],
)
def test_torchpref_run_words_the_rules_in_its_flags(flags, message, capsys):
    from torchpref.cli import main

    assert main(["run", *flags, "--pool-size", "50", "--queries", "4", "--batch-size", "2", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(message) and "\n" not in err


def test_the_study_config_holds_the_learned_options_as_its_spec():
    from torchpref.study import StudyConfig

    base = dict(task="lds", pool="/p", pool_identity={}, features="residual", ensemble=2)
    config = StudyConfig(**base, train="legacy", bayesian_head=False, disagreement=False)
    spec = config.learner_spec()
    assert (spec.features, spec.ensemble, spec.train, spec.bayesian_head, spec.disagreement) == (
        "residual", 2, "legacy", False, False,
    )  # fmt: skip
    assert StudyConfig.from_json(config.to_json()) == config
    # a study stored before the options existed reads them as their defaults
    stored = {k: v for k, v in json.loads(config.to_json()).items() if k not in LEARNED_OPTIONS}
    assert StudyConfig.from_json(json.dumps(stored)).learner_spec() == dataclasses.replace(
        spec, train=None, bayesian_head=None, disagreement=None
    )
    with pytest.raises(SpecError, match="train=.legacy. is an option of learned features"):
        StudyConfig(**{**base, "features": "task"}, train="legacy")


def test_study_create_words_the_rules_in_its_flags(tmp_path, capsys):
    from torchpref import QueryPool, envs
    from torchpref.cli import main

    pool = QueryPool.sample(envs.make("lds", dim=2), 30, seed=0)
    pool.save(tmp_path / "pool")
    code = main(["study", "create", str(tmp_path / "s"), "--task", "lds", "--pool", str(tmp_path / "pool"),
                 "--no-bayesian-head", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err
    assert err == (
        "error: --no-bayesian-head is an option of learned features; add --features learned or leave "
        "--bayesian-head out"
    )
    assert not (tmp_path / "s").exists()


def test_the_neural_learners_own_checks_are_the_spec_rules():
    from torchpref import ActiveLearner, QueryPool, envs
    from torchpref.features import Learned

    pool = QueryPool.sample(envs.make("lds", dim=2), 30, seed=0)
    with pytest.raises(UnsupportedError, match="disagreement term to information gain under"):
        ActiveLearner(pool, features=Learned(disagreement=True), objective="volume_removal")
    with pytest.raises(SpecError, match="beta_prior=.1.0, 2.0. is about an inferred one"):
        ActiveLearner(pool, features="learned", beta_prior=(1.0, 2.0))
    with pytest.raises(ValidationError, match="synthesis=.autograd. is how the non-batch method searches"):
        ActiveLearner(pool, features="learned", synthesis="autograd")


def test_a_run_of_residual_features_takes_and_records_their_own_default_dim():
    """``torchpref run --features residual`` learns Residual()'s one output, and says so in its config."""
    from torchpref.experiment import learner_spec, recorded, run_settings
    from torchpref.features import Learned, Residual

    for kind, made in (("residual", Residual()), ("learned", Learned())):
        settings = run_settings(features=kind)
        assert learner_spec(settings).features_object().feature_dim == made.feature_dim
        assert recorded(settings)["feature_dim"] == made.feature_dim
    assert (Residual().feature_dim, Learned().feature_dim) == (1, 4)
    assert recorded(run_settings(features="residual", feature_dim=2))["feature_dim"] == 2


def test_the_neural_learner_takes_the_kinds_default_dim_too():
    from torchpref import QueryPool, envs
    from torchpref.learner.neural import NeuralActiveLearner

    task = envs.make("lds", dim=2)
    pool = QueryPool.sample(task, 30, seed=0)
    sizes = dict(ensemble=1, num_samples=20, batch_size=2)
    assert NeuralActiveLearner(pool, task, **sizes).feature_dim == 4
    assert NeuralActiveLearner(pool, task, residual=True, **sizes).feature_dim == 1
