"""Posterior samplers: statistical agreement with independently computed posteriors, seeding,
warm starts through an explicit chain state (``init``), diagnostics and input errors.

Ground truth is computed here with NumPy, independently of torchpref's noise models: for
d = 2 a dense midpoint grid over the unit disk (uniform prior = uniform grid weights), for
d = 3 importance sampling with 400k draws from the uniform ball (weights = likelihood). The
statistics compared are those of the normalised samples: the mean direction (cosine between
the sampler's and the truth's mean unit vector) and the spread (mean resultant length
``R = |E[w / |w|]|``).
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.likelihood import make_noise_model
from torchpref.posterior import (
    NUTS,
    SAMPLERS,
    AdaptiveMetropolis,
    AdaptiveMetropolisChain,
    ChainState,
    Samples,
    effective_sample_size,
    make_sampler,
    r_hat,
)
from torchpref.posterior.nuts import ball_inverse, ball_transform

# Stated tolerances (several Monte-Carlo standard deviations, calibrated over 6-20 seeds):
COS_TOL = 0.98  # cosine between mean directions (an angle of at most ~11 degrees)
R_TOL = {"paper": 0.06, "softmax": 0.025}  # |R_sampler - R_truth|; halving/doubling the softmax
# beta moves R by ~0.04 here, more than its tolerance.
# The paper's likelihood at d = 3 gets a tighter one: the right samplers are within 0.015 there
# (4 seeds of adaptive Metropolis at M = 2000 within 0.006, NUTS 0.015), while doubling beta moves
# R by 0.064 (sampled: 0.052 to 0.075), which it now rejects. At d = 2 the two overlap at M = 2000
# (right: 0.007 to 0.029, beta x 2: 0.028 to 0.050), so that case keeps 0.06 and proves the
# direction only.
# Softmax at d = 3 gets 0.015: the right samplers are within 0.0113 (the paper's chain at M = 300,
# 3 seeds; adaptive Metropolis and NUTS within 0.0065), while the ball's samples sit 0.019 to 0.031
# from the sphere's posterior (the truths differ by 0.0244), which the old 0.025 let through.
R_TOL_BY_DIM = {("paper", 3): 0.03, ("softmax", 3): 0.015}


def preference_data(d: int, n: int, seed: int, user_beta: float = 2.0):
    """``psi [n, d]`` uniform in [-1, 1]^d and answers of a noisy softmax user."""
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(d, generator=g, dtype=torch.float64)
    w /= w.norm()
    psi = torch.rand(n, d, generator=g, dtype=torch.float64) * 2 - 1
    p = torch.sigmoid(user_beta * psi @ w)
    answers = torch.where(torch.rand(n, generator=g, dtype=torch.float64) < p, 1.0, -1.0)
    return psi.float(), answers


def _log_lik_np(W: np.ndarray, psi: np.ndarray, answers: np.ndarray, lik: str, beta: float) -> np.ndarray:
    y = beta * (W @ (psi * answers[:, None]).T)
    if lik == "paper":
        return np.minimum(0.0, y).sum(1)  # log min(1, exp(beta y))
    return -np.logaddexp(0.0, -y).sum(1)  # log sigmoid(beta y)


def ground_truth_mean_direction(psi, answers, lik: str, beta: float) -> np.ndarray:
    """``E[w / |w|]`` under the posterior (``d``-vector), by grid (d = 2) or importance sampling."""
    psi, answers = psi.double().numpy(), answers.double().numpy()
    d = psi.shape[1]
    if d == 2:
        k = 800
        x = -1 + (np.arange(k) + 0.5) * 2 / k
        X, Y = np.meshgrid(x, x)
        W = np.stack([X.ravel(), Y.ravel()], 1)
        W = W[(W**2).sum(1) <= 1]
    else:
        rng = np.random.default_rng(0)
        z = rng.standard_normal((400_000, d))
        W = z / np.linalg.norm(z, axis=1, keepdims=True) * rng.random((400_000, 1)) ** (1 / d)
    lw = _log_lik_np(W, psi, answers, lik, beta)
    p = np.exp(lw - lw.max())
    p /= p.sum()
    return (p[:, None] * W / np.linalg.norm(W, axis=1, keepdims=True)).sum(0)


def assert_matches(samples: torch.Tensor, truth: np.ndarray, lik: str, r_tol: float | None = None) -> None:
    m = samples.double().mean(0).numpy()
    cos = float(m @ truth / np.linalg.norm(m) / np.linalg.norm(truth))
    dR = abs(float(np.linalg.norm(m) - np.linalg.norm(truth)))
    assert cos >= COS_TOL, f"mean direction off: cos {cos:.4f} < {COS_TOL}"
    tol = r_tol if r_tol is not None else R_TOL_BY_DIM.get((lik, samples.shape[1]), R_TOL[lik])
    assert dR <= tol, f"spread off: |R - R_true| = {dR:.4f} > {tol}"


BETA = {"paper": 1.0, "softmax": 2.0}
# (sampler, likelihood, d, M, options); the slow ones are marked below.
CASES = [
    ("adaptive_metropolis", "paper", 2, 2000, {}),
    ("adaptive_metropolis", "softmax", 2, 2000, {}),
    ("adaptive_metropolis", "paper", 3, 2000, {}),
    ("adaptive_metropolis", "softmax", 3, 2000, {}),
    ("adaptive_metropolis_chain", "paper", 2, 300, {}),
    pytest.param("adaptive_metropolis_chain", "softmax", 3, 300, {}, marks=pytest.mark.slow),
    # NUTS: the smallest M/warmup at which, over generator seeds 0-4, the right sampler passes
    # every seed and the planted wrong beta fails every seed (benchmarks/sampler_test_power.py):
    # softmax d = 2 at 200/100 (150/75 passed 4 of 5), paper d = 3 at 300/150 (200/100 caught
    # the wrong beta on 3 of 5 only)
    pytest.param("nuts", "softmax", 2, 200, {"warmup": 100}, marks=pytest.mark.slow),
    pytest.param("nuts", "paper", 3, 300, {"warmup": 150}, marks=pytest.mark.slow),
]


@pytest.mark.parametrize("name, lik, d, M, options", CASES)
def test_sampler_matches_ground_truth_posterior(name, lik, d, M, options):
    psi, answers = preference_data(d, 30, seed=d)
    truth = ground_truth_mean_direction(psi, answers, lik, BETA[lik])
    sampler = make_sampler(name, d, lik, BETA[lik], **options)
    out = sampler.sample(psi, answers, M, torch.Generator().manual_seed(0))
    assert_matches(out.samples, truth, lik)


def test_the_paper_ball_case_at_d2_with_more_draws_rejects_a_doubled_beta():
    # At d = 2 and M = 2000 the right sampler and one with beta doubled overlap; at M = 16 000
    # (0.8 s) the right one is within 0.0033 of the truth's spread over 3 seeds and the doubled
    # one 0.038 to 0.048 away, so a tolerance of 0.02 keeps the one and rejects the other.
    psi, answers = preference_data(2, 30, seed=2)
    truth = ground_truth_mean_direction(psi, answers, "paper", 1.0)
    right = make_sampler("adaptive_metropolis", 2, "paper", 1.0).sample(
        psi, answers, 16000, torch.Generator().manual_seed(0)
    )
    assert_matches(right.samples, truth, "paper", r_tol=0.02)
    wrong = make_sampler("adaptive_metropolis", 2, "paper", 2.0).sample(
        psi, answers, 16000, torch.Generator().manual_seed(0)
    )
    with pytest.raises(AssertionError, match="spread off"):
        assert_matches(wrong.samples, truth, "paper", r_tol=0.02)


def test_the_test_detects_a_doubled_beta_under_the_paper_likelihood():
    psi, answers = preference_data(3, 30, seed=3)
    truth = ground_truth_mean_direction(psi, answers, "paper", 1.0)
    right = make_sampler("adaptive_metropolis", 3, "paper", 1.0).sample(
        psi, answers, 2000, torch.Generator().manual_seed(0)
    )
    assert_matches(right.samples, truth, "paper")
    wrong = make_sampler("adaptive_metropolis", 3, "paper", 2.0).sample(
        psi, answers, 2000, torch.Generator().manual_seed(0)
    )
    with pytest.raises(AssertionError, match="spread off"):
        assert_matches(wrong.samples, truth, "paper")


def test_the_test_detects_a_wrong_posterior():
    # The tolerance check must reject samples of a different posterior (here: beta halved).
    psi, answers = preference_data(2, 30, seed=2)
    truth = ground_truth_mean_direction(psi, answers, "softmax", 2.0)
    wrong = make_sampler("adaptive_metropolis", 2, "softmax", 1.0)
    out = wrong.sample(psi, answers, 2000, torch.Generator().manual_seed(0))
    with pytest.raises(AssertionError, match="spread off"):
        assert_matches(out.samples, truth, "softmax")
    flipped = make_sampler("adaptive_metropolis", 2, "softmax", 2.0).sample(
        psi, -answers, 1000, torch.Generator().manual_seed(0)
    )
    with pytest.raises(AssertionError, match="direction off"):
        assert_matches(flipped.samples, truth, "softmax")


def test_registry_lists_the_three_samplers():
    assert SAMPLERS.names() == ["adaptive_metropolis", "adaptive_metropolis_chain", "nuts"]
    assert isinstance(make_sampler("adaptive_metropolis", 3), AdaptiveMetropolis)
    assert isinstance(make_sampler("adaptive_metropolis_chain", 3), AdaptiveMetropolisChain)
    assert isinstance(make_sampler("nuts", 3), NUTS)


@pytest.mark.parametrize(
    "name, options",
    [
        ("adaptive_metropolis", {}),
        ("adaptive_metropolis_chain", {"burn_in": 100, "thin": 5}),
        ("nuts", {"warmup": 20}),
    ],
)
def test_same_seed_gives_identical_unit_samples(name, options):
    psi, answers = preference_data(3, 15, seed=1)
    a = make_sampler(name, 3, "softmax", **options).sample(psi, answers, 40, torch.Generator().manual_seed(5))
    b = make_sampler(name, 3, "softmax", **options).sample(psi, answers, 40, torch.Generator().manual_seed(5))
    c = make_sampler(name, 3, "softmax", **options).sample(psi, answers, 40, torch.Generator().manual_seed(6))
    assert isinstance(a, Samples)
    assert a.samples.shape == (40, 3) and a.samples.dtype == torch.float32
    assert torch.equal(a.samples, b.samples)
    assert not torch.equal(a.samples, c.samples)
    assert torch.allclose(a.samples.norm(dim=1), torch.ones(40), atol=1e-5)
    for key in ("acceptance_rate", "ess", "num_chains", "steps"):
        assert isinstance(a.diagnostics[key], float)
    assert 0 < a.diagnostics["acceptance_rate"] <= 1


def test_float64_option_and_noise_model_instance():
    psi, answers = preference_data(3, 10, seed=3)
    s = AdaptiveMetropolis(3, make_noise_model("softmax", 2.0), dtype=torch.float64)
    assert s.noise.beta == 2.0
    out = s.sample(psi, answers.long(), 150, torch.Generator().manual_seed(0))
    assert out.samples.dtype == torch.float64 and out.samples.shape == (150, 3)
    assert torch.allclose(out.samples.norm(dim=1), torch.ones(150, dtype=torch.float64), atol=1e-12)


def test_vectorised_sampler_runs_fewer_chains_for_small_m():
    psi, answers = preference_data(2, 10, seed=4)
    s = AdaptiveMetropolis(2, num_chains=100, thin=5)
    big = s.sample(psi, answers, 1000)
    assert big.diagnostics["num_chains"] == 100
    small = s.sample(psi, answers, 25, init=big.state)
    assert small.samples.shape == (25, 2)
    assert small.diagnostics["num_chains"] == 2  # 25 // min_draws (10), at least 2
    assert small.diagnostics["steps"] == s.warm_warmup + 5 * 13


def test_thread_setting_is_restored():
    psi, answers = preference_data(2, 10, seed=4)
    before = torch.get_num_threads()
    make_sampler("adaptive_metropolis", 2, num_threads=before + 1).sample(psi, answers, 20)
    assert torch.get_num_threads() == before
    with pytest.raises(ValueError, match="num_threads must be a positive integer"):
        make_sampler("adaptive_metropolis", 2, num_threads=0)


def test_chain_runs_the_papers_schedule():
    psi, answers = preference_data(2, 10, seed=4)
    out = AdaptiveMetropolisChain(2).sample(psi, answers, 20, torch.Generator().manual_seed(0))
    assert out.diagnostics["steps"] == 1000 + 50 * 20
    assert out.diagnostics["num_chains"] == 1


@pytest.mark.parametrize(
    "name, M, options",
    [
        ("adaptive_metropolis", 2000, {}),
        ("adaptive_metropolis_chain", 400, {"thin": 10}),
        pytest.param("nuts", 300, {"warmup": 50}, marks=pytest.mark.slow),
    ],
)
def test_no_answers_gives_uniform_directions(name, M, options):
    d = 4
    psi, answers = torch.zeros(0, d), torch.zeros(0)
    out = make_sampler(name, d, "paper", **options).sample(psi, answers, M, torch.Generator().manual_seed(1))
    u = out.samples.double()
    # Uniform on the sphere: E[u] = 0 (|mean| ~ 1/sqrt(ESS)) and E[u_i^2] = 1/d.
    assert float(u.mean(0).norm()) < 0.12
    assert torch.allclose(u.square().mean(0), torch.full((d,), 1 / d, dtype=torch.float64), atol=0.06)
    assert fourth_moment_is_uniform(u)


# E[u_i^4] = 3 / (d (d + 2)) on the unit sphere; normalised draws from the cube [-1, 1]^d have the
# same first and second moments but a fourth moment of 0.107 at d = 4 (0.125 uniform). Measured
# here (seeds 0-2, every sampler and prior): within 0.006; cube draws (5 seeds, M = 300 to 2000)
# off by 0.015 or more.
U4_TOL = 0.01


def fourth_moment_is_uniform(u: torch.Tensor) -> bool:
    d = u.shape[1]
    return abs(float(u.pow(4).mean()) - 3 / (d * (d + 2))) < U4_TOL


@pytest.mark.parametrize("M", [300, 400, 2000])
def test_the_uniformity_check_rejects_normalised_cube_draws(M):
    # The test of the test: the planted wrong model "uniform in the cube, then normalised".
    g = torch.Generator().manual_seed(0)
    cube = torch.rand(M, 4, generator=g, dtype=torch.float64) * 2 - 1
    cube = cube / cube.norm(dim=1, keepdim=True)
    sphere = torch.randn(M, 4, generator=g, dtype=torch.float64)
    sphere = sphere / sphere.norm(dim=1, keepdim=True)
    assert torch.allclose(cube.square().mean(0), torch.full((4,), 0.25, dtype=torch.float64), atol=0.06)
    assert not fourth_moment_is_uniform(cube) and fourth_moment_is_uniform(sphere)


def test_warm_start_after_more_answers_stays_accurate():
    d, lik = 2, "softmax"
    psi, answers = preference_data(d, 30, seed=2)
    sampler = AdaptiveMetropolis(d, lik, BETA[lik])
    first = sampler.sample(psi[:15], answers[:15], 1000, torch.Generator().manual_seed(0))
    assert first.diagnostics["warm_started"] == 0.0
    second = sampler.sample(psi, answers, 2000, torch.Generator().manual_seed(1), init=first.state)
    assert second.diagnostics["warm_started"] == 1.0
    assert second.diagnostics["warmup"] == sampler.warm_warmup
    assert_matches(second.samples, ground_truth_mean_direction(psi, answers, lik, BETA[lik]), lik)
    # Data that does not extend the state's data (other rows, or a changed answer) start cold.
    other = sampler.sample(psi[5:], answers[5:], 100, torch.Generator().manual_seed(2), init=second.state)
    assert other.diagnostics["warm_started"] == 0.0
    flipped = answers.clone()
    flipped[3] = -flipped[3]
    other = sampler.sample(psi, flipped, 100, torch.Generator().manual_seed(2), init=first.state)
    assert other.diagnostics["warm_started"] == 0.0
    assert other.diagnostics["warmup"] == sampler.warmup


def test_warm_start_from_the_prior_keeps_a_short_warmup_when_weights_allow():
    # From n = 0 to a broad n = 30 posterior the importance weights keep ESS > C / 4.
    d, lik = 3, "paper"
    psi, answers = preference_data(d, 30, seed=3)
    sampler = AdaptiveMetropolis(d, lik, BETA[lik])
    prior = sampler.sample(psi[:0], answers[:0], 1000, torch.Generator().manual_seed(0))
    out = sampler.sample(psi, answers, 2000, torch.Generator().manual_seed(1), init=prior.state)
    assert out.diagnostics["warm_started"] == 1.0
    assert out.diagnostics["warmup"] == sampler.warm_warmup
    assert_matches(out.samples, ground_truth_mean_direction(psi, answers, lik, BETA[lik]), lik)


def test_warm_start_into_a_narrow_posterior_warms_up_fully():
    # From n = 0 to 40 sharp answers (beta 5) the weights collapse (ESS ~ 22 < C / 4 = 25).
    d = 3
    psi, answers = preference_data(d, 40, seed=3, user_beta=5.0)
    sampler = AdaptiveMetropolis(d, "softmax", 5.0)
    prior = sampler.sample(psi[:0], answers[:0], 1000, torch.Generator().manual_seed(0))
    out = sampler.sample(psi, answers, 2000, torch.Generator().manual_seed(1), init=prior.state)
    assert out.diagnostics["warm_started"] == 1.0
    assert out.diagnostics["warmup"] == sampler.warmup
    assert_matches(out.samples, ground_truth_mean_direction(psi, answers, "softmax", 5.0), "softmax")


@pytest.mark.parametrize("lik", ["paper", "softmax"])
def test_vectorised_chains_mix(lik):
    psi, answers = preference_data(4, 50, seed=7, user_beta=1.0)
    sampler = AdaptiveMetropolis(4, lik)
    cold = sampler.sample(psi[:40], answers[:40], 1000, torch.Generator().manual_seed(0))
    warm = sampler.sample(psi, answers, 1000, torch.Generator().manual_seed(1), init=cold.state)
    assert warm.diagnostics["warm_started"] == 1.0
    for out in (cold, warm):
        assert out.diagnostics["r_hat"] < 1.05
        assert out.diagnostics["ess"] > 300
        assert 0.1 < out.diagnostics["acceptance_rate"] < 0.6


# ---- the chain state: warm starts are explicit -----------------------------------------------

WARM_CASES = [
    ("adaptive_metropolis", {}),
    ("adaptive_metropolis_chain", {"burn_in": 100, "thin": 5, "warm_start": True}),
    ("nuts", {"warmup": 20, "warm_start": True}),
]


@pytest.mark.parametrize("name, options", WARM_CASES)
def test_same_sampler_seed_data_and_init_give_identical_samples(name, options):
    # The issue: a hidden warm start made the second of two identical calls differ.
    psi, answers = preference_data(3, 15, seed=1)
    sampler = make_sampler(name, 3, "softmax", **options)
    first = sampler.sample(psi[:10], answers[:10], 20, torch.Generator().manual_seed(0))
    assert first.diagnostics["warm_started"] == 0.0
    for init, warm in ((first.state, 1.0), (None, 0.0)):
        a = sampler.sample(psi, answers, 20, torch.Generator().manual_seed(5), init=init)
        b = sampler.sample(psi, answers, 20, torch.Generator().manual_seed(5), init=init)
        assert a.diagnostics["warm_started"] == b.diagnostics["warm_started"] == warm
        assert torch.equal(a.samples, b.samples)
        assert all(
            torch.equal(x, y) for x, y in zip(a.state.to_tensors().values(), b.state.to_tensors().values())
        )
    cold = sampler.sample(psi, answers, 20, torch.Generator().manual_seed(5))
    warm = sampler.sample(psi, answers, 20, torch.Generator().manual_seed(5), init=first.state)
    assert not torch.equal(cold.samples, warm.samples)  # the state is used


@pytest.mark.parametrize("name, options", WARM_CASES)
def test_every_sampler_returns_its_raw_samples_and_data_as_the_state(name, options):
    psi, answers = preference_data(3, 12, seed=2)
    out = make_sampler(name, 3, **options).sample(psi, answers.long(), 30, torch.Generator().manual_seed(0))
    state = out.state
    assert isinstance(state, ChainState)
    assert state.samples.shape == (30, 3) and state.psi.shape == (12, 3) and state.answers.shape == (12,)
    assert state.samples.dtype == state.psi.dtype == state.answers.dtype == torch.float32
    assert bool((state.samples.norm(dim=1) <= 1).all())  # raw: inside the ball, not normalised
    torch.testing.assert_close(out.samples, state.samples / state.samples.norm(dim=1, keepdim=True))
    assert torch.equal(state.psi, psi) and torch.equal(state.answers, answers)


def test_chain_state_round_trips_through_safetensors(tmp_path):
    from safetensors.torch import load_file, save_file

    psi, answers = preference_data(3, 20, seed=4)
    sampler = AdaptiveMetropolis(3, "softmax", 2.0)
    first = sampler.sample(psi[:12], answers[:12], 300, torch.Generator().manual_seed(0))
    save_file(first.state.to_tensors(), tmp_path / "state.safetensors")
    loaded = ChainState.from_tensors(load_file(tmp_path / "state.safetensors"))
    direct = sampler.sample(psi, answers, 300, torch.Generator().manual_seed(1), init=first.state)
    rebuilt = sampler.sample(psi, answers, 300, torch.Generator().manual_seed(1), init=loaded)
    assert rebuilt.diagnostics["warm_started"] == 1.0
    assert torch.equal(direct.samples, rebuilt.samples)
    # A float64 copy of the state works on a float32 sampler (it is cast), and vice versa.
    as64 = ChainState(*(t.double() for t in first.state.to_tensors().values()))
    assert torch.equal(
        sampler.sample(psi, answers, 300, torch.Generator().manual_seed(1), init=as64).samples, direct.samples
    )


def test_warm_start_false_ignores_init():
    psi, answers = preference_data(2, 20, seed=5)
    sampler = AdaptiveMetropolis(2, warm_start=False)
    first = sampler.sample(psi[:10], answers[:10], 200, torch.Generator().manual_seed(0))
    cold = sampler.sample(psi, answers, 200, torch.Generator().manual_seed(1))
    given = sampler.sample(psi, answers, 200, torch.Generator().manual_seed(1), init=first.state)
    assert given.diagnostics["warm_started"] == 0.0 and given.diagnostics["warmup"] == sampler.warmup
    assert torch.equal(cold.samples, given.samples)
    assert isinstance(given.state, ChainState)  # still returned, for a sampler that warm-starts
    # The paper's chain and NUTS ignore init by default (their diagnostics are as before).
    for name, options in (
        ("adaptive_metropolis_chain", {"burn_in": 50, "thin": 2}),
        ("nuts", {"warmup": 10}),
    ):
        s = make_sampler(name, 2, **options)
        a = s.sample(psi, answers, 20, torch.Generator().manual_seed(1))
        b = s.sample(psi, answers, 20, torch.Generator().manual_seed(1), init=a.state)
        assert torch.equal(a.samples, b.samples) and "warm_started" not in b.diagnostics


def test_warm_chain_starts_at_the_states_last_sample():
    psi, answers = preference_data(2, 10, seed=6)
    init = ChainState(torch.tensor([[0.0, 0.0], [0.3, -0.4]]), psi[:4], answers[:4])
    chain = AdaptiveMetropolisChain(2, burn_in=0, thin=1, initial_cov=1e-12, adapt_start=10, warm_start=True)
    out = chain.sample(psi, answers, 1, torch.Generator().manual_seed(0), init=init)
    assert out.diagnostics["warm_started"] == 1.0
    torch.testing.assert_close(out.state.samples[0], torch.tensor([0.3, -0.4]), atol=1e-5, rtol=0)
    # NUTS starts at the same point through the inverse of its ball transform.
    w = torch.tensor([[0.0, 0.0], [0.3, -0.4], [0.999, 0.0], [1.0, 0.0]], dtype=torch.float64)
    back = ball_transform(ball_inverse(w))[0]
    torch.testing.assert_close(back[:3], w[:3], atol=1e-12, rtol=0)
    assert bool(torch.isfinite(ball_inverse(w)).all()) and float(back[3].norm()) < 1


def test_bad_init_names_the_problem():
    s = make_sampler("adaptive_metropolis", 3)
    psi, answers = preference_data(3, 5, seed=0)
    good = s.sample(psi, answers, 20, torch.Generator().manual_seed(0))
    with pytest.raises(
        TypeError, match=r"init must be a ChainState .*got Samples \(pass a Samples' \.state\)"
    ):
        s.sample(psi, answers, 10, init=good)
    with pytest.raises(TypeError, match="init must be a ChainState .*got Tensor"):
        s.sample(psi, answers, 10, init=good.samples)
    raw, p, a = good.state.samples, good.state.psi, good.state.answers
    with pytest.raises(ValueError, match=r"init.samples must have shape \[M, 3\] with M >= 1, got \(20, 2\)"):
        s.sample(psi, answers, 10, init=ChainState(raw[:, :2], p, a))
    with pytest.raises(ValueError, match=r"init.samples must have shape \[M, 3\].*got \(0, 3\)"):
        s.sample(psi, answers, 10, init=ChainState(raw[:0], p, a))
    with pytest.raises(ValueError, match=r"init.psi must have shape \[n, 3\], got \(5,\)"):
        s.sample(psi, answers, 10, init=ChainState(raw, p[:, 0], a))
    with pytest.raises(ValueError, match=r"init.answers must have shape \[n\] = \(5,\) to match init.psi"):
        s.sample(psi, answers, 10, init=ChainState(raw, p, a[:4]))
    nan = raw.clone()
    nan[0, 0] = float("nan")
    with pytest.raises(ValueError, match="init.samples holds NaN or infinite values"):
        s.sample(psi, answers, 10, init=ChainState(nan, p, a))
    with pytest.raises(ValueError, match="init.samples must lie in the unit ball"):
        s.sample(psi, answers, 10, init=ChainState(raw * 3, p, a))
    with pytest.raises(TypeError, match="init.psi must be a real floating-point tensor"):
        s.sample(psi, answers, 10, init=ChainState(raw, p.long(), a))
    with pytest.raises(TypeError, match="init.samples must be a torch.Tensor, got list"):
        s.sample(psi, answers, 10, init=ChainState(raw.tolist(), p, a))
    with pytest.raises(ValueError, match="missing: answers, unexpected: extra"):
        ChainState.from_tensors({"samples": raw, "psi": p, "extra": a})


def test_learner_warm_starts_through_its_chain_state():
    # The learner owns the state: its draws are the sampler's draws chained through init, as
    # the hidden warm start gave before (a run's records were checked identical across the change).
    pool = QueryPool.sample(envs.make("lds", dim=3), 200, seed=0)
    w = torch.tensor([0.6, -0.48, 0.64])
    lrn = ActiveLearner(pool, selector="greedy", batch_size=5, num_samples=100, w_true=w, seed=4)
    assert lrn.chain_state is None
    records = lrn.run(SimulatedUser(w, seed=1), 15)
    assert [r.diagnostics["warm_started"] for r in records] == [0.0, 1.0, 1.0]  # the first batch is random
    assert lrn.chain_state is lrn.posterior().state and lrn.chain_state.psi.shape == (15, 3)
    psi, answers = lrn.data()
    sampler = lrn.sampler  # the rationality inferred (prior "scaled"), the pool's prior on it
    replay = make_sampler(
        "adaptive_metropolis",
        3,
        lrn.likelihood,
        prior="scaled",
        beta_median=sampler.beta_median,
        beta_sigma=sampler.beta_sigma,
    )
    gen = ActiveLearner(pool, seed=4).streams.sampler
    state = None
    for n, record in zip((5, 10, 15), records):
        out = replay.sample(psi[:n], answers[:n], 100, generator=gen, init=state)
        state = out.state
        assert record.w_hat == out.samples.mean(0).tolist()


def test_samplers_leave_global_rng_untouched():
    psi, answers = preference_data(2, 10, seed=1)
    torch_state, py_state, np_state = torch.get_rng_state(), random.getstate(), np.random.get_state()
    make_sampler("nuts", 2, warmup=10).sample(psi, answers, 10, torch.Generator().manual_seed(0))
    make_sampler("adaptive_metropolis", 2).sample(psi, answers, 10, torch.Generator().manual_seed(0))
    assert torch.equal(torch_state, torch.get_rng_state())
    assert py_state == random.getstate()
    assert all(np.array_equal(a, b) for a, b in zip(np_state, np.random.get_state()))


def test_bad_inputs_name_the_problem():
    s = make_sampler("adaptive_metropolis", 3)
    psi, answers = preference_data(3, 5, seed=0)
    with pytest.raises(ValueError, match="3 columns"):
        s.sample(psi[:, :2], answers, 10)
    bad = psi.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        s.sample(bad, answers, 10)
    with pytest.raises(ValueError, match=r"answers must be in \(-1, 1\)"):
        s.sample(psi, torch.tensor([1.0, -1.0, 0.5, 1.0, 1.0]), 10)
    with pytest.raises(ValueError, match=r"answers must have shape \(5,\)"):
        s.sample(psi, answers[:4], 10)
    with pytest.raises(ValueError, match="num_samples must be a positive integer, got 0"):
        s.sample(psi, answers, 0)
    with pytest.raises(TypeError, match="generator"):
        s.sample(psi, answers, 10, generator=0)
    with pytest.raises(ValueError, match="unknown sampler 'gibbs'; known: adaptive_metropolis, "):
        make_sampler("gibbs", 3)
    with pytest.raises(ValueError, match="unknown option.*num_chain.*valid:.*num_chains"):
        make_sampler("adaptive_metropolis", 3, num_chain=10)
    with pytest.raises(ValueError, match="unknown likelihood 'probit'"):
        make_sampler("nuts", 3, "probit")
    with pytest.raises(ValueError, match="dim must be a positive integer"):
        make_sampler("adaptive_metropolis", 0)
    with pytest.raises(ValueError, match="thin must be a positive integer, got 0"):
        make_sampler("adaptive_metropolis_chain", 3, thin=0)


def test_ball_transform_jacobian_and_stability():
    torch.manual_seed(0)  # test-local data only
    for d in (1, 2, 4):
        for scale in (0.0, 1e-3, 0.0099, 0.0101, 0.3, 1.0, 2.5):
            v = (torch.randn(d, dtype=torch.float64) * scale).requires_grad_()
            w, log_det = ball_transform(v)
            assert math.isclose(float(w.detach().norm()), math.tanh(float(v.detach().norm())), abs_tol=1e-12)
            J = torch.autograd.functional.jacobian(lambda u: ball_transform(u)[0], v)
            assert math.isclose(float(log_det.detach()), float(torch.linalg.slogdet(J)[1]), abs_tol=1e-9)
            assert torch.isfinite(torch.autograd.grad(log_det + w.sum(), v)[0]).all()
    w, log_det = ball_transform(torch.full((3,), 40.0))
    assert torch.isfinite(log_det) and float(w.norm()) <= 1


def test_diagnostics_against_known_chains():
    g = torch.Generator().manual_seed(0)
    iid = torch.randn(4, 500, 3, generator=g, dtype=torch.float64)
    assert r_hat(iid) < 1.01
    shifted = iid + torch.arange(4, dtype=torch.float64)[:, None, None]
    assert r_hat(shifted) > 1.5
    assert 1500 < effective_sample_size(iid) <= 2500
    # AR(1) with rho = 0.8: ESS ~ N (1 - rho) / (1 + rho) = 2000 / 9 ~ 222.
    rho, x = 0.8, torch.zeros(2000, 2, dtype=torch.float64)
    noise = torch.randn(2000, 2, generator=g, dtype=torch.float64) * math.sqrt(1 - rho**2)
    for t in range(1, 2000):
        x[t] = rho * x[t - 1] + noise[t]
    assert 150 < effective_sample_size(x) < 300
    with pytest.raises(ValueError, match="at least 2 chains"):
        r_hat(iid[:1])


# ---- the sphere prior: w uniform on the unit sphere, sampled as z ~ N(0, I), w = z / |z| --------


def sphere_posterior(psi, answers, lik: str, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Points ``W [N, d]`` on the unit sphere and their posterior weights ``[N]`` (summing to 1).

    Under the uniform prior on the sphere. d = 2: a midpoint grid of 24000 angles, the weight of
    ``w(theta) = (cos theta, sin theta)`` being the product of the likelihoods; d = 3:
    importance sampling with 400k uniform sphere draws weighted by the likelihood.
    """
    psi, answers = psi.double().numpy(), answers.double().numpy()
    d = psi.shape[1]
    if d == 2:
        theta = (np.arange(24_000) + 0.5) * 2 * np.pi / 24_000
        W = np.stack([np.cos(theta), np.sin(theta)], 1)
    else:
        z = np.random.default_rng(0).standard_normal((400_000, d))
        W = z / np.linalg.norm(z, axis=1, keepdims=True)
    lw = _log_lik_np(W, psi, answers, lik, beta)
    p = np.exp(lw - lw.max())
    return W, p / p.sum()


