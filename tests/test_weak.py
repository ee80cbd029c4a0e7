"""Weak preferences ("about the same" answers, Biyik et al. 2019) across the package.

The model: with ``Delta = beta * w . psi`` and a threshold ``delta > 0``,
``P(+1) = sigmoid(Delta - delta)``, ``P(-1) = sigmoid(-Delta - delta)``, ``P(0) = 1 - P(+1) - P(-1)``.
Each test checks one part against that definition, computed independently in plain Python.
"""

import math

import pytest
import torch

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
from torchpref.cli import main
from torchpref.errors import UnsupportedError, ValidationError
from torchpref.likelihood import BradleyTerry, NoiseModel, WeakPreference, make_noise_model
from torchpref.objectives import InformationGain, VolumeRemoval, make_objective
from torchpref.posterior import ChainState, make_sampler

from .conftest import unit_rows


def _sigmoid(x: float) -> float:
    return 1 / (1 + math.exp(-x)) if x >= 0 else math.exp(x) / (1 + math.exp(x))


def _probs(Delta: float, delta: float) -> tuple[float, float, float]:
    """The three answer probabilities, straight from the definition (float64 Python)."""
    a, b = _sigmoid(Delta - delta), _sigmoid(-Delta - delta)
    return a, b, 1 - a - b


# ---- the noise model -----------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_three_probabilities_sum_to_one_and_the_tie_log_is_finite(dtype):
    Delta = torch.tensor([-1e30, -1e6, -60.0, -5.0, -1e-3, 0.0, 1e-3, 5.0, 60.0, 1e6, 1e30], dtype=dtype)
    for delta in (1e-8, 1e-3, 0.5, 1.0, 10.0, 100.0):
        log_p = WeakPreference(beta=1.0, delta=delta).log_probs(Delta)  # [11, 3]
        assert log_p.shape == (11, 3) and log_p.dtype == dtype
        assert bool(torch.isfinite(log_p).all()), (delta, log_p)
        p = log_p.exp()
        assert bool(((p >= 0) & (p <= 1)).all())
        torch.testing.assert_close(p.sum(-1), torch.ones_like(Delta), atol=1e-6, rtol=0)
        # symmetry: swapping A and B is Delta -> -Delta; the tie is symmetric
        torch.testing.assert_close(log_p.flip(0)[:, [1, 0, 2]], log_p)


def test_the_tie_log_probability_matches_the_definition_where_that_is_accurate():
    for delta in (0.1, 1.0, 3.0):
        model = WeakPreference(beta=2.0, delta=delta)
        for u in (-4.0, -1.0, -0.1, 0.0, 0.3, 2.5):
            expected = _probs(2.0 * u, delta)
            got = model.log_probs(torch.tensor(u, dtype=torch.float64)).exp().tolist()
            assert got == pytest.approx(expected, rel=1e-12, abs=1e-15)
    # far out, log P(0) ~ delta - |Delta| + log(1 - exp(-2 delta)); at delta -> 0, ~ log(2 delta) at Delta = 0
    far = WeakPreference(delta=1e-3).log_lik_tie(torch.tensor([1e4], dtype=torch.float64))
    assert float(far) == pytest.approx(1e-3 - 1e4 + math.log(-math.expm1(-2e-3)), rel=1e-12)
    tiny = WeakPreference(delta=1e-7).log_lik_tie(torch.tensor([0.0]))
    assert float(tiny) == pytest.approx(math.log(math.tanh(0.5e-7)), rel=1e-5)


def test_log_prob_with_ties_matches_a_brute_force_sum():
    g = torch.Generator().manual_seed(1)
    psi = torch.randn(7, 3, generator=g, dtype=torch.float64)
    answers = torch.tensor([1, 0, -1, 0, 0, 1, -1])
    W = unit_rows(5, 3, seed=2, dtype=torch.float64)
    model = make_noise_model("weak", beta=1.5, delta=0.7)
    expected = []
    for w in W.tolist():
        total = 0.0
        for row, a in zip(psi.tolist(), answers.tolist()):
            Delta = 1.5 * sum(wi * pi for wi, pi in zip(w, row))
            p_a, p_b, p_tie = _probs(Delta, 0.7)
            total += math.log({1: p_a, -1: p_b, 0: p_tie}[a])
        expected.append(total)
    torch.testing.assert_close(model.log_prob(psi, answers, W), torch.tensor(expected, dtype=torch.float64))


