"""Sampling many participants' posteriors together (``Sampler.sample_many``)."""

from __future__ import annotations

import pytest
import torch

from torchpref.errors import ValidationError
from torchpref.posterior import AdaptiveMetropolis, AdaptiveMetropolisChain, make_sampler, stack_samples

D = 3


def answered(n: int, seed: int, d: int = D, ties: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` random queries answered by a softmax user with a fixed ``w`` (ties if asked)."""
    g = torch.Generator().manual_seed(seed)
    w = torch.tensor([1.0, -0.5, 0.3][:d] + [0.0] * max(d - 3, 0))
    psi = torch.rand(n, d, generator=g) * 2 - 1
    answers = torch.where(torch.rand(n, generator=g) < torch.sigmoid(3 * psi @ w), 1.0, -1.0)
    if ties:
        answers[torch.rand(n, generator=g) < 0.3] = 0.0
    return psi, answers


def gens(seeds: list[int]) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(s) for s in seeds]


def assert_same(batched, single) -> None:
    # Bitwise equal on the CPU with one thread (see _log_lik); the tolerance only covers a
    # BLAS that rounds the batched product differently without flipping an acceptance.
    assert torch.allclose(batched.samples, single.samples, atol=1e-5, rtol=0)
    assert torch.allclose(batched.state.samples, single.state.samples, atol=1e-5, rtol=0)
    assert torch.equal(batched.state.psi, single.state.psi)
    assert torch.equal(batched.state.answers, single.state.answers)
    for key, value in single.diagnostics.items():
        assert batched.diagnostics[key] == pytest.approx(value, rel=1e-6, nan_ok=True), key


def test_one_participant_is_the_single_draw_exactly():
    sampler = AdaptiveMetropolis(D)
    psi, answers = answered(20, seed=0)
    [many] = sampler.sample_many([(psi, answers)], 150, gens([7]))
    single = sampler.sample(psi, answers, 150, torch.Generator().manual_seed(7))
    assert torch.equal(many.samples, single.samples)
    assert torch.equal(many.state.samples, single.state.samples)
    assert many.diagnostics == pytest.approx(single.diagnostics, nan_ok=True)


@pytest.mark.parametrize("prior", ["ball", "sphere"])
def test_each_participant_gets_its_own_single_draw(prior):
    # n = 0, 1, 7, 20 and 70 (two 64-answer chunks), one warm-started beside cold ones: two
    # warm-up lengths, so two batches.
    sampler = AdaptiveMetropolis(D, likelihood="softmax", prior=prior)
    ns = [0, 1, 7, 20, 70]
    data = [answered(n, seed=10 + n) for n in ns]
    first = sampler.sample(data[3][0][:15], data[3][1][:15], 150, torch.Generator().manual_seed(99))
    inits = [None, None, None, first.state, None]
    seeds = [1, 2, 3, 4, 5]
    many = sampler.sample_many(data, 150, gens(seeds), inits)
    assert [out.diagnostics["warm_started"] for out in many] == [0.0, 0.0, 0.0, 1.0, 0.0]
    assert {out.diagnostics["warmup"] for out in many} == {100.0, 300.0}
    for p, (psi, answers) in enumerate(data):
        single = sampler.sample(psi, answers, 150, torch.Generator().manual_seed(seeds[p]), init=inits[p])
        assert_same(many[p], single)
    assert stack_samples(many).shape == (5, 150, D)


def test_weak_participants_with_ties_match_their_single_draws():
    sampler = AdaptiveMetropolis(D, likelihood="weak")
    data = [answered(12, seed=1, ties=True), answered(0, seed=2), answered(30, seed=3, ties=True)]
    assert any(bool((a == 0).any()) for _, a in data)
    many = sampler.sample_many(data, 120, gens([4, 5, 6]))
    for p, (psi, answers) in enumerate(data):
        assert_same(many[p], sampler.sample(psi, answers, 120, torch.Generator().manual_seed(4 + p)))


def test_a_participant_does_not_depend_on_who_else_is_in_the_batch():
    sampler = AdaptiveMetropolis(D, diagnostics=False)
    target = answered(9, seed=5)
    alone = sampler.sample_many([target], 100, gens([3]))[0]
    crowd = sampler.sample_many([answered(40, seed=6), target, answered(2, seed=7)], 100, gens([1, 3, 2]))
    assert torch.allclose(crowd[1].samples, alone.samples, atol=1e-5, rtol=0)


def test_batched_and_single_draws_agree_in_distribution():
    # Over 6 seeds, the batched draw's posterior mean of each participant lies within 0.05 of
    # the single draw's (with the same seeds the draws are equal; with other seeds the
    # Monte-Carlo error of a mean of 200 samples at ESS ~ 100 is about 0.03 per coordinate,
    # and both runs average 6 seeds: a 0.05 band is over 4 standard errors).
    sampler = AdaptiveMetropolis(D, likelihood="softmax", diagnostics=False)
    data = [answered(n, seed=20 + n) for n in (5, 25, 60)]
    batched = torch.zeros(3, D)
    single = torch.zeros(3, D)
    for seed in range(6):
        out = sampler.sample_many(data, 200, gens([100 * seed + p for p in range(3)]))
        batched += stack_samples(out).mean(1) / 6
        for p, (psi, answers) in enumerate(data):
            g = torch.Generator().manual_seed(10_000 + 100 * seed + p)  # independent seeds
            single[p] += sampler.sample(psi, answers, 200, g).samples.mean(0) / 6
    assert (batched - single).abs().max() < 0.05


@pytest.mark.parametrize("name", ["adaptive_metropolis_chain", "nuts"])
def test_the_loop_path_equals_separate_calls(name):
    options = {"burn_in": 50, "thin": 2} if name == "adaptive_metropolis_chain" else {"warmup": 30}
    sampler = make_sampler(name, 2, "softmax", **options)
    data = [answered(4, seed=1, d=2), answered(0, seed=2, d=2)]
    many = sampler.sample_many(data, 30, gens([8, 9]))
    for p, (psi, answers) in enumerate(data):
        single = sampler.sample(psi, answers, 30, torch.Generator().manual_seed(8 + p))
        assert torch.equal(many[p].samples, single.samples)


def test_no_participants_give_no_samples():
    assert AdaptiveMetropolis(D).sample_many([], 100, []) == []


def test_mismatched_inputs_are_named():
    sampler = AdaptiveMetropolis(D)
    data = [answered(3, seed=1), answered(4, seed=2)]
    with pytest.raises(ValidationError, match="2 data pairs, 1 generators and 2 inits"):
        sampler.sample_many(data, 100, gens([1]))
    with pytest.raises(ValidationError, match="2 data pairs, 2 generators and 3 inits"):
        sampler.sample_many(data, 100, gens([1, 2]), [None, None, None])
    g = torch.Generator().manual_seed(0)
    with pytest.raises(ValidationError, match="participants 0 and 1 share one generator"):
        sampler.sample_many(data, 100, [g, g])
    with pytest.raises(TypeError, match="generators must be a sequence"):
        sampler.sample_many(data, 100, g)
    with pytest.raises(TypeError, match="data must be a sequence"):
        sampler.sample_many(torch.zeros(2, 3, D), 100, gens([1, 2]))
    with pytest.raises(ValueError, match="participant 1: psi"):
        sampler.sample_many([data[0], (torch.zeros(2, D + 1), torch.ones(2))], 100, gens([1, 2]))
    with pytest.raises(TypeError, match="participant 0: data entries must be"):
        sampler.sample_many([data[0][0]], 100, gens([1]))
    with pytest.raises(ValueError, match="participant 1"):
        sampler.sample_many([data[0], (data[1][0], torch.zeros(4))], 100, gens([1, 2]))  # no ties
    with pytest.raises(TypeError, match="participant 0: init must be a ChainState"):
        sampler.sample_many(data, 100, gens([1, 2]), [object(), None])
    with pytest.raises(ValidationError, match="stack_samples"):
        stack_samples([])


def test_other_samplers_check_the_same_way():
    sampler = AdaptiveMetropolisChain(D, burn_in=10, thin=1)
    with pytest.raises(ValidationError, match="1 data pairs, 2 generators"):
        sampler.sample_many([answered(3, seed=1)], 10, gens([1, 2]))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_the_batch_runs_on_cuda():
    sampler = AdaptiveMetropolis(D, likelihood="weak", device="cuda")
    data = [answered(n, seed=n, ties=True) for n in (0, 7, 30)]
    many = sampler.sample_many(data, 200, gens([1, 2, 3]))
    for p, out in enumerate(many):
        assert out.samples.device.type == "cuda" and out.state.samples.device.type == "cuda"
        single = sampler.sample(*data[p], 200, torch.Generator().manual_seed(1 + p))
        assert (out.samples.mean(0) - single.samples.mean(0)).abs().max() < 0.2
