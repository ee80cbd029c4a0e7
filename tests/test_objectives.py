import math

import numpy as np
import pytest
import torch

from torchpref.objectives import OBJECTIVES, InformationGain, VolumeRemoval, make_objective, two_stage_scores

from .conftest import unit_rows


def brute_volume_removal(psi, W, likelihood, beta):
    out = []
    for p in psi.double().numpy():
        plus, minus = [], []
        for w in W.double().numpy():
            y = beta * float(w @ p)
            if likelihood == "paper":
                plus.append(1 - min(1.0, math.exp(y)))  # 1 - P(I=+1)
                minus.append(1 - min(1.0, math.exp(-y)))
            else:
                plus.append(1 - 1 / (1 + math.exp(-y)))
                minus.append(1 - 1 / (1 + math.exp(y)))
        out.append(min(np.mean(plus), np.mean(minus)))
    return np.array(out)


def brute_information_gain(psi, W, beta):
    out = []
    for p in psi.double().numpy():
        probs = [1 / (1 + math.exp(-beta * float(w @ p))) for w in W.double().numpy()]

        def h(q):
            return -sum(x * math.log(x) for x in (q, 1 - q) if x > 0)

        out.append(h(np.mean(probs)) - np.mean([h(q) for q in probs]))
    return np.array(out)