def test_models_without_ties_refuse_them_clearly():
    assert WeakPreference.supports_ties and not NoiseModel.supports_ties and not BradleyTerry.supports_ties
    with pytest.raises(UnsupportedError, match='"softmax" noise model has no tie answers.*likelihood "weak"'):
        BradleyTerry().log_lik_tie(torch.zeros(2))
    with pytest.raises(ValidationError, match='1 tie.*ties need likelihood "weak"'):
        BradleyTerry().log_prob(torch.ones(2, 2), torch.tensor([1, 0]), unit_rows(3, 2))
    with pytest.raises(ValidationError, match="delta must be positive"):
        WeakPreference(delta=0.0)
    with pytest.raises(UnsupportedError, match="unknown option.*delta for likelihood 'softmax'"):
        make_noise_model("softmax", delta=1.0)


# ---- the samplers --------------------------------------------------------------------------

SAMPLERS = [  # (name, options, M): small runs, Pyro's NUTS being the slowest per step
    ("adaptive_metropolis", {"num_chains": 20}, 200),
    ("adaptive_metropolis", {"num_chains": 20, "prior": "sphere"}, 200),
    ("adaptive_metropolis_chain", {"burn_in": 1000, "thin": 3}, 200),  # one chain: the paper's burn-in
    ("nuts", {"warmup": 20, "max_tree_depth": 4, "prior": "sphere"}, 80),
]


def exact_statistics(beta: float, delta: float, prior: str, n: int = 25) -> tuple[float, float]:
    """``E|u|`` after ``n`` ties and ``E[u]`` after ``n`` strict +1 answers to the query ``q``,
    for ``u = (w / |w|) . q`` in d = 3, by a 1-d midpoint rule over ``t = w . q``.

    The likelihood depends on ``t`` alone. Sphere prior: ``t`` is uniform on [-1, 1] and
    ``u = t``. Ball prior: ``t`` has density ``(1 - t^2) * 3/4``, and given ``t`` the rest of ``w``
    is uniform in a disk of radius ``R = sqrt(1 - t^2)``, so that ``E[|u| | t] = 2|t| / (1 + |t|)``.
    """
    k = 4000
    sums = {"tie": [0.0, 0.0], "strict": [0.0, 0.0]}
    for i in range(k):
        t = -1 + (i + 0.5) * 2 / k
        plus, _, tie = _probs(beta * t, delta)
        weight = 1.0 if prior == "sphere" else 1 - t * t
        u_abs = abs(t) if prior == "sphere" else 2 * abs(t) / (1 + abs(t))
        for key, lik, stat in (("tie", tie, u_abs), ("strict", plus, math.copysign(u_abs, t))):
            w = weight * math.exp(n * math.log(lik))
            sums[key][0] += w * stat
            sums[key][1] += w
    return sums["tie"][0] / sums["tie"][1], sums["strict"][0] / sums["strict"][1]


def agrees(ties_abs_mean: float, strict_mean: float, exact: tuple[float, float]) -> bool:
    """The stated tolerances: the tie mean within a factor 0.7 to 1.45 of the exact one, the strict
    mean within 0.06 (measured on seeds 0-5 here: factors 0.76 to 1.32, differences <= 0.053)."""
    return 0.7 < ties_abs_mean / exact[0] < 1.45 and abs(strict_mean - exact[1]) < 0.06