def sphere_mean_direction(psi, answers, lik: str, beta: float) -> np.ndarray:
    """``E[w]`` under the sphere-prior posterior (``d``-vector)."""
    W, p = sphere_posterior(psi, answers, lik, beta)
    return (p[:, None] * W).sum(0)


# Measured over seeds 0-5: the vectorised sampler's |R - R_true| <= 0.01 and cos >= 0.999; the
# chain's <= 0.035 and NUTS' <= 0.05 (d = 3, paper). The ball posterior of the same data has an
# R 0.3 lower (paper) and 0.03 lower (softmax), so the shared tolerances above tell them apart.
SPHERE_CASES = [
    ("adaptive_metropolis", "paper", 2, 2000, {}),
    ("adaptive_metropolis", "softmax", 2, 2000, {}),
    ("adaptive_metropolis", "paper", 3, 2000, {}),
    ("adaptive_metropolis", "softmax", 3, 2000, {}),
    ("adaptive_metropolis_chain", "softmax", 2, 300, {}),
    pytest.param("adaptive_metropolis_chain", "paper", 3, 300, {}, marks=pytest.mark.slow),
    # NUTS, over generator seeds 0-4 (benchmarks/sampler_test_power.py --cases sphere --seeds 5):
    # softmax d = 2 keeps 300/150 (at 200/100 the ball prior failed 4 of 5), paper d = 3 at
    # 200/100 (right 5/5, ball prior rejected 5/5; at 150/75 the right sampler passed 3 of 5)
    pytest.param("nuts", "softmax", 2, 300, {"warmup": 150}, marks=pytest.mark.slow),
    pytest.param("nuts", "paper", 3, 200, {"warmup": 100}, marks=pytest.mark.slow),
]


