"""Learners asked together: the same queries per participant as alone, in one batched computation."""

from __future__ import annotations

import pytest
import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.errors import ValidationError
from torchpref.population import ask_together, draw_posteriors, score_together
from torchpref.users import random_w_true

from .conftest import SHORT_SAMPLER  # the checks compare two paths, not the posterior


@pytest.fixture(scope="module")
def pool():
    return QueryPool.sample(envs.make("lds", dim=3), 400, seed=0)


def people(pool, P, **kw):
    options = dict(batch_size=3, num_samples=120, sampler_options=SHORT_SAMPLER)
    options.update(kw)
    return [ActiveLearner(pool, seed=s, **options) for s in range(P)]


def users(P, dim=3, kind="softmax"):
    return [SimulatedUser(random_w_true(dim, seed=s), kind=kind, beta=3.0, seed=s) for s in range(P)]


def run(learners, people_users, rounds, together):
    asked = [[] for _ in learners]
    for _ in range(rounds):
        batches = ask_together(learners) if together else [learner.ask() for learner in learners]
        for k, (learner, user, batch) in enumerate(zip(learners, people_users, batches)):
            asked[k].append(batch.indices.tolist())
            learner.tell(batch.ids, user.answer(batch.psi))
    return asked


@pytest.mark.parametrize("selector", ["successive_elimination", "greedy", "dpp"])
def test_each_participant_gets_the_queries_it_would_get_alone(pool, selector):
    P = 3  # participants batched together: any difference from asking alone is a bug
    together = people(pool, P, selector=selector)
    alone = people(pool, P, selector=selector)
    got = run(together, users(P), 3, together=True)
    want = run(alone, users(P), 3, together=False)
    assert got == want
    for a, b in zip(together, alone):
        assert torch.allclose(a.posterior().samples, b.posterior().samples, atol=1e-5)


def test_the_population_path_is_the_single_learner_path(pool):
    # ask() is ask_together([self]): the same learner state asked either way gives the same batch
    a, b = people(pool, 1)[0], people(pool, 1)[0]
    user_a, user_b = users(1)[0], users(1)[0]
    for _ in range(3):
        x, (y,) = a.ask(), ask_together([b])
        assert torch.equal(x.indices, y.indices)
        torch.testing.assert_close(x.values, y.values, rtol=0, atol=0, equal_nan=True)
        a.tell(x.ids, user_a.answer(x.psi))
        b.tell(y.ids, user_b.answer(y.psi))


def test_mixed_configurations_are_grouped_and_still_exact(pool):
    configs = [
        dict(),
        dict(objective="volume_removal", likelihood="paper"),
        dict(scoring="two_stage"),
        dict(),
    ]
    options = dict(batch_size=3, num_samples=120, sampler_options=SHORT_SAMPLER)
    mixed = [ActiveLearner(pool, seed=s, **options, **c) for s, c in enumerate(configs)]
    alone = [ActiveLearner(pool, seed=s, **options, **c) for s, c in enumerate(configs)]
    assert run(mixed, users(4), 3, together=True) == run(alone, users(4), 3, together=False)


def test_scores_together_match_scores_alone(pool):
    learners = people(pool, 3)
    run(learners, users(3), 2, together=True)
    draw_posteriors(learners)
    together = score_together(learners)
    for learner, values in zip(learners, together):
        assert torch.allclose(values, learner.score(), atol=1e-6)


def test_clear_errors(pool):
    learners = people(pool, 2)
    with pytest.raises(ValidationError, match="2 learners but 1 batch sizes"):
        ask_together(learners, [3])
    with pytest.raises(ValidationError, match="larger than the queries left"):
        ask_together(learners, [3, 401])
    assert ask_together([]) == []
