"""The inferred rationality: the joint sampler of (w, beta) against a grid, and the learner's use of it.

Ground truth at d = 2 is a NumPy grid over the angle of ``w`` and ``log beta``, weighted by the
Bradley-Terry likelihood of ``v = beta w`` and the prior (uniform angle, ``log beta`` normal),
computed here independently of torchpref's noise models. The data come from a user whose beta
is far from the prior's median, so that a sampler which ignored the scale prior (a planted
wrong model) lands measurably elsewhere.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.errors import UnknownNameError, UnsupportedError, ValidationError
from torchpref.likelihood import reference_beta, reference_metric
from torchpref.posterior import make_sampler
from torchpref.users import beta_for_agreement, oracle_agreement

MEDIAN, SIGMA = 1.0, 0.7  # the scale prior of the grid tests
# Stated tolerances: |mean log beta - truth| and |sd log beta - truth| (posterior sd about 0.33
# here; Monte-Carlo error of the mean about 0.02 at M = 2000 over 100 chains), the cosine between
# mean directions, and the total variation between 3 x 3 histograms over (angle, log beta)
# tertiles of the truth. Ignoring the scale prior moves the mean log beta by about 0.35.
LOG_BETA_TOL, SD_TOL, COS_TOL, TV_TOL = 0.1, 0.08, 0.99, 0.08


def person_data(n: int = 25, beta: float = 6.0, seed: int = 0):
    """``psi [n, 2]`` uniform in [-1, 1]^2 and answers of a softmax user of rationality ``beta``."""
    g = torch.Generator().manual_seed(seed)
    w = torch.tensor([0.6, 0.8], dtype=torch.float64)
    psi = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1
    answers = torch.where(
        torch.rand(n, generator=g, dtype=torch.float64) < torch.sigmoid(beta * psi @ w), 1.0, -1.0
    )
    return psi.float(), answers


def grid_truth(psi, answers, median: float = MEDIAN, sigma: float = SIGMA, metric=None):
    """Grid points ``(angle [G], log beta [G])`` and their posterior weights ``[G]``.

    ``metric`` ``[2, 2]``: the prior median of beta at direction ``u`` is ``median / sqrt(u' A u)``.
    """
    theta = np.linspace(-math.pi, math.pi, 721)[:-1]
    log_beta = np.linspace(math.log(median) - 7 * sigma, math.log(median) + 7 * sigma + 3, 701)
    T, L = (a.ravel() for a in np.meshgrid(theta, log_beta, indexing="ij"))
    V = np.stack([np.cos(T), np.sin(T)], 1) * np.exp(L)[:, None]
    y = V @ (psi.double().numpy() * answers.double().numpy()[:, None]).T
    U = np.stack([np.cos(T), np.sin(T)], 1)
    centre = math.log(median) - (0 if metric is None else 0.5 * np.log(((U @ metric) * U).sum(1)))
    log_p = -np.logaddexp(0.0, -y).sum(1) - 0.5 * ((L - centre) / sigma) ** 2
    p = np.exp(log_p - log_p.max())
    return T, L, p / p.sum()


def statistics(theta: np.ndarray, log_beta: np.ndarray, weights: np.ndarray | None = None):
    """Mean direction ``[2]``, mean and sd of log beta, of (weighted) points."""
    weights = np.full(theta.shape, 1 / theta.size) if weights is None else weights
    direction = (weights[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1)).sum(0)
    mean = (weights * log_beta).sum()
    return direction, mean, math.sqrt((weights * (log_beta - mean) ** 2).sum())


def histogram(theta, log_beta, weights, theta_edges, beta_edges) -> np.ndarray:
    """``[3, 3]`` probabilities of the (angle, log beta) cells between the inner edges."""
    i = np.searchsorted(theta_edges, theta)
    j = np.searchsorted(beta_edges, log_beta)
    h = np.zeros((3, 3))
    np.add.at(h, (i, j), weights)
    return h / h.sum()


def tertiles(values, weights) -> np.ndarray:
    order = np.argsort(values)
    cdf = np.cumsum(weights[order])
    return values[order][np.searchsorted(cdf, [1 / 3, 2 / 3])]


def assert_joint_matches(samples, beta, truth) -> None:
    T, L, p = truth
    ref = np.angle(statistics(T, L, p)[0][0] + 1j * statistics(T, L, p)[0][1])
    wrap = lambda a: (a - ref + math.pi) % (2 * math.pi) - math.pi  # angles around the mean  # noqa: E731
    theta = np.arctan2(samples[:, 1].double().numpy(), samples[:, 0].double().numpy())
    log_beta = beta.double().log().numpy()
    d_true, m_true, s_true = statistics(T, L, p)
    d, m, s = statistics(theta, log_beta)
    cos = float(d @ d_true / np.linalg.norm(d) / np.linalg.norm(d_true))
    assert cos >= COS_TOL, f"mean direction off: cos {cos:.4f} < {COS_TOL}"
    assert abs(m - m_true) <= LOG_BETA_TOL, f"log beta mean off: {m:.3f} vs {m_true:.3f}"
    assert abs(s - s_true) <= SD_TOL, f"log beta spread off: {s:.3f} vs {s_true:.3f}"
    t_edges, b_edges = tertiles(wrap(T), p), tertiles(L, p)
    h_true = histogram(wrap(T), L, p, t_edges, b_edges)
    h = histogram(wrap(theta), log_beta, np.full(theta.size, 1.0), t_edges, b_edges)
    tv = 0.5 * np.abs(h - h_true).sum()
    assert tv <= TV_TOL, f"joint histogram off: total variation {tv:.3f} > {TV_TOL}"


JOINT_CASES = [
    ("adaptive_metropolis", 2000, {}),
    ("adaptive_metropolis_chain", 500, {"burn_in": 500, "thin": 10}),
    ("nuts", 400, {"warmup": 200}),
]


@pytest.mark.parametrize("name, M, options", JOINT_CASES)
def test_joint_sampler_matches_the_grid_over_direction_and_beta(name, M, options):
    psi, answers = person_data()
    sampler = make_sampler(
        name, 2, "softmax", prior="scaled", beta_median=MEDIAN, beta_sigma=SIGMA, **options
    )
    out = sampler.sample(psi, answers, M, torch.Generator().manual_seed(0))
    assert out.samples.shape == (M, 2) and out.beta.shape == (M,)
    assert torch.allclose(out.samples.norm(dim=1), torch.ones(M), atol=1e-5)
    assert out.state.samples.shape == (M, 3)  # z and log beta
    assert_joint_matches(out.samples, out.beta, grid_truth(psi, answers))


def test_the_joint_test_rejects_a_sampler_that_ignores_the_scale_prior():
    psi, answers = person_data()
    truth = grid_truth(psi, answers)
    planted = [  # (median, sigma): the prior ignored, misplaced, too wide
        ((MEDIAN, 5.0), "log beta mean off"),
        ((2 * MEDIAN, SIGMA), "log beta mean off"),
        ((MEDIAN, 3 * SIGMA), "log beta mean off|joint histogram off"),
    ]
    for (median, sigma), message in planted:
        wrong = make_sampler(
            "adaptive_metropolis", 2, "softmax", prior="scaled", beta_median=median, beta_sigma=sigma
        )
        out = wrong.sample(psi, answers, 2000, torch.Generator().manual_seed(0))
        with pytest.raises(AssertionError, match=message):
            assert_joint_matches(out.samples, out.beta, truth)
    # and one whose answers are flipped is rejected on the direction
    wrong = make_sampler(
        "adaptive_metropolis", 2, "softmax", prior="scaled", beta_median=MEDIAN, beta_sigma=SIGMA
    )
    out = wrong.sample(psi, -answers, 2000, torch.Generator().manual_seed(0))
    with pytest.raises(AssertionError, match="mean direction off"):
        assert_joint_matches(out.samples, out.beta, truth)


def test_the_joint_sampler_warm_starts_and_draws_participants_alone_or_together():
    psi, answers = person_data(30)
    sampler = make_sampler(
        "adaptive_metropolis", 2, "softmax", prior="scaled", beta_median=MEDIAN, beta_sigma=SIGMA
    )
    first = sampler.sample(psi[:15], answers[:15], 500, torch.Generator().manual_seed(0))
    warm = sampler.sample(psi, answers, 2000, torch.Generator().manual_seed(1), init=first.state)
    assert warm.diagnostics["warm_started"] == 1.0
    assert_joint_matches(warm.samples, warm.beta, grid_truth(psi, answers))
    # one beta per participant: each gets exactly its own draw, whoever else is in the batch
    data = [(psi, answers), (psi[:10], -answers[:10])]
    together = sampler.sample_many(data, 300, [torch.Generator().manual_seed(p) for p in range(2)])
    for p, (x, a) in enumerate(data):
        alone = sampler.sample(x, a, 300, torch.Generator().manual_seed(p))
        assert torch.equal(together[p].beta, alone.beta) and torch.equal(together[p].samples, alone.samples)
    assert not torch.equal(together[0].beta, together[1].beta)


def test_a_prior_median_per_direction_matches_the_grid_and_is_checked(tmp_path):
    psi, answers = person_data(12, beta=3.0)
    A = np.array([[1.8, 0.0], [0.0, 0.2]])  # the second feature spreads a third of the first
    truth = grid_truth(psi, answers, metric=A)
    options = {"prior": "scaled", "beta_median": MEDIAN, "beta_sigma": SIGMA}
    sampler = make_sampler("adaptive_metropolis", 2, "softmax", beta_metric=A.tolist(), **options)
    out = sampler.sample(psi, answers, 2000, torch.Generator().manual_seed(0))
    assert_joint_matches(out.samples, out.beta, truth)
    plain = make_sampler("adaptive_metropolis", 2, "softmax", **options)
    out = plain.sample(psi, answers, 2000, torch.Generator().manual_seed(0))
    with pytest.raises(AssertionError, match="log beta mean off|joint histogram off|mean direction off"):
        assert_joint_matches(out.samples, out.beta, truth)
    # the population path and NUTS's start use the same prior: participants drawn together match
    data = [(psi, answers), (psi[:6], -answers[:6])]
    together = sampler.sample_many(data, 200, [torch.Generator().manual_seed(p) for p in range(2)])
    alone = sampler.sample(psi[:6], -answers[:6], 200, torch.Generator().manual_seed(1))
    assert torch.equal(together[1].beta, alone.beta)
    for bad, message in (([[1.0, 2.0], [0.0, 1.0]], "symmetric positive-definite"), ([[1.0]], "2 x 2")):
        with pytest.raises(ValidationError, match=message):
            make_sampler("adaptive_metropolis", 2, "softmax", beta_metric=bad, **options)
    assert reference_metric(torch.tensor([[3.0, 0.0], [0.0, 1.0]])).trace().item() == pytest.approx(2.0)
    # a learner with it saves and loads it
    pool = QueryPool.sample(envs.make("lds", dim=2), 200, seed=0)
    metric = make_sampler(
        "adaptive_metropolis", 2, "softmax", beta_metric=reference_metric(pool.psi), **options
    )
    learner = ActiveLearner(pool, sampler=metric, num_samples=50, batch_size=5, seed=0)
    learner.tell(*_answers(learner, learner.ask(), torch.tensor([0.6, 0.8])))
    learner.save(tmp_path / "metric.safetensors")
    again = ActiveLearner.load(tmp_path / "metric.safetensors", pool)
    assert again.sampler.beta_metric == metric.beta_metric and again.sampler.beta_metric is not None


def test_the_scaled_prior_refuses_a_fixed_beta_and_bad_states():
    with pytest.raises(UnsupportedError, match="noise model's beta must be 1"):
        make_sampler("adaptive_metropolis", 2, "softmax", beta=2.0, prior="scaled")
    sampler = make_sampler("adaptive_metropolis", 2, "softmax", prior="sphere")
    psi, answers = person_data(10)
    state = make_sampler("adaptive_metropolis", 2, "softmax", prior="scaled").sample(psi, answers, 50).state
    with pytest.raises(ValidationError, match=r"init.samples must have shape \[M, 2\]"):
        sampler.sample(psi, answers, 50, init=state)
    with pytest.raises(ValidationError, match=r"shape \[M, 3\] \(z and log beta"):
        make_sampler("adaptive_metropolis", 2, "softmax", prior="scaled").sample(
            psi, answers, 50, init=sampler.sample(psi, answers, 50).state
        )


# ---- the learner ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def driver_pool():
    return QueryPool.sample(envs.make("driver"), 2000, seed=0)


def test_the_default_learner_infers_beta_and_learns_an_oracle_on_driver(driver_pool):
    # Driver's features are small: a fixed beta = 1 caps what an answer can say (P <= 0.62).
    w = torch.tensor([0.45, -0.55, 0.4, -0.58])
    runs = {}
    for name, options in {"inferred": {}, "fixed": {"beta": 1.0}}.items():
        learner = ActiveLearner(driver_pool, num_samples=300, w_true=w, seed=31, **options)
        runs[name] = learner.run(SimulatedUser(w, kind="oracle"), 60)
    inferred, fixed = runs["inferred"][-1], runs["fixed"][-1]
    assert inferred.alignment > 0.98 and inferred.alignment > fixed.alignment + 0.1
    assert inferred.beta_mean > 10 * reference_beta(driver_pool.psi)  # an oracle looks very careful
    low, high = inferred.beta_interval
    assert low < inferred.beta_mean < high
    assert fixed.beta_mean is None and fixed.beta_interval is None


def test_the_inferred_beta_covers_a_softmax_users_true_beta(driver_pool):
    # Scoring each sample at its own beta also asks what pins beta down; the default (each
    # direction at the median beta) asks for the reward and leaves beta wider (measured on the grid).
    w = torch.tensor([0.45, -0.55, 0.4, -0.58])
    beta = beta_for_agreement(w, driver_pool.psi, 0.85)
    assert abs(float(oracle_agreement(w, driver_pool.psi, beta)) - 0.85) < 1e-6
    learner = ActiveLearner(driver_pool, num_samples=500, w_true=w, seed=3, beta_scoring="joint")
    record = learner.run(SimulatedUser(w, beta=beta, seed=4), 100)[-1]
    low, high = record.beta_interval
    assert low < beta < high and high / low < 4  # the answers narrowed the prior's interval
    prior = make_sampler("adaptive_metropolis", 4, "softmax", prior="scaled", beta_median=1, beta_sigma=1.5)
    assert prior.beta_sigma == learner.sampler.beta_sigma


def _information_gain(psi, v):
    p = torch.sigmoid((psi @ v.T).double())
    entropy = lambda q: -(torch.special.xlogy(q, q) + torch.special.xlogy(1 - q, 1 - q))  # noqa: E731
    return entropy(p.mean(1)) - entropy(p).mean(1)


@pytest.mark.parametrize("beta_scoring", ["median", "joint"])
def test_objectives_score_the_directions_at_the_median_or_each_samples_beta(driver_pool, beta_scoring):
    w = torch.tensor([0.45, -0.55, 0.4, -0.58])
    learner = ActiveLearner(driver_pool, num_samples=200, seed=0, beta_scoring=beta_scoring)
    learner.tell(*_answers(learner, learner.ask(), w))
    samples = learner.posterior()
    assert samples.beta.std() > 0.1 * samples.beta.median()  # a spread the two scorings differ on
    beta = samples.beta.median() if beta_scoring == "median" else samples.beta[:, None]
    v = samples.samples * beta
    assert torch.equal(learner.scoring_samples(), v)
    objective = learner.make_objective(learner.scoring_samples())
    assert objective.beta == 1.0
    psi = driver_pool.psi[:50]
    assert torch.allclose(objective(psi).double(), _information_gain(psi, v), atol=1e-5)
    assert torch.allclose(learner.score()[:50].double(), _information_gain(psi, v), atol=1e-5)
    other = samples.samples * (samples.beta[:, None] if beta_scoring == "median" else samples.beta.median())
    assert not torch.allclose(objective(psi).double(), _information_gain(psi, other), atol=1e-3)
    assert learner.config()["beta_scoring"] == beta_scoring


def test_beta_scoring_is_checked_and_a_fixed_beta_scores_its_samples(driver_pool):
    with pytest.raises(UnknownNameError, match="unknown beta_scoring 'mean'; known: median, joint"):
        ActiveLearner(driver_pool, beta_scoring="mean")
    fixed = ActiveLearner(driver_pool, beta=2.0, num_samples=50)
    assert torch.equal(fixed.scoring_samples(), fixed.posterior().samples)
    assert "beta_scoring" not in fixed.config()


def test_a_file_saved_before_beta_scoring_resumes_with_each_samples_beta():
    from pathlib import Path

    old = Path(__file__).parent / "golden" / "learner_active_joint_scoring.safetensors"
    pool = QueryPool.sample(envs.make("lds", dim=4), 300, seed=0)
    learner = ActiveLearner.load(old, pool)
    assert learner.infers_beta and learner.beta_scoring == "joint" and learner.num_answered == 10
    assert len(learner.ask()) == 5


def _answers(learner, batch, w):
    return batch.ids, SimulatedUser(w, kind="oracle").answer(batch.psi)


def test_a_saved_learner_with_inferred_beta_resumes_exactly(tmp_path, driver_pool):
    w = torch.tensor([0.45, -0.55, 0.4, -0.58])
    straight = ActiveLearner(driver_pool, num_samples=200, w_true=w, seed=5)
    full = straight.run(SimulatedUser(w, seed=6), 40)
    half = ActiveLearner(driver_pool, num_samples=200, w_true=w, seed=5)
    user = SimulatedUser(w, seed=6)
    first = half.run(user, 20)
    half.save(tmp_path / "learner.safetensors", user=user, records=first)
    loaded = ActiveLearner.load(tmp_path / "learner.safetensors", driver_pool)
    assert loaded.infers_beta and loaded.beta is None and loaded.config() == half.config()
    assert torch.equal(loaded.posterior().beta, half.posterior().beta)
    from torchpref.learner import load_checkpoint

    rest = loaded.run(load_checkpoint(tmp_path / "learner.safetensors", driver_pool).user, 40)
    assert [r.beta_mean for r in first + rest] == [r.beta_mean for r in full]
    assert [r.w_hat for r in first + rest] == [r.w_hat for r in full]


def test_fixing_beta_and_the_prior_are_checked(driver_pool):
    assert ActiveLearner(driver_pool).prior == "scaled"
    assert ActiveLearner(driver_pool).likelihood == "softmax"
    # volume removal with an inferred beta scores under softmax
    assert ActiveLearner(driver_pool, objective="volume_removal").likelihood == "softmax"
    # the paper's likelihood cannot carry a rationality: it is the paper's configuration, beta 1
    paper = ActiveLearner(driver_pool, likelihood="paper")
    assert (paper.beta, paper.prior, paper.objective_name) == (1.0, "ball", "volume_removal")
    with pytest.raises(UnsupportedError, match="cannot infer the rationality under the paper's likelihood"):
        ActiveLearner(driver_pool, likelihood="paper", prior="scaled")
    assert ActiveLearner(driver_pool, beta=2.0).beta == 2.0
    assert ActiveLearner(driver_pool, prior="sphere").beta == 1.0  # a prior of unit w: beta fixed
    with pytest.raises(UnsupportedError, match='prior="scaled" infers the rationality; leave beta out'):
        ActiveLearner(driver_pool, beta=2.0, prior="scaled")
    with pytest.raises(
        UnsupportedError, match="beta_prior is the prior of an inferred rationality; it does not go with beta"
    ):
        ActiveLearner(driver_pool, beta=2.0, beta_prior=(3.0, 1.0))
    with pytest.raises(ValidationError, match="beta_prior must be a pair"):
        ActiveLearner(driver_pool, beta_prior=(3.0,))
    learner = ActiveLearner(driver_pool, beta_prior=(2.0, 0.5))
    assert learner.sampler.beta_median == pytest.approx(2.0 * reference_beta(driver_pool.psi))
    assert learner.sampler.beta_sigma == 0.5


def test_reference_beta_follows_the_scale_of_the_features():
    psi = torch.randn(500, 3, generator=torch.Generator().manual_seed(0))
    assert reference_beta(10 * psi) == pytest.approx(reference_beta(psi) / 10)
    with pytest.raises(ValidationError, match="every psi here is 0"):
        reference_beta(torch.zeros(4, 2))


def test_reference_beta_is_remembered_by_the_content_of_its_rows():
    psi = torch.randn(500, 3, generator=torch.Generator().manual_seed(0))
    first = reference_beta(psi)
    assert reference_beta(psi) == first == reference_beta(psi.clone())
    assert reference_beta(psi, num_directions=64) != first  # other settings: computed anew
    assert reference_beta(psi.double()) == pytest.approx(first)  # another dtype: its own entry
    psi[0, 0] += 1.0  # changed in place: not the remembered value
    assert reference_beta(psi) != first
    psi[0, 0] -= 1.0
    assert reference_beta(psi) == first


def test_agreement_users_are_alike_across_feature_scales():
    w = torch.tensor([0.6, -0.8])
    psi = torch.randn(2000, 2, generator=torch.Generator().manual_seed(1))
    assert beta_for_agreement(w, 0.1 * psi, 0.9) == pytest.approx(
        10 * beta_for_agreement(w, psi, 0.9), rel=1e-6
    )
    with pytest.raises(ValidationError, match=r"agreement must be a number in \(0.5, 1\)"):
        beta_for_agreement(w, psi, 1.0)


def test_run_records_beta_and_takes_the_person_model_flags(tmp_path, capsys):
    from torchpref.cli import main

    out = tmp_path / "run.json"
    small = [
        "run",
        "--pool-size",
        "300",
        "--queries",
        "20",
        "--batch-size",
        "5",
        "--samples",
        "100",
        "--holdout",
        "0",
    ]
    assert main([*small, "--user-agreement", "0.9", "--out", str(out), "--quiet"]) == 0
    run = json.loads(out.read_text())
    assert run["config"]["beta"] is None and run["config"]["prior"] == "scaled"
    assert run["config"]["user_beta"] > 1 and run["config"]["user_agreement"] == 0.9
    last = run["batches"][-1]
    assert last["beta_mean"] > 0 and last["beta_interval"][0] < last["beta_mean"] < last["beta_interval"][1]
    assert main([*small, "--beta", "1", "--out", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["batches"][-1]["beta_mean"] is None
    capsys.readouterr()
    for flags, message in [
        (["--beta", "1", "--beta-prior", "3,1"], "--beta-prior is the prior of an inferred rationality"),
        (["--beta-prior", "3"], "--beta-prior must be a pair of positive numbers"),
        (["--user-agreement", "1.2"], r"--user-agreement must be in \(0.5, 1\)"),
        (["--user", "oracle", "--user-agreement", "0.9"], "sets a softmax user's rationality"),
        (["--beta", "2", "--prior", "scaled"], "--prior scaled infers the rationality"),
    ]:
        assert main([*small, *flags]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert __import__("re").search(message, err), err


def test_tensorboard_shows_the_inferred_beta(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torchpref.callbacks import TensorBoardCallback

    pool = QueryPool.sample(envs.make("lds", dim=2), 200, seed=0)
    w = torch.tensor([1.0, 0.0])
    learner = ActiveLearner(
        pool, batch_size=5, num_samples=100, w_true=w, callbacks=[TensorBoardCallback(tmp_path)]
    )
    records = learner.run(SimulatedUser(w, seed=0), 10)
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    means = [e.value for e in events.Scalars("beta/mean")]
    assert means == pytest.approx([r.beta_mean for r in records])
    assert [e.value for e in events.Scalars("beta/high_95")] == pytest.approx(
        [r.beta_interval[1] for r in records]
    )


def test_the_grid_experiment_runs_pairs_and_reports_in_quick_mode(tmp_path, capsys):
    from .conftest import script_module

    with script_module("experiments/person_model.py", "person_model") as experiment:
        args = [
            "--quick",
            "--out",
            str(tmp_path),
            "--tasks",
            "lds4",
            "--users",
            "oracle,agree85,weak",
            "--seeds",
            "1",
        ]
        assert experiment.main(args) == 0
        runs = experiment.load_runs(tmp_path)
        names = {(r["user"], r["learner"]) for r in runs}
        assert ("oracle", "informed_30") in names and ("agree85", "informed") in names
        assert ("weak", "paper") not in names  # volume removal has no form for ties
        # paired: every learner of a cell saw the same w_true and the same user
        for user in ("oracle", "agree85", "weak"):
            cell = [r for r in runs if r["user"] == user]
            assert len({tuple(r["w_true"]) for r in cell}) == 1 and len({r["user_beta"] for r in cell}) == 1
        default = next(r for r in runs if (r["user"], r["learner"]) == ("agree85", "default"))
        assert all(m is not None for m in default["beta_mean"])
        assert all(m is None for m in next(r for r in runs if r["learner"] == "fixed1")["beta_mean"])
        table = (tmp_path / "table.md").read_text().splitlines()
        assert len(table) == 2 + 3 and table[2].startswith("| lds4 | agree85 |")
        assert "(β=" in next(line for line in table if "| oracle |" in line)  # the best fixed beta named
        # a finished run is kept, not rerun
        before = (tmp_path / "runs/lds4/oracle/default/seed_0.json").stat().st_mtime_ns
        assert experiment.main(args) == 0
        assert (tmp_path / "runs/lds4/oracle/default/seed_0.json").stat().st_mtime_ns == before


def test_nonbatch_synthesis_scores_the_joint_samples():
    task = envs.make("lds", dim=3)
    pool = QueryPool.sample(task, 300, seed=0)
    w = torch.tensor([0.6, -0.8, 0.0])
    learner = ActiveLearner(pool, selector="nonbatch", num_samples=200, w_true=w, seed=0, task=task)
    records = learner.run(SimulatedUser(w, beta=5.0, seed=1), 4)
    assert all(r.beta_mean is not None for r in records)
    for r in records[1:]:  # synthesised: at least as good as its best start from the pool
        assert r.extra["synthesis"]["value"] >= r.extra["synthesis"]["pool_value"] - 1e-6


def test_reproduce_person_model_checks_its_config_and_reports(tmp_path):
    from torchpref.reproduce import ConfigError, load_config, reproduce

    exp = load_config("person-model", quick=True)
    assert exp.kind == "person_model" and exp.person_model["tasks"] == ["lds4"] and exp.seeds == 1
    assert load_config("person-model").person_model["users"] == [
        "oracle",
        "agree95",
        "agree85",
        "agree70",
        "weak",
    ]
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "person_model"\n[person_model]\ntasks = ["lds9"]\n')
    with pytest.raises(ConfigError, match="unknown task 'lds9'; known: lds4, lds6, driver"):
        reproduce(str(bad), out=tmp_path, progress=False)
    result = reproduce("person-model", quick=True, out=tmp_path, progress=False, report_only=True)
    assert result["ran"] == 0 and result["report"].read_text().startswith("| task | user |")