@pytest.mark.parametrize("name, lik, d, M, options", SPHERE_CASES)
def test_sphere_sampler_matches_ground_truth_posterior(name, lik, d, M, options):
    psi, answers = preference_data(d, 30, seed=d)
    truth = sphere_mean_direction(psi, answers, lik, BETA[lik])
    sampler = make_sampler(name, d, lik, BETA[lik], prior="sphere", **options)
    out = sampler.sample(psi, answers, M, torch.Generator().manual_seed(0))
    assert_matches(out.samples, truth, lik)
    # The chains run on z: the samples are the normalised raw states.
    torch.testing.assert_close(out.samples, out.state.samples / out.state.samples.norm(dim=1, keepdim=True))


def test_the_sphere_test_rejects_the_ball_sampler_under_softmax_at_d3():
    psi, answers = preference_data(3, 30, seed=3)
    truth = sphere_mean_direction(psi, answers, "softmax", BETA["softmax"])
    ball = make_sampler("adaptive_metropolis", 3, "softmax", BETA["softmax"]).sample(
        psi, answers, 2000, torch.Generator().manual_seed(0)
    )
    with pytest.raises(AssertionError, match="spread off"):
        assert_matches(ball.samples, truth, "softmax")


def test_the_ball_and_sphere_posteriors_differ_and_the_test_tells_them_apart():
    # The point: the ball's small |w| lowers the rationality, so its directions are
    # more spread; the sphere test must reject the ball sampler's samples.
    psi, answers = preference_data(2, 30, seed=2)
    truth = sphere_mean_direction(psi, answers, "paper", 1.0)
    ball = make_sampler("adaptive_metropolis", 2, "paper").sample(
        psi, answers, 2000, torch.Generator().manual_seed(0)
    )
    with pytest.raises(AssertionError, match="spread off"):
        assert_matches(ball.samples, truth, "paper")


