"""The spec's sampler and selector options: one rule; the learner passes them on, saves and resumes them."""

import inspect
import json

import pytest
import torch

from torchpref import QueryPool, SimulatedUser, envs
from torchpref.errors import UnsupportedError
from torchpref.learner import ActiveLearner, load_learner, make_learner
from torchpref.spec import LearnerSpec, SpecError
from torchpref.spec_options import SAMPLER_OPTIONS, SAMPLER_SET, SELECTOR_OPTIONS, SELECTOR_SET, PlainOptions


def flags(name, value):
    """How the command line words an option (as torchpref.cli.common.flag_words does)."""
    flag = "--" + name.replace("_", "-")
    return flag if value is None or value is True else f"{flag} {value}"


@pytest.fixture(scope="module")
def pool():
    return QueryPool.sample(envs.make("lds", dim=3), 60, seed=0)


def test_the_tables_are_the_constructors_own_keywords():
    from torchpref.posterior import SAMPLERS
    from torchpref.selectors import SELECTORS

    assert sorted(SAMPLER_OPTIONS) == SAMPLERS.names() and sorted(SELECTOR_OPTIONS) == SELECTORS.names()
    for name, own in SAMPLER_OPTIONS.items():
        params = [p for p in inspect.signature(SAMPLERS.get(name).__init__).parameters if p != "self"]
        assert list(own) == [p for p in params if p not in SAMPLER_SET], name
        assert set(SAMPLER_SET) <= set(params), name
    for name, own in SELECTOR_OPTIONS.items():
        params = inspect.signature(SELECTORS.get(name)).parameters
        keywords = [n for n, p in params.items() if p.kind is p.KEYWORD_ONLY]
        assert list(own) == [n for n in keywords if n not in SELECTOR_SET], name


@pytest.mark.parametrize(
    "options, words, in_flags",
    [
        (
            dict(sampler_options={"warmpu": 10}),
            "unknown sampler_options key 'warmpu' for sampler=\"adaptive_metropolis\"; valid: num_chains, "
            "warmup, warm_warmup, thin, min_draws, adapt_every, warm_start, eps, diagnostics",
            "unknown --sampler-options key 'warmpu' for --sampler adaptive_metropolis; valid: num_chains,",
        ),
        (
            dict(sampler="nuts", sampler_options="thin=10"),
            "unknown sampler_options key 'thin' for sampler=\"nuts\"; valid: warmup, target_accept,",
            "unknown --sampler-options key 'thin' for --sampler nuts; valid: warmup,",
        ),
        (
            dict(sampler_options={"prior": "ball"}),
            "sampler_options cannot set 'prior': the learner sets it from prior; set that instead",
            "--sampler-options cannot set 'prior': the learner sets it from --prior; set that instead",
        ),
        (
            dict(sampler_options={"beta_sigma": 2.0}),
            "sampler_options cannot set 'beta_sigma': the learner sets it from beta_prior; set that instead",
            "--sampler-options cannot set 'beta_sigma': the learner sets it from --beta-prior;",
        ),
        (
            dict(sampler_options={"dtype": "float64"}),
            "sampler_options cannot set 'dtype': the learner sets it itself",
            "--sampler-options cannot set 'dtype': the learner sets it itself",
        ),
        (
            dict(sampler_options={"warmup": [100]}),
            "sampler_options warmup must be a plain value (text, a number, true, false or None), got [100]",
            "--sampler-options warmup must be a plain value",
        ),
        (
            dict(sampler_options=[("warmup", 100)]),
            "sampler_options must be a mapping of keyword options (or text such as a=1,b=true), got",
            "--sampler-options must be a mapping of keyword options",
        ),
        (
            dict(method="dpp", selector_options={"sharpness": 2.0}),
            "unknown selector_options key 'sharpness' for method=\"dpp\"; valid: gamma, bandwidth, "
            "min_quality, tol",
            "unknown --selector-options key 'sharpness' for --method dpp; valid: gamma,",
        ),
        (
            dict(selector_options={"bandwidth": 1.0}),
            "unknown selector_options key 'bandwidth' for method=\"successive_elimination\"; valid: backend",
            "unknown --selector-options key 'bandwidth' for --method successive_elimination",
        ),
        (
            dict(method="dpp", selector_options={"prefilter": 40}),
            "selector_options cannot set 'prefilter': the learner sets it from prefilter; set that instead",
            "--selector-options cannot set 'prefilter': the learner sets it from --prefilter",
        ),
        (
            dict(method="nonbatch", selector_options={"gamma": 1.0}),
            'method="nonbatch" synthesises its queries, with no selector; leave selector_options out',
            "--method nonbatch synthesises its queries, with no selector; leave --selector-options out",
        ),
    ],
)
def test_each_options_rule_raises_one_line_naming_the_class_and_its_options(options, words, in_flags):
    with pytest.raises(SpecError) as caught:
        LearnerSpec(**options)
    message = str(caught.value)
    assert message.startswith(words) and "\n" not in message
    assert caught.value.worded(flags).startswith(in_flags)