@pytest.mark.parametrize("name,options,M", SAMPLERS)
def test_ties_and_strict_answers_match_the_exact_one_dimensional_posterior(name, options, M):
    # 25 ties (or 25 strict answers) to one query q: the posterior of u = w . q, computed exactly
    # on a grid, against the sampler's draws. The prior alone gives E|u| = 1/2 (sphere).
    noise = WeakPreference(beta=4.0, delta=1.0)
    sampler = make_sampler(name, 3, likelihood=noise, **options)
    q = torch.tensor([[1.0, 0.0, 0.0]])
    psi = q.repeat(25, 1)
    g = torch.Generator().manual_seed(0)
    ties = sampler.sample(psi, torch.zeros(25), M, generator=g).samples @ q[0]
    strict = sampler.sample(psi, torch.ones(25), M, generator=g).samples @ q[0]
    prior = options.get("prior", "ball")
    got = (float(ties.abs().mean()), float(strict.mean()))
    assert agrees(*got, exact_statistics(4.0, 1.0, prior)), (got, exact_statistics(4.0, 1.0, prior))
    # The test of the test: the same draws fail against a planted wrong model's exact posterior.
    for wrong in ((8.0, 1.0), (4.0, 4.0)):  # beta x 2, delta x 4
        assert not agrees(*got, exact_statistics(*wrong, prior)), wrong


def test_the_sampler_likelihood_with_ties_is_the_noise_model_log_prob():
    sampler = make_sampler("adaptive_metropolis", 3, likelihood=WeakPreference(beta=2.0, delta=0.5))
    g = torch.Generator().manual_seed(3)
    psi = torch.randn(9, 3, generator=g)
    answers = torch.tensor([1, 0, 0, -1, 1, 0, -1, -1, 0]).float()
    W = unit_rows(6, 3, seed=4)
    torch.testing.assert_close(
        sampler.log_likelihood(W, *sampler.split_data(psi, answers)), sampler.noise.log_prob(psi, answers, W)
    )


def test_warm_start_keeps_the_ties():
    sampler = make_sampler("adaptive_metropolis", 2, likelihood="weak", num_chains=10)
    psi = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, -1.0]])
    answers = torch.tensor([0, 1, 0, 1])
    g = torch.Generator().manual_seed(0)
    first = sampler.sample(psi[:2], answers[:2], 100, generator=g)
    state = ChainState.from_tensors(first.state.to_tensors())
    assert state.answers.tolist() == [0.0, 1.0]
    out = sampler.sample(psi, answers, 100, generator=g, init=state)
    assert out.diagnostics["warm_started"] == 1.0
    assert out.state.answers.tolist() == [0.0, 1.0, 0.0, 1.0]
    with pytest.raises(ValidationError, match='ties need likelihood "weak"'):
        make_sampler("adaptive_metropolis", 2, likelihood="softmax").sample(psi, answers, 10)


# ---- information gain over three outcomes --------------------------------------------------


def _brute_force_ig(psi: torch.Tensor, W: torch.Tensor, beta: float, delta: float) -> list[float]:
    out = []
    for row in psi.tolist():
        ps = [_probs(beta * sum(a * b for a, b in zip(row, w)), delta) for w in W.tolist()]
        mean = [sum(p[k] for p in ps) / len(ps) for k in range(3)]
        h_mean = -sum(m * math.log(m) for m in mean if m > 0)
        h_each = sum(-sum(x * math.log(x) for x in p if x > 0) for p in ps) / len(ps)
        out.append(h_mean - h_each)
    return out