TV_TOL = 0.06  # histogram distance; measured over 10 seeds: sphere <= 0.036, ball >= 0.08


def angle_histogram_distance(samples: torch.Tensor, psi, answers, lik: str, beta: float) -> float:
    """Total variation between 24-bin histograms of the samples' angle and the grid posterior's."""
    W, p = sphere_posterior(psi, answers, lik, beta)
    truth = p.reshape(24, -1).sum(1)  # the grid's angles are ordered, 1000 per bin
    u = samples.double().numpy()
    theta = np.mod(np.arctan2(u[:, 1], u[:, 0]), 2 * np.pi)
    hist = np.histogram(theta, bins=24, range=(0, 2 * np.pi))[0] / len(theta)
    return 0.5 * float(np.abs(hist - truth).sum())


@pytest.mark.parametrize("lik", ["paper", "softmax"])
def test_sphere_sampler_matches_the_angle_histogram_at_d2(lik):
    psi, answers = preference_data(2, 30, seed=2)
    g = torch.Generator().manual_seed(0)
    sphere = make_sampler("adaptive_metropolis", 2, lik, BETA[lik], prior="sphere").sample(
        psi, answers, 2000, g
    )
    assert angle_histogram_distance(sphere.samples, psi, answers, lik, BETA[lik]) <= TV_TOL
    g = torch.Generator().manual_seed(0)
    ball = make_sampler("adaptive_metropolis", 2, lik, BETA[lik]).sample(psi, answers, 2000, g)
    assert angle_histogram_distance(ball.samples, psi, answers, lik, BETA[lik]) > TV_TOL