def test_the_options_are_read_only_plain_and_round_trip():
    spec = LearnerSpec(method="dpp", sampler_options="warmup=100, thin=10", selector_options={"bandwidth": 1})
    assert spec.sampler_options == {"thin": 10, "warmup": 100} and isinstance(
        spec.sampler_options, PlainOptions
    )
    assert list(spec.sampler_options) == ["thin", "warmup"]  # sorted: one written form
    with pytest.raises(TypeError, match="read-only"):
        spec.sampler_options["thin"] = 3
    assert hash(spec) == hash(LearnerSpec(method="dpp", sampler_options={"warmup": 100, "thin": 10},
                                          selector_options="bandwidth=1"))  # fmt: skip
    data = json.loads(spec.to_json())
    assert data["sampler_options"] == {"thin": 10, "warmup": 100} and data["selector_options"] == {
        "bandwidth": 1
    }
    assert LearnerSpec.from_json(spec.to_json()) == spec and LearnerSpec.from_dict(spec.to_dict()) == spec
    assert spec.learner_kwargs()["sampler_options"] == {"thin": 10, "warmup": 100}
    assert "sampler_options" not in LearnerSpec().learner_kwargs()


def test_the_options_change_the_sampler_and_the_selector(pool):
    user = SimulatedUser(torch.tensor([1.0, 0.0, 0.0]), seed=0)
    base = dict(method="dpp", batch_size=5, samples=40)
    plain = make_learner(LearnerSpec(**base), pool, seed=1)
    tuned = make_learner(LearnerSpec(**base, sampler_options={"warmup": 40, "warm_warmup": 20, "thin": 4},
                                     selector_options={"bandwidth": 1.0}), pool, seed=1)  # fmt: skip
    assert (tuned.sampler.warmup, tuned.sampler.thin) == (40, 4) and tuned.selector.options == {
        "bandwidth": 1.0
    }
    first, second = plain.run(user, 10), tuned.run(SimulatedUser(torch.tensor([1.0, 0.0, 0.0]), seed=0), 10)
    # the first posterior (cold): warmup + thin * draws steps, the second warm-started
    assert first[0].diagnostics["steps"] != second[0].diagnostics["steps"]
    assert second[0].diagnostics["warmup"] == 40 and second[1].diagnostics["warmup"] == 20
    assert second[0].indices == first[0].indices  # the same random first batch
    # the learner's own spec carries them, and builds the same learner again
    assert tuned.spec().sampler_options == {"thin": 4, "warm_warmup": 20, "warmup": 40}
    assert tuned.spec().selector_options == {"bandwidth": 1.0} and plain.spec().sampler_options is None
    assert make_learner(tuned.spec(), pool, seed=1).config() == tuned.config()


def test_the_learner_checks_what_it_is_given_by_the_same_rule(pool):
    with pytest.raises(SpecError, match="unknown sampler_options key 'thin' for sampler=\"nuts\""):
        ActiveLearner(pool, sampler="nuts", sampler_options={"thin": 3})
    with pytest.raises(SpecError, match="cannot set 'prior'"):
        ActiveLearner(pool, sampler_options={"prior": "ball"})
    with pytest.raises(SpecError, match="unknown selector_options key 'gama' for selector=\"dpp\""):
        ActiveLearner(pool, selector="dpp", selector_options={"gama": 2.0})
    from torchpref.posterior import make_sampler
    from torchpref.selectors import Selector

    with pytest.raises(UnsupportedError, match="set them on the sampler instead"):
        ActiveLearner(pool, sampler=make_sampler("adaptive_metropolis", 3), sampler_options={"thin": 3})
    with pytest.raises(UnsupportedError, match="set it on the Selector instead"):
        ActiveLearner(pool, selector=Selector("dpp"), selector_options={"gamma": 2.0})


