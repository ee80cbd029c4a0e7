"""Population rounds that compute less (PopulationScoring): seeded, exact when they cover all, valid."""

from __future__ import annotations

import math

import pytest
import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.errors import ValidationError
from torchpref.objectives import InformationGain
from torchpref.population import PopulationScoring, ask_together
from torchpref.users import random_w_true

from .conftest import SHORT_SAMPLER  # the checks compare scoring paths, not the posterior

K, B_SIZE = 1500, 4  # shortlist B = 20 b = 80


@pytest.fixture(scope="module")
def pool():
    return QueryPool.sample(envs.make("lds", dim=3), K, seed=0)


def population(pool, P=3, device="cpu", **kw):
    options = dict(batch_size=B_SIZE, num_samples=100, device=device, sampler_options=SHORT_SAMPLER)
    options.update(kw)
    return [ActiveLearner(pool, seed=s, **options) for s in range(P)]


def run(learners, scoring, rounds=3):
    """The batches (indices, values) of ``rounds`` rounds of softmax users answering."""
    users = [SimulatedUser(random_w_true(3, seed=x.seed), beta=3.0, seed=x.seed) for x in learners]
    asked = []
    for _ in range(rounds):
        batches = ask_together(learners, scoring=scoring)
        for learner, user, batch in zip(learners, users, batches):
            values = [None if math.isnan(v) else v for v in batch.values.tolist()]  # the random batch's NaN
            asked.append((batch.indices.tolist(), values))
            learner.tell(batch.ids, user.answer(batch.psi))
    return asked


APPROXIMATE = [
    PopulationScoring(candidates=300),
    PopulationScoring(samples=40, candidates=200),
    PopulationScoring(candidates=600, coarse_samples=20, keep=100),
]


@pytest.mark.parametrize("scoring", APPROXIMATE, ids=lambda s: s.text)
def test_the_same_seeds_give_the_same_batches(pool, scoring):
    first = run(population(pool), scoring)
    assert first == run(population(pool), scoring)
    assert first == run(population(pool), scoring.text)  # the text form is the same setting
    assert first != run(population(pool), None)  # and it is not the exact path


@pytest.mark.parametrize(
    "scoring",
    [
        PopulationScoring(candidates=K),
        PopulationScoring(candidates=10 * K, samples=100),
        PopulationScoring(coarse_samples=100, keep=K),
    ],
    ids=lambda s: s.text,
)
def test_a_budget_that_covers_the_whole_pool_is_the_exact_path(pool, scoring):
    assert run(population(pool), scoring) == run(population(pool), None)


@pytest.mark.parametrize("scoring", APPROXIMATE, ids=lambda s: s.text)
def test_batches_are_b_distinct_queries_not_asked_before(pool, scoring):
    learners = population(pool, P=2)
    users = [SimulatedUser(random_w_true(3, seed=s), beta=3.0, seed=s) for s in range(2)]
    asked = [set(), set()]
    for _ in range(4):
        for k, (learner, user, batch) in enumerate(
            zip(learners, users, ask_together(learners, scoring=scoring))
        ):
            ids = batch.indices.tolist()
            assert len(ids) == B_SIZE and len(set(ids)) == B_SIZE
            assert not set(ids) & asked[k]
            asked[k] |= set(ids)
            if learner.num_answered:  # chosen batches carry finite objective values
                assert all(math.isfinite(v) for v in batch.values.tolist())
                drawn = learner.posterior().samples.shape[0]  # the posterior the batch was chosen by
                assert drawn == (100 if scoring.samples is None else scoring.samples)
            learner.tell(batch.ids, user.answer(batch.psi))


def test_an_approximate_batch_does_not_depend_on_the_others_in_the_round(pool):
    scoring = PopulationScoring(samples=40, candidates=200, coarse_samples=20, keep=100)
    together = run(population(pool, P=3), scoring)
    alone = [run(population(pool, P=3)[k : k + 1], scoring) for k in range(3)]
    for k in range(3):
        mine = together[k::3]
        assert [ids for ids, _ in mine] == [ids for ids, _ in alone[k]]
        for (_, mine_values), (_, alone_values) in zip(mine[1:], alone[k][1:]):
            assert mine_values == pytest.approx(alone_values, rel=1e-5, abs=1e-7)


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda: PopulationScoring(candidates=0), "candidates must be a positive integer"),
        (lambda: PopulationScoring(samples=2.5), "samples must be"),
        (lambda: PopulationScoring(coarse_samples=10), "coarse_samples and keep go together"),
        (lambda: PopulationScoring.from_text("candidate=100"), "expected 'exact'"),
        (lambda: PopulationScoring.from_text("candidates=-3"), "expected 'exact'"),
    ],
)
def test_bad_settings_raise_one_clear_line(make, words):
    with pytest.raises((ValidationError, TypeError)) as info:
        make()
    assert words in str(info.value) and "\n" not in str(info.value)


def test_a_budget_below_the_shortlist_is_refused(pool):
    learners = run_first_batch(pool)
    for scoring, name in [
        (PopulationScoring(candidates=50), "candidates"),
        (PopulationScoring(coarse_samples=10, keep=79), "keep"),
    ]:
        with pytest.raises(
            ValidationError, match=f"PopulationScoring.{name}=.* below the selector's shortlist B=80"
        ):
            ask_together(learners, scoring=scoring)
    with pytest.raises(ValidationError, match="must be a PopulationScoring"):
        ask_together(learners, scoring=3)


def run_first_batch(pool):
    learners = population(pool, P=2)
    for learner, batch in zip(learners, ask_together(learners)):
        learner.tell(batch.ids, torch.ones(B_SIZE, dtype=torch.long))
    return learners


def test_score_each_scores_each_participant_s_own_rows():
    g = torch.Generator().manual_seed(0)
    W = torch.nn.functional.normalize(torch.randn(3, 50, 4, generator=g), dim=-1)
    psis = [torch.randn(70, 4, generator=g) for _ in range(3)]
    objective = InformationGain(W, beta=2.0)
    got = objective.score_each(psis)
    assert got.shape == (3, 70)
    for p in range(3):
        assert torch.allclose(got[p], InformationGain(W[p], beta=2.0)(psis[p]), atol=1e-6)
    with pytest.raises(ValidationError, match="one \\[n, d\\] tensor per participant"):
        objective.score_each(psis[:2])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_the_approximate_path_runs_on_cuda(pool):
    scoring = PopulationScoring(samples=40, candidates=200, coarse_samples=20, keep=100)
    on_gpu = run(population(pool, device="cuda"), scoring)
    assert on_gpu == run(population(pool, device="cuda"), scoring)
    assert all(len(set(ids)) == B_SIZE for ids, _ in on_gpu)
