import math

import pytest
import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs


@pytest.fixture(scope="module")
def pool():
    return QueryPool.sample(envs.make("lds", dim=3), 600, seed=0)


def learner(pool, **kw):
    kw.setdefault("num_samples", 200)
    kw.setdefault("batch_size", 5)
    return ActiveLearner(pool, **kw)


def test_first_batch_is_random_then_active(pool):
    lrn = learner(pool, selector="greedy", seed=1)
    first = lrn.ask()
    assert torch.isnan(first.values).all()
    lrn.tell(first.ids, torch.ones(5, dtype=torch.long))
    second = lrn.ask()
    scores = lrn.score()
    # greedy: the top values among queries not asked before
    scores[first.indices] = -math.inf
    assert set(second.indices.tolist()) == set(torch.topk(scores, 5).indices.tolist())
    torch.testing.assert_close(second.values, scores[second.indices])


def test_pending_queries_are_never_handed_out_twice(pool):
    lrn = learner(pool, selector="successive_elimination", seed=2)
    a = lrn.ask()
    lrn.tell(a.ids, torch.ones(5, dtype=torch.long))
    b = lrn.ask()
    c = lrn.ask()  # b still awaits its answers
    assert not set(b.indices.tolist()) & set(c.indices.tolist())
    assert not set(a.indices.tolist()) & (set(b.indices.tolist()) | set(c.indices.tolist()))
    assert lrn.num_pending == 10


def test_tell_accepts_part_of_a_batch_in_any_order(pool):
    lrn = learner(pool, seed=3)
    batch = lrn.ask()
    lrn.tell(batch.ids[[4, 1]], [1, -1])
    assert lrn.num_answered == 2 and lrn.num_pending == 3
    psi, answers = lrn.data()
    torch.testing.assert_close(psi, batch.psi[[4, 1]])
    assert answers.tolist() == [1, -1]
    lrn.tell(batch.ids[[0, 3, 2]], [1, 1, -1])
    assert lrn.num_pending == 0
    with pytest.raises(ValueError, match="not awaiting answers"):
        lrn.tell(batch.ids[:1], [1])
    with pytest.raises(ValueError, match="answers must be in"):
        lrn.tell(lrn.ask().ids[:1], [0])


def test_posterior_is_resampled_only_after_new_answers(pool):
    lrn = learner(pool, seed=4)
    batch = lrn.ask()
    s1 = lrn.posterior()
    assert lrn.posterior() is s1
    lrn.tell(batch.ids[:1], [1])
    assert lrn.posterior() is not s1


def test_asked_queries_are_excluded_unless_repeats_are_allowed(pool):
    small = QueryPool.sample(envs.make("lds", dim=2), 12, seed=0)
    lrn = learner(small, selector="greedy", batch_size=4, seed=0)
    seen = []
    for _ in range(3):
        batch = lrn.ask()
        seen += batch.indices.tolist()
        lrn.tell(batch.ids, torch.ones(4, dtype=torch.long))
    assert sorted(seen) == list(range(12))
    with pytest.raises(ValueError, match="larger than the queries left in the pool"):
        lrn.ask()
    rep = learner(small, selector="greedy", batch_size=4, seed=0, allow_repeats=True)
    for _ in range(4):
        batch = rep.ask()
        rep.tell(batch.ids, torch.ones(4, dtype=torch.long))
    assert rep.num_answered == 16


def test_same_seed_same_queries_and_numbers(pool):
    user_w = torch.tensor([0.3, -0.5, 0.8])

    def go(seed):
        user = SimulatedUser(user_w, seed=11)
        lrn = learner(pool, selector="medoids", seed=seed, w_true=user.w_true)
        return lrn.run(user, 15)

    a, b, c = go(0), go(0), go(1)
    assert [r.indices for r in a] == [r.indices for r in b]
    assert [r.w_hat for r in a] == [r.w_hat for r in b]
    assert [r.indices for r in a] != [r.indices for r in c]


def test_records_carry_what_the_issue_names(pool):
    user = SimulatedUser(torch.tensor([0.3, -0.5, 0.8]), kind="oracle")
    holdout = QueryPool.sample(envs.make("lds", dim=3), 200, seed=99).psi
    lrn = learner(pool, selector="dpp", w_true=user.w_true, holdout=holdout, seed=0)
    records = lrn.run(user, 20)
    assert [r.queries for r in records] == [5, 10, 15, 20]
    first, last = records[0], records[-1]
    assert first.select_seconds == 0.0 and all(math.isnan(v) for v in first.objective)
    assert last.select_seconds > 0 and all(math.isfinite(v) for v in last.objective)
    assert len(last.indices) == 5 and set(last.answers) <= {-1, 1}
    assert last.sample_seconds > 0 and "acceptance_rate" in last.diagnostics
    assert -1 <= last.alignment <= 1 and 0 <= last.holdout_accuracy <= 1
    w_hat = torch.tensor(last.w_hat)
    assert last.alignment == pytest.approx(float(w_hat @ user.w_true / w_hat.norm()), abs=1e-6)
    expected = float(((holdout @ user.w_true >= 0) == (holdout @ w_hat >= 0)).float().mean())
    assert last.holdout_accuracy == pytest.approx(expected)


@pytest.mark.parametrize(
    "method", ["random", "greedy", "medoids", "boundary_medoids", "successive_elimination", "dpp"]
)
def test_every_method_learns_lds_with_an_oracle(pool, method):
    user = SimulatedUser(torch.tensor([0.6, -0.64, 0.48]), kind="oracle")
    lrn = learner(pool, selector=method, w_true=user.w_true, seed=0, batch_size=10)
    records = lrn.run(user, 40)
    assert records[-1].alignment > 0.9