def test_a_saved_learner_resumes_with_its_options(pool, tmp_path):
    spec = LearnerSpec(method="dpp", batch_size=5, samples=40, sampler_options={"warmup": 40, "thin": 4},
                       selector_options={"gamma": 2.0})  # fmt: skip
    w_true = torch.tensor([1.0, 0.0, 0.0])
    whole = make_learner(spec, pool, seed=2, w_true=w_true)
    want = whole.run(SimulatedUser(w_true, seed=0), 15)[-1]
    part = make_learner(spec, pool, seed=2, w_true=w_true)
    user = SimulatedUser(w_true, seed=0)
    part.run(user, 10)
    part.save(tmp_path / "l.safetensors", user=user)
    loaded, saved_user, _ = load_learner(tmp_path / "l.safetensors", pool)
    assert (loaded.sampler.warmup, loaded.sampler.thin, loaded.selector.options) == (40, 4, {"gamma": 2.0})
    assert loaded.spec() == part.spec()
    last = loaded.run(saved_user, 15)[-1]
    assert (last.indices, last.w_hat) == (want.indices, want.w_hat)  # as if it never stopped


def test_a_neural_learner_takes_and_saves_them(pool, tmp_path):
    spec = LearnerSpec(features="learned", ensemble=2, feature_dim=2, batch_size=5, samples=40,
                       train="epochs=20", sampler_options={"warmup": 40, "thin": 4})  # fmt: skip
    learner = make_learner(spec, pool, seed=0)
    assert (learner.sampler.warmup, learner.sampler.thin) == (40, 4)
    made = learner.spec()
    assert made.sampler_options == {"thin": 4, "warmup": 40}
    learner.run(SimulatedUser(torch.tensor([1.0, 0.0, 0.0]), seed=0), 5)
    learner.save(tmp_path / "n.safetensors")
    loaded, _, _ = load_learner(tmp_path / "n.safetensors", pool)
    assert (loaded.sampler.warmup, loaded.sampler.thin) == (40, 4) and loaded.spec() == made
    # a learner without them saves no trace of them (files of before read the same)
    plain = make_learner(LearnerSpec(features="learned", ensemble=2), pool)
    assert "sampler_options" not in plain.saved_options and "sampler_options" not in plain.config()


