"""The learner takes its parts as objects as well as registry names, and checks them once."""

import functools

import pytest
import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.cli import build_parser, main
from torchpref.errors import TorchprefTypeError, UnknownNameError, UnsupportedError
from torchpref.likelihood import BradleyTerry, PaperApproximation
from torchpref.objectives import InformationGain, VolumeRemoval
from torchpref.posterior import AdaptiveMetropolis
from torchpref.selectors import SELECTORS, Selector
from torchpref.selectors.greedy import greedy_selection


@pytest.fixture(scope="module")
def pool():
    return QueryPool.sample(envs.make("lds", dim=3), 400, seed=0)


def records(pool, **parts):
    w = torch.tensor([0.6, -0.8, 0.0])
    learner = ActiveLearner(pool, batch_size=5, num_samples=100, w_true=w, seed=3, **parts)
    return [(r.indices, r.w_hat) for r in learner.run(SimulatedUser(w, seed=1), 15)]


def test_objects_and_names_give_the_same_run(pool):
    fixed = dict(selector="dpp", objective="volume_removal", sampler="adaptive_metropolis", beta=1.0)
    by_name = records(pool, **fixed)
    by_object = records(
        pool,
        selector=Selector("dpp"),
        objective=VolumeRemoval,
        sampler=AdaptiveMetropolis(3, PaperApproximation()),
    )
    assert by_object == by_name
    # a factory with options and a noise-model object
    partial = records(pool, selector="dpp", objective=functools.partial(VolumeRemoval, chunk=7), beta=1.0)
    assert partial == by_name


def test_an_inferred_beta_by_default_is_the_scaled_sampler_object(pool):
    # volume removal with an inferred beta scores under softmax: the paper's likelihood cannot
    # carry a rationality (its answer probabilities do not sum to 1)
    from torchpref.learner import DEFAULT_BETA_PRIOR
    from torchpref.likelihood import reference_beta

    by_default = records(pool, selector="dpp", objective="volume_removal")
    median, sigma = DEFAULT_BETA_PRIOR
    reference = reference_beta(pool.psi)
    sampler = AdaptiveMetropolis(
        3, BradleyTerry(), prior="scaled", beta_median=median * reference, beta_sigma=sigma
    )
    assert records(pool, selector="dpp", objective=VolumeRemoval, sampler=sampler) == by_default
    assert by_default != records(pool, selector="dpp", objective="volume_removal", beta=1.0)


def test_a_selector_carries_its_options_and_a_function_is_a_selector(pool):
    learner = ActiveLearner(pool, selector=Selector("dpp", prefilter=40, gamma=2.0), batch_size=5)
    assert learner.selector_name == "dpp" and learner.prefilter == 40
    assert learner.selector.options == {"gamma": 2.0}
    by_function = ActiveLearner(pool, selector=greedy_selection, batch_size=5, prefilter=30)
    assert by_function.selector_name == "greedy" and by_function.prefilter == 30
    assert records(pool, selector=greedy_selection) == records(pool, selector="greedy")


def test_the_noise_model_comes_from_a_given_sampler_or_a_given_model(pool):
    learner = ActiveLearner(pool, sampler=AdaptiveMetropolis(3, BradleyTerry(beta=2.0)))
    assert (learner.likelihood, learner.beta) == ("softmax", 2.0)
    learner = ActiveLearner(pool, likelihood=BradleyTerry(beta=3.0), sampler=AdaptiveMetropolis)
    assert learner.sampler.noise.name == "softmax" and learner.sampler.noise.beta == 3.0
    assert ActiveLearner(pool, objective=InformationGain).likelihood == "softmax"