def test_information_gain_and_softmax_likelihood_run(pool):
    user = SimulatedUser(torch.tensor([0.6, -0.64, 0.48]), kind="oracle")
    lrn = learner(
        pool,
        objective="information_gain",
        likelihood="softmax",
        beta=5.0,
        w_true=user.w_true,
        seed=0,
        batch_size=10,
    )
    assert lrn.run(user, 30)[-1].alignment > 0.85


def test_two_stage_scoring_runs(pool):
    user = SimulatedUser(torch.tensor([0.6, -0.64, 0.48]), kind="oracle")
    lrn = learner(pool, scoring="two_stage", w_true=user.w_true, seed=0, batch_size=10)
    assert lrn.run(user, 30)[-1].alignment > 0.85


def test_bad_configuration_is_named(pool):
    with pytest.raises(ValueError, match="unknown selector 'best'"):
        learner(pool, selector="best")
    with pytest.raises(ValueError, match="unknown objective 'entropy'"):
        learner(pool, objective="entropy")
    with pytest.raises(ValueError, match="unknown sampler 'gibbs'"):
        learner(pool, sampler="gibbs")
    with pytest.raises(ValueError, match="unknown likelihood 'probit'"):
        learner(pool, likelihood="probit")
    with pytest.raises(ValueError, match=r"batch size b=700 is larger than the pool \(600 queries\)"):
        learner(pool, batch_size=700)
    with pytest.raises(ValueError, match="w_true has 2 entries but the pool's features have 3"):
        learner(pool, w_true=torch.ones(2))
    with pytest.raises(ValueError, match="all zeros"):
        learner(pool, w_true=torch.zeros(3))
    with pytest.raises(ValueError, match="num_samples must be a positive integer"):
        learner(pool, num_samples=0)
    lrn = learner(pool)
    with pytest.raises(ValueError, match="num_queries 12 is not a multiple of batch_size 5"):
        lrn.run(SimulatedUser(torch.ones(3)), 12)


def test_the_objective_and_the_likelihood_follow_each_other_unless_given(pool):
    # One noise model per run: the sampler and the objective share it.
    default = learner(pool)
    assert (default.objective_name, default.likelihood) == ("information_gain", "softmax")
    assert default.sampler.noise.name == "softmax"
    paper = learner(pool, likelihood="paper")  # the paper's configuration
    assert (paper.objective_name, paper.sampler.noise.name) == ("volume_removal", "paper")
    # an inferred beta needs a normalised likelihood; a fixed one follows the objective
    assert learner(pool, objective="volume_removal").likelihood == "softmax"
    assert learner(pool, objective="volume_removal", beta=1.0).likelihood == "paper"
    assert learner(pool, objective="volume_removal", likelihood="softmax").likelihood == "softmax"
    assert learner(pool, objective="information_gain").likelihood == "softmax"
    with pytest.raises(ValueError, match='objective="information_gain" needs likelihood="softmax"'):
        learner(pool, objective="information_gain", likelihood="paper")


def test_tell_refuses_ids_and_answers_of_the_wrong_type(pool):
    lrn = learner(pool, seed=5)
    batch = lrn.ask()
    with pytest.raises(TypeError, match="ids must be integer query ids"):
        lrn.tell([1.7], [1])
    with pytest.raises(TypeError, match="ids must be integer query ids"):
        lrn.tell(batch.ids[:2].float(), [1, -1])
    with pytest.raises(TypeError, match="answers must be .* got booleans"):
        lrn.tell(batch.ids[:1], True)
    with pytest.raises(TypeError, match="answers must be .* got booleans"):
        lrn.tell(batch.ids[:2], torch.tensor([True, False]))
    assert lrn.num_pending == 5  # nothing was recorded
    lrn.tell(batch.ids, [1, -1, 1, 1, -1])
    assert lrn.num_answered == 5


def test_ask_and_the_constructor_refuse_non_integers(pool):
    lrn = learner(pool)
    with pytest.raises(TypeError, match="b must be a positive integer, got str '3'"):
        lrn.ask("3")
    with pytest.raises(TypeError, match="b must be a positive integer"):
        lrn.ask(2.5)
    with pytest.raises(ValueError, match="b must be a positive integer, got 0"):
        lrn.ask(0)
    with pytest.raises(TypeError, match="num_samples must be a positive integer, got float 2.5"):
        learner(pool, num_samples=2.5)


def test_holdout_and_w_true_must_be_finite(pool):
    holdout = torch.zeros(10, 3)
    holdout[3, 1] = math.nan
    with pytest.raises(ValueError, match="holdout holds 1 NaN or infinite values"):
        learner(pool, w_true=torch.ones(3), holdout=holdout)
    with pytest.raises(ValueError, match="holdout holds 1 NaN or infinite values"):
        learner(pool, w_true=torch.ones(3), holdout=holdout.nan_to_num(nan=math.inf))
    with pytest.raises(ValueError, match="holdout must have 3 columns"):
        learner(pool, w_true=torch.ones(3), holdout=torch.zeros(10, 2))
    with pytest.raises(ValueError, match="w_true holds 1 values beyond float32's range"):
        learner(pool, w_true=torch.tensor([1e39, 0.0, 1.0], dtype=torch.float64))