def test_torchpref_run_takes_them_records_them_and_resumes_with_them(tmp_path, capsys):
    from torchpref.cli import main

    common = ["--pool-size", "60", "--batch-size", "5", "--samples", "40", "--holdout", "0", "--quiet"]
    given = [
        "--method",
        "dpp",
        "--sampler-options",
        "warmup=40,thin=4",
        "--selector-options",
        "bandwidth=1.0",
    ]
    save, out = tmp_path / "run.safetensors", tmp_path / "run.json"
    assert main(["run", *common, *given, "--queries", "5", "--save", str(save)]) == 0
    assert main(["run", "--resume", str(save), "--queries", "10", "--out", str(out), "--quiet"]) == 0
    config = json.loads(out.read_text())["config"]
    assert config["sampler_options"] == {"thin": 4, "warmup": 40} and config["selector_options"] == {
        "bandwidth": 1.0
    }
    whole = tmp_path / "whole.json"
    assert main(["run", *common, *given, "--queries", "10", "--out", str(whole)]) == 0
    want, got = json.loads(whole.read_text())["batches"], json.loads(out.read_text())["batches"]
    assert [(b["indices"], b["w_hat"]) for b in got] == [(b["indices"], b["w_hat"]) for b in want]
    assert got[0]["diagnostics"]["warmup"] == 40  # the first (cold) draw's warmup, as given
    capsys.readouterr()
    assert main(["run", "--resume", str(save), "--sampler-options", "warmup=50", "--queries", "10"]) == 2
    assert "--sampler-options" in capsys.readouterr().err
    assert main(["run", *common, "--sampler-options", "warmup", "--queries", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "argument --sampler-options: must be key=value pairs" in err and "\n" not in err


def test_torchpref_run_takes_beta_scoring_and_records_it_when_given(tmp_path):
    from torchpref.cli import main

    common = ["--pool-size", "60", "--batch-size", "5", "--samples", "40", "--holdout", "0", "--quiet"]
    joint, median = tmp_path / "joint.json", tmp_path / "median.json"
    assert main(["run", *common, "--queries", "10", "--beta-scoring", "joint", "--out", str(joint)]) == 0
    assert main(["run", *common, "--queries", "10", "--out", str(median)]) == 0
    assert json.loads(joint.read_text())["config"]["beta_scoring"] == "joint"
    assert "beta_scoring" not in json.loads(median.read_text())["config"]  # the default, as before the flag
    a, b = (json.loads(p.read_text())["batches"] for p in (joint, median))
    assert a[0]["indices"] == b[0]["indices"] and a[1]["objective"] != b[1]["objective"]


@pytest.mark.parametrize(
    ("sampler", "options"),
    [
        ("adaptive_metropolis", {"warmup": 20, "thin": 2}),
        # the chain keeps its first covariance as a tensor (its Cholesky factor), not a number
        ("adaptive_metropolis_chain", {"burn_in": 20, "thin": 2, "initial_cov": 1e-2}),
    ],
)
def test_learners_drawn_together_keep_their_own_sampler_options(pool, sampler, options):
    """A population's posteriors are drawn in groups of one sampler configuration, options included."""
    from torchpref.learner.batched import draw_posteriors

    def answered():
        made = []
        for own in ({k: v for k, v in options.items() if k != "initial_cov"}, options):
            spec = LearnerSpec(batch_size=5, samples=40, sampler=sampler, sampler_options=own)
            learner = make_learner(spec, pool, seed=1)
            batch = learner.ask()
            learner.tell(batch.ids, SimulatedUser(torch.tensor([1.0, 0.0, 0.0]), seed=0).answer(batch.psi))
            made.append(learner)
        return made

    together, alone = answered(), answered()
    draw_posteriors(together)
    for a, b in zip(together, alone):
        assert torch.equal(a.posterior().samples, b.posterior().samples)
        assert a.posterior().diagnostics["steps"] == b.posterior().diagnostics["steps"]


def test_a_study_config_holds_them_as_its_spec_and_study_create_takes_them(pool, tmp_path, capsys):
    from torchpref.cli import main
    from torchpref.study import StudyConfig
    from torchpref.study.study import seeded_learner

    base = dict(task="lds", pool="/p", pool_identity={}, method="dpp", samples=40)
    config = StudyConfig(**base, sampler_options={"diagnostics": False}, selector_options={"gamma": 2.0})
    spec = config.learner_spec()
    assert (spec.sampler_options, spec.selector_options) == ({"diagnostics": False}, {"gamma": 2.0})
    assert StudyConfig.from_json(config.to_json()) == config
    assert "sampler_options" not in json.loads(StudyConfig(**base).to_json())  # stored as before them
    learner = seeded_learner(config, pool, 1, "cpu")
    assert learner.sampler.diagnostics is False and learner.selector.options == {"gamma": 2.0}
    pool.save(tmp_path / "pool")
    code = main(["study", "create", str(tmp_path / "s"), "--task", "lds", "--pool", str(tmp_path / "pool"),
                 "--sampler-options", "thin=3,diagnostic=false", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and not (tmp_path / "s").exists()
    assert err.startswith(
        "error: unknown --sampler-options key 'diagnostic' for --sampler adaptive_metropolis; valid: "
        "num_chains,"
    )


def test_a_chain_sampler_given_a_number_for_its_first_covariance_saves_it(pool, tmp_path):
    spec = LearnerSpec(sampler="adaptive_metropolis_chain", batch_size=5, samples=10,
                       sampler_options={"initial_cov": 1e-3, "burn_in": 20, "thin": 2})  # fmt: skip
    learner = make_learner(spec, pool, seed=0)
    learner.run(SimulatedUser(torch.tensor([1.0, 0.0, 0.0]), seed=0), 5)
    learner.save(tmp_path / "c.safetensors")
    loaded = load_learner(tmp_path / "c.safetensors", pool)[0]
    assert torch.equal(loaded.sampler.initial_chol, learner.sampler.initial_chol)
    assert loaded.spec().sampler_options == {"burn_in": 20, "initial_cov": 1e-3, "thin": 2}
    loaded.save(tmp_path / "again.safetensors")  # and again, from the loaded one
    from torchpref.posterior import make_sampler

    matrix = make_sampler("adaptive_metropolis_chain", 3, initial_cov=2 * torch.eye(3))  # a tensor, not saved
    with pytest.raises(UnsupportedError, match="initial_cov of AdaptiveMetropolisChain is not a number"):
        ActiveLearner(pool, sampler=matrix).save(tmp_path / "no.safetensors")