@pytest.mark.parametrize("likelihood", ["paper", "softmax"])
@pytest.mark.parametrize("beta", [1.0, 2.5])
def test_volume_removal_matches_brute_force(likelihood, beta):
    W = unit_rows(40, 3, seed=1, dtype=torch.float64)
    psi = torch.rand(30, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 4 - 2
    got = VolumeRemoval(W, likelihood=likelihood, beta=beta, chunk=7)(psi)
    np.testing.assert_allclose(got.numpy(), brute_volume_removal(psi, W, likelihood, beta), atol=1e-12)


@pytest.mark.parametrize("beta", [1.0, 4.0])
def test_information_gain_matches_brute_force(beta):
    W = unit_rows(40, 3, seed=3, dtype=torch.float64)
    psi = torch.rand(30, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64) * 4 - 2
    got = InformationGain(W, beta=beta, chunk=8)(psi)
    np.testing.assert_allclose(got.numpy(), brute_information_gain(psi, W, beta), atol=1e-10)


def test_float32_paper_form_matches_float64():
    W = unit_rows(1000, 4, seed=5)
    psi = torch.rand(3000, 4, generator=torch.Generator().manual_seed(6)) * 2 - 1
    got = VolumeRemoval(W)(psi)
    ref = VolumeRemoval(W.double())(psi.double())
    assert got.dtype == torch.float32
    assert (got.double() - ref).abs().max() < 1e-5


def test_values_are_means_and_do_not_scale_with_M():
    W = unit_rows(200, 3, seed=7)
    psi = torch.rand(50, 3, generator=torch.Generator().manual_seed(8)) * 2 - 1
    for name in OBJECTIVES.names():
        once = make_objective(name, W)(psi)
        twice = make_objective(name, torch.cat([W, W]))(psi)
        torch.testing.assert_close(once, twice, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "name,likelihood",
    [("volume_removal", "paper"), ("volume_removal", "softmax"), ("information_gain", "softmax")],
)
def test_prefers_informative_query_over_predictable_one(name, likelihood):
    # Samples split between w = e1 and w = -e1 disagree about e1-queries and agree about e2-queries
    # (all samples have a positive second component).
    W = torch.tensor([[0.6, 0.8], [-0.6, 0.8]]).repeat(50, 1)
    informative = torch.tensor([[3.0, 0.0]])  # half the samples answer A, half B
    predictable = torch.tensor([[0.0, 3.0]])  # every sample answers A
    objective = make_objective(name, W, likelihood=likelihood)
    assert objective(informative) > objective(predictable) + 0.05


def test_paper_form_has_no_degenerate_maximum_at_zero():
    W = unit_rows(100, 3, seed=9)
    assert float(VolumeRemoval(W)(torch.zeros(1, 3))) == 0.0
    # the Bradley-Terry form reaches its maximum 0.5 at psi = 0: pools must exclude such pairs
    assert float(VolumeRemoval(W, likelihood="softmax")(torch.zeros(1, 3))) == pytest.approx(0.5)


def test_gradients_flow_for_the_optimiser():
    W = unit_rows(64, 3, seed=10, dtype=torch.float64)
    psi = torch.rand(5, 3, generator=torch.Generator().manual_seed(11), dtype=torch.float64) - 0.5
    for name, lik in [
        ("volume_removal", "paper"),
        ("volume_removal", "softmax"),
        ("information_gain", "softmax"),
    ]:
        p = psi.clone().requires_grad_(True)
        make_objective(name, W, likelihood=lik)(p).sum().backward()
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_two_stage_shortlist_is_exact_and_finds_the_top():
    # a posterior-like sample cloud around one direction
    g = torch.Generator().manual_seed(12)
    W = torch.nn.functional.normalize(
        torch.tensor([0.5, -0.5, 0.5, 0.5]) + torch.randn(1000, 4, generator=g), dim=1
    )
    psi = torch.rand(20000, 4, generator=g) * 2 - 1
    objective = VolumeRemoval(W)
    exact = objective(psi)
    values, index = two_stage_scores(
        objective, psi, keep=5000, subset=200, generator=torch.Generator().manual_seed(0)
    )
    torch.testing.assert_close(values[index], exact[index])
    assert torch.isinf(values).sum() == 20000 - 5000
    top = set(torch.topk(exact, 200).indices.tolist())
    assert top <= set(index.tolist())


def test_errors_name_the_problem():
    W = unit_rows(10, 3)
    with pytest.raises(ValueError, match="psi must have 3 columns"):
        VolumeRemoval(W)(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="NaN or infinite"):
        VolumeRemoval(W)(torch.tensor([[math.inf, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="unknown likelihood"):
        VolumeRemoval(W, likelihood="probit")
    with pytest.raises(ValueError, match="unknown objective 'entropy'"):
        make_objective("entropy", W)
    with pytest.raises(ValueError, match="samples must be 2-D"):
        VolumeRemoval(torch.zeros(3))


def test_objective_follows_its_samples_device():
    W = unit_rows(10, 3)
    objective = VolumeRemoval(W).to("cpu")
    assert objective.samples.device.type == "cpu"
    assert objective(torch.zeros(2, 3, dtype=torch.float64)).dtype == torch.float32


CASES = [("volume_removal", "paper"), ("volume_removal", "softmax"), ("information_gain", "softmax")]


@pytest.mark.parametrize("name,likelihood", CASES)
def test_fast_path_equals_the_differentiable_path(name, likelihood):
    # psi up to |y| ~ 100 reaches exp overflow (inf) and underflow (0): both stay exact
    W = unit_rows(300, 4, seed=13)
    g = torch.Generator().manual_seed(14)
    psi = torch.cat([torch.rand(400, 4, generator=g) * 2 - 1, torch.randn(200, 4, generator=g) * 40])
    objective = make_objective(name, W, likelihood=likelihood, beta=1.5)
    fast = objective(psi)
    reference = objective(psi.clone().requires_grad_(True)).detach()
    assert torch.isfinite(fast).all()
    torch.testing.assert_close(fast, reference, rtol=0, atol=2e-6)


@pytest.mark.parametrize("name,likelihood", CASES)
def test_scores_are_bit_identical_for_any_worker_count(name, likelihood):
    W = unit_rows(500, 4, seed=15)
    psi = torch.rand(3000, 4, generator=torch.Generator().manual_seed(16)) * 2 - 1
    one = make_objective(name, W, likelihood=likelihood, workers=1)(psi)
    two = make_objective(name, W, likelihood=likelihood, workers=2)(psi)
    assert torch.equal(one, two)
    # with_samples keeps the worker count
    assert make_objective(name, W, likelihood=likelihood, workers=2).with_samples(W[:10]).workers == 2


def test_information_gain_refuses_the_paper_likelihood():
    with pytest.raises(ValueError, match='defined for the softmax noise model.*likelihood="softmax"'):
        InformationGain(unit_rows(10, 3), likelihood="paper")
    with pytest.raises(ValueError, match="softmax noise model"):
        make_objective("information_gain", unit_rows(10, 3), likelihood="paper")


# The docstring examples run in tests/test_doctests.py.


@pytest.mark.parametrize("beta", [20.0, 50.0, 1e4])
def test_information_gain_stays_finite_when_every_sample_agrees(beta):
    # Samples around e1 all prefer A for psi = 3 e1: p = 1 exactly in float32, and the entropy
    # of a certain answer is 0 (a clamp to 1 - 1e-12 rounds to 1 and gave 0 * log 0 = NaN).
    g = torch.Generator().manual_seed(17)
    W = torch.nn.functional.normalize(
        torch.tensor([1.0, 0.0, 0.0]) + 0.1 * torch.randn(200, 3, generator=g), dim=1
    )
    psi = torch.cat(
        [torch.tensor([[3.0, 0.0, 0.0], [-3.0, 0.0, 0.0]]), torch.rand(20, 3, generator=g) * 4 - 2]
    )
    for grad in (False, True):
        p = psi.clone().requires_grad_(grad)
        values = InformationGain(W, beta=beta)(p)
        assert torch.isfinite(values).all() and (values >= -1e-6).all()
        assert values[:2].abs().max() < 1e-5  # a certain answer carries no information