@pytest.mark.parametrize(
    "name, M, options",
    [
        ("adaptive_metropolis", 2000, {}),
        ("adaptive_metropolis_chain", 400, {"thin": 10}),
        pytest.param("nuts", 300, {"warmup": 50}, marks=pytest.mark.slow),
    ],
)
def test_sphere_prior_alone_is_uniform_on_the_sphere(name, M, options):
    d = 4
    psi, answers = torch.zeros(0, d), torch.zeros(0)
    sampler = make_sampler(name, d, "paper", prior="sphere", **options)
    out = sampler.sample(psi, answers, M, torch.Generator().manual_seed(1))
    u = out.samples.double()
    # Uniform on the sphere: E[u] = 0 (|mean| ~ 1/sqrt(ESS)) and E[u u^T] = I / d.
    assert float(u.mean(0).norm()) < 0.12
    second = u.T @ u / M
    assert torch.allclose(second, torch.eye(d, dtype=torch.float64) / d, atol=0.06)
    assert fourth_moment_is_uniform(u)
    # The raw z are standard normal: E|z|^2 = d.
    assert abs(float(out.state.samples.double().square().sum(1).mean()) - d) < 0.2 * d


def test_sphere_warm_start_resamples_the_raw_z_and_stays_accurate():
    d, lik = 3, "softmax"
    psi, answers = preference_data(d, 30, seed=3)
    sampler = AdaptiveMetropolis(d, lik, BETA[lik], prior="sphere")
    first = sampler.sample(psi[:15], answers[:15], 1000, torch.Generator().manual_seed(0))
    assert bool((first.state.samples.norm(dim=1) > 1).any())  # raw z, not inside the ball
    second = sampler.sample(psi, answers, 2000, torch.Generator().manual_seed(1), init=first.state)
    assert second.diagnostics["warm_started"] == 1.0
    assert second.diagnostics["warmup"] == sampler.warm_warmup
    assert_matches(second.samples, sphere_mean_direction(psi, answers, lik, BETA[lik]), lik)
    again = sampler.sample(psi, answers, 2000, torch.Generator().manual_seed(1), init=first.state)
    assert torch.equal(again.samples, second.samples)
    # A sphere state is not a ball state: the ball sampler names the problem.
    with pytest.raises(ValueError, match="must lie in the unit ball.*prior='sphere' state"):
        AdaptiveMetropolis(d, lik, BETA[lik]).sample(psi, answers, 10, init=first.state)
    zero = first.state.samples.clone()
    zero[0] = 0
    with pytest.raises(ValueError, match="init.samples must be nonzero"):
        sampler.sample(psi, answers, 10, init=ChainState(zero, first.state.psi, first.state.answers))