def test_combinations_that_cannot_work_are_refused_where_the_learner_is_built(pool):
    with pytest.raises(UnsupportedError, match="one noise model serves the whole run"):
        ActiveLearner(pool, likelihood="softmax", sampler=AdaptiveMetropolis(3, PaperApproximation()))
    with pytest.raises(UnsupportedError, match='objective="information_gain" needs likelihood="softmax"'):
        ActiveLearner(pool, objective=InformationGain, sampler=AdaptiveMetropolis(3, PaperApproximation()))
    with pytest.raises(ValueError, match="the sampler has dim=4 but the pool's features have 3"):
        ActiveLearner(pool, sampler=AdaptiveMetropolis(4))
    with pytest.raises(UnsupportedError, match="set it on the Selector instead"):
        ActiveLearner(pool, selector=Selector("dpp"), prefilter=40)
    with pytest.raises(TorchprefTypeError, match="pass VolumeRemoval \\(the class\\)"):
        ActiveLearner(pool, objective=VolumeRemoval(torch.ones(5, 3) / 3**0.5))
    with pytest.raises(TorchprefTypeError, match="sampler must be a Sampler"):
        ActiveLearner(pool, sampler=3)
    with pytest.raises(UnknownNameError, match="unknown option\\(s\\) gama for selector 'dpp'"):
        Selector("dpp", gama=2.0)
    with pytest.raises(UnknownNameError, match="unknown selector 'fastest'"):
        ActiveLearner(pool, selector="fastest")


def test_the_command_line_takes_its_choices_from_the_registries(tmp_path, monkeypatch, capsys):
    # A selector registered by a user appears in --help and is accepted by --method.
    def first_b(psi, values, b, *, prefilter=None, generator=None):
        return torch.topk(values, b).indices

    SELECTORS.add("first_b", first_b)
    try:
        help_text = build_parser()._subparsers._group_actions[0].choices["run"].format_help()
        assert "first_b" in help_text
        monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path))
        argv = ["run", "--method", "first_b", "--pool-size", "300", "--queries", "20", "--samples", "100"]
        assert main([*argv, "--holdout", "0", "--quiet"]) == 0
        assert "first_b: 20 queries" in capsys.readouterr().out
    finally:
        del SELECTORS._entries["first_b"]
    # defaults are the learner's: the JSON config shows what the learner used
    out = tmp_path / "run.json"
    assert (
        main(
            ["run", "--pool-size", "300", "--queries", "20", "--samples", "100", "--quiet", "--out", str(out)]
        )
        == 0
    )
    import inspect
    import json

    config = json.loads(out.read_text())["config"]
    defaults = inspect.signature(ActiveLearner).parameters
    assert (
        config["method"] == defaults["selector"].default and config["sampler"] == defaults["sampler"].default
    )


def test_the_prior_goes_to_a_sampler_given_by_name_or_class_and_must_match_an_object(pool):
    from torchpref.posterior import NUTS

    assert ActiveLearner(pool).prior == "scaled"  # None, beta None: the rationality inferred
    assert ActiveLearner(pool, beta=1.0).prior == "ball"  # a fixed beta: the sampler's default
    learner = ActiveLearner(pool, prior="sphere")
    assert learner.prior == learner.sampler.prior == "sphere"
    assert ActiveLearner(pool, sampler=NUTS, prior="sphere").sampler.prior == "sphere"
    given = AdaptiveMetropolis(3, PaperApproximation(), prior="sphere")
    assert ActiveLearner(pool, sampler=given).prior == "sphere"
    assert ActiveLearner(pool, sampler=given, prior="sphere").sampler is given
    with pytest.raises(UnsupportedError, match='prior="ball" given beside AdaptiveMetropolis'):
        ActiveLearner(pool, sampler=given, prior="ball")
    with pytest.raises(UnknownNameError, match="unknown prior 'cube'; known: ball, scaled, sphere"):
        ActiveLearner(pool, sampler=given, prior="cube")
    # The learner's draws are the sphere sampler's draws.
    assert records(pool, prior="sphere", likelihood="paper") == records(pool, sampler=given)
    assert records(pool, prior="sphere") != records(pool)