def test_information_gain_over_three_outcomes_matches_a_brute_force_loop():
    W = unit_rows(13, 3, seed=5, dtype=torch.float64)
    random = torch.randn(6, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    psi = torch.cat([random, 3 * W[:2]])
    objective = InformationGain(W, beta=1.7, likelihood="weak", delta=0.6, chunk=3)
    expected = torch.tensor(_brute_force_ig(psi, W, 1.7, 0.6), dtype=torch.float64)
    fast = objective(psi)  # the chunked, gradient-free path
    graded = objective(psi.clone().requires_grad_())  # the differentiable path
    torch.testing.assert_close(fast, expected)
    torch.testing.assert_close(graded.detach(), expected)
    assert bool((fast >= -1e-12).all())
    # the gradient the non-batch optimiser follows, against central differences (float64)
    torch.autograd.gradcheck(lambda p: objective(p), (psi.clone().requires_grad_(),))


def test_information_gain_over_three_outcomes_reduces_sensibly():
    W = unit_rows(50, 4, seed=7)
    psi = torch.randn(40, 4, generator=torch.Generator().manual_seed(8))
    # one sample (or identical samples): nothing to learn
    same = InformationGain(W[:1].repeat(5, 1), likelihood="weak", delta=1.0)(psi)
    torch.testing.assert_close(same, torch.zeros(40), atol=1e-6, rtol=0)
    # delta -> 0: no ties, the binary Bradley-Terry information gain
    torch.testing.assert_close(
        InformationGain(W, beta=2.0, likelihood="weak", delta=1e-6)(psi),
        InformationGain(W, beta=2.0)(psi),
        atol=1e-5,
        rtol=0,
    )
    # at most log 3 nats, and with_samples keeps the model
    weak = make_objective("information_gain", W, likelihood="weak", delta=0.5)
    assert bool((weak(psi) <= math.log(3)).all())
    assert weak.with_samples(W[:10]).delta == 0.5 and "delta=0.5" in repr(weak)


def test_volume_removal_has_no_tie_form():
    with pytest.raises(UnsupportedError, match="no form for tie answers.*information_gain"):
        VolumeRemoval(unit_rows(5, 2), likelihood="weak")
    with pytest.raises(UnsupportedError, match='delta is the tie threshold of likelihood "weak"'):
        InformationGain(unit_rows(5, 2), delta=0.5)


# ---- the simulated user --------------------------------------------------------------------


def test_the_weak_user_answers_with_the_model_frequencies():
    beta, delta, N = 2.0, 0.8, 20_000
    w = torch.tensor([0.6, 0.8])
    queries = torch.tensor([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.5], [2.0, 2.0]])
    user = SimulatedUser(w, kind="weak", beta=beta, delta=delta, seed=11)
    answers = user.answer(queries.repeat(N, 1)).reshape(N, 4)
    assert answers.dtype == torch.long and set(answers.unique().tolist()) <= {-1, 0, 1}
    for j, q in enumerate(queries.tolist()):
        expected = _probs(beta * (0.6 * q[0] + 0.8 * q[1]), delta)
        for value, p in zip((1, -1, 0), expected):
            freq = float((answers[:, j] == value).float().mean())
            # 6 standard errors (plus a floor): a false alarm has probability below 1e-8
            assert abs(freq - p) <= 6 * math.sqrt(p * (1 - p) / N) + 1e-3, (q, value, freq, p)


def test_the_weak_user_state_round_trips():
    user = SimulatedUser(torch.tensor([1.0, 2.0]), kind="weak", beta=3.0, delta=0.25, seed=5)
    user.answer(torch.randn(4, 2, generator=torch.Generator().manual_seed(0)))
    state = user.state_dict()
    assert state["delta"] == 0.25 and state["kind"] == "weak"
    copy = SimulatedUser.from_state_dict(state)
    psi = torch.randn(50, 2, generator=torch.Generator().manual_seed(1))
    assert torch.equal(user.answer(psi), copy.answer(psi))
    with pytest.raises(ValidationError, match="other weights, kind, beta or delta"):
        SimulatedUser(torch.tensor([1.0, 2.0]), kind="weak", beta=3.0, delta=0.5).load_state_dict(state)
    with pytest.raises(ValidationError, match="tie threshold of a weak user"):
        SimulatedUser(torch.tensor([1.0, 0.0]), delta=1.0)


# ---- the learner ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lds_pool():
    return QueryPool.sample(envs.make("lds", dim=3), 300, seed=0)


W_TRUE = torch.tensor([0.5, -0.7, 0.5])


def _weak_learner(pool, **kw):
    options = dict(likelihood="weak", delta=0.5, beta=3.0, batch_size=5, num_samples=100, w_true=W_TRUE)
    options.update(kw)
    return ActiveLearner(pool, **options)


def test_a_learner_with_a_weak_user_improves_its_alignment(lds_pool):
    learner = _weak_learner(lds_pool)
    assert learner.objective_name == "information_gain" and learner.likelihood == "weak"
    assert learner.config()["likelihood_options"] == {"delta": 0.5}
    assert learner.make_objective(unit_rows(4, 3)).delta == 0.5
    user = SimulatedUser(W_TRUE, kind="weak", beta=3.0, delta=0.5, seed=0)
    records = learner.run(user, 40)
    answers = [a for r in records for a in r.answers]
    assert 0 in answers and 1 in answers and -1 in answers
    assert records[-1].alignment > max(records[0].alignment, 0.9)