@pytest.mark.parametrize("name, options", WARM_CASES)
def test_sphere_samplers_are_seeded_and_warm_start_from_their_state(name, options):
    psi, answers = preference_data(3, 15, seed=1)
    sampler = make_sampler(name, 3, "softmax", prior="sphere", **options)
    first = sampler.sample(psi[:10], answers[:10], 40, torch.Generator().manual_seed(0))
    a = sampler.sample(psi, answers, 40, torch.Generator().manual_seed(5), init=first.state)
    b = sampler.sample(psi, answers, 40, torch.Generator().manual_seed(5), init=first.state)
    cold = sampler.sample(psi, answers, 40, torch.Generator().manual_seed(5))
    assert a.diagnostics["warm_started"] == 1.0 and cold.diagnostics["warm_started"] == 0.0
    assert torch.equal(a.samples, b.samples) and not torch.equal(a.samples, cold.samples)
    assert torch.allclose(a.samples.norm(dim=1), torch.ones(40), atol=1e-5)
    # The ball samplers with the same seed draw other samples (another model, another chain).
    ball = make_sampler(name, 3, "softmax", **options).sample(
        psi, answers, 40, torch.Generator().manual_seed(5)
    )
    assert not torch.equal(ball.samples, cold.samples)


def test_bad_prior_names_are_refused():
    from torchpref.errors import UnknownNameError

    for bad in ("cube", "Sphere", None, 1):
        with pytest.raises(UnknownNameError, match=r"unknown prior .*; known: ball, scaled, sphere"):
            make_sampler("adaptive_metropolis", 3, prior=bad)
    with pytest.raises(UnknownNameError, match="unknown prior 'cube'"):
        NUTS(3, prior="cube")
    with pytest.raises(UnknownNameError, match="unknown prior 'cube'"):
        AdaptiveMetropolisChain(3, prior="cube")
    assert [make_sampler(n, 3).prior for n in SAMPLERS.names()] == ["ball"] * 3
    assert "prior='sphere'" in repr(AdaptiveMetropolis(3, prior="sphere"))