def test_save_and_load_round_trip_ties(lds_pool, tmp_path):
    learner = _weak_learner(lds_pool)
    user = SimulatedUser(W_TRUE, kind="weak", beta=3.0, delta=0.5, seed=1)
    batch = learner.ask()
    learner.tell(batch.ids, [0, 1, 0, -1, 0])
    records = learner.run(user, 10)
    path = tmp_path / "weak.safetensors"
    learner.save(path, user=user, records=records)
    loaded = ActiveLearner.load(path, lds_pool)
    assert loaded.noise.delta == 0.5 and loaded.config() == learner.config()
    assert torch.equal(loaded.data()[1], learner.data()[1]) and 0 in loaded.data()[1].tolist()
    assert 0.0 in loaded.chain_state.answers.tolist()
    a, b = learner.ask(), loaded.ask()
    assert torch.equal(a.indices, b.indices)
    from torchpref.learner import load_checkpoint

    saved_user = load_checkpoint(path, lds_pool).user
    assert saved_user.kind == "weak" and saved_user.delta == 0.5
    # a softmax learner refuses a file whose answers hold ties
    state = learner.state_dict()
    other = ActiveLearner(lds_pool, batch_size=5, num_samples=100, seed=0)
    state["config"] = other.config()
    with pytest.raises(ValidationError, match=r"answers must be in \(-1, 1\)"):
        other.load_state_dict(state)


def test_the_learner_refuses_what_cannot_work(lds_pool):
    softmax = ActiveLearner(lds_pool, batch_size=2, num_samples=50)
    with pytest.raises(ValidationError, match='ties need likelihood "weak"'):
        softmax.tell(softmax.ask().ids, [0, 1])
    with pytest.raises(
        UnsupportedError,
        match=r'no form for tie answers \(likelihood="weak"\); use objective="information_gain"',
    ):
        ActiveLearner(lds_pool, objective="volume_removal", likelihood="weak")
    with pytest.raises(UnsupportedError, match='delta=0.5 is the tie threshold of likelihood="weak"'):
        ActiveLearner(lds_pool, likelihood="softmax", delta=0.5)
    with pytest.raises(UnsupportedError, match="set it there"):
        ActiveLearner(lds_pool, likelihood=WeakPreference(), delta=0.5)
    sampler = make_sampler("adaptive_metropolis", 3, likelihood=WeakPreference(delta=2.0))
    with pytest.raises(UnsupportedError, match="one noise model serves the whole run"):
        ActiveLearner(lds_pool, likelihood=WeakPreference(delta=1.0), sampler=sampler)
    learner = ActiveLearner(lds_pool, likelihood=WeakPreference(beta=2.0, delta=0.3), num_samples=50)
    assert learner.objective_name == "information_gain"
    assert learner.config()["likelihood_options"] == {"delta": 0.3}


# ---- the command line ----------------------------------------------------------------------


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


@pytest.mark.parametrize(
    "flags,message",
    [
        (["--weak", "--likelihood", "softmax"], "--weak answers need the weak likelihood"),
        (["--weak", "--likelihood", "paper"], "--weak answers need the weak likelihood"),
        (["--weak", "--objective", "volume_removal"], "no form for tie answers"),
        (["--weak", "--method", "nonbatch"], "--weak does not work with --method nonbatch"),
        (["--weak", "--delta", "0"], "--delta must be"),
        (["--delta", "2"], "--delta 2.0 is the tie threshold of --weak"),
        (["--user", "weak"], "needs --weak"),
    ],
)
def test_cli_weak_conflicts_are_one_line_errors(flags, message, capsys, cache):
    assert main(["run", "--quiet", "--pool-size", "100", "--queries", "10", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_cli_weak_run(tmp_path, capsys, cache):
    out = tmp_path / "run.json"
    args = ["--pool-size", "200", "--queries", "10", "--samples", "100", "--holdout", "0", "--quiet"]
    assert main(["run", *args, "--weak", "--delta", "0.5", "--user-beta", "2", "--out", str(out)]) == 0
    import json

    config = json.loads(out.read_text())["config"]
    assert (config["likelihood"], config["objective"], config["user"], config["delta"]) == (
        "weak",
        "information_gain",
        "weak",
        0.5,
    )
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "weak" in capsys.readouterr().out
