"""The core tests again on CUDA: results equal the CPU's and nothing lands on the wrong device.
Skips cleanly where no GPU exists."""

import pytest
import torch

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")

from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs  # noqa: E402
from torchpref.likelihood import make_noise_model  # noqa: E402
from torchpref.objectives import InformationGain, VolumeRemoval, two_stage_scores  # noqa: E402
from torchpref.posterior import make_sampler  # noqa: E402
from torchpref.selectors import SELECTORS, select  # noqa: E402

from .conftest import random_pool, unit_rows  # noqa: E402


@pytest.mark.parametrize("kind", ["paper", "softmax"])
def test_likelihood_on_cuda_equals_cpu(kind):
    psi, _ = random_pool(K=50, d=4, seed=1)
    answers = torch.where(torch.arange(50) % 3 == 0, -1, 1)
    W = unit_rows(100, 4, seed=2)
    model = make_noise_model(kind, beta=2.0)
    cpu = model.log_prob(psi, answers, W)
    gpu = model.log_prob(psi.cuda(), answers.cuda(), W.cuda())
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "make",
    [
        lambda W: VolumeRemoval(W),
        lambda W: VolumeRemoval(W, likelihood="softmax"),
        lambda W: InformationGain(W),
    ],
)
def test_objectives_on_cuda_equal_cpu(make):
    psi, _ = random_pool(K=5000, d=4, seed=3)
    W = unit_rows(1000, 4, seed=4)
    cpu = make(W)(psi)
    gpu = make(W).to("cuda")(psi.cuda())
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-4, atol=1e-5)
    values, index = two_stage_scores(make(W).to("cuda"), psi.cuda(), keep=500)
    assert values.device.type == "cuda" and index.device.type == "cuda"


@pytest.mark.parametrize("method", SELECTORS.names())
def test_selectors_on_cuda_equal_cpu(method):
    psi, values = random_pool(K=2000, d=4, seed=2)
    cpu = select(method, psi, values, 10, generator=torch.Generator().manual_seed(0))
    gpu = select(method, psi.cuda(), values.cuda(), 10, generator=torch.Generator().manual_seed(0))
    assert gpu.device.type == "cuda"
    assert gpu.cpu().tolist() == cpu.tolist()


@pytest.mark.parametrize("name", ["adaptive_metropolis", "adaptive_metropolis_chain"])
def test_samplers_on_cuda(name):
    psi, _ = random_pool(K=30, d=3, seed=5)
    answers = torch.where(psi @ torch.tensor([1.0, 0.5, -0.5]) >= 0, 1, -1)
    options = {"burn_in": 1000, "thin": 2} if name == "adaptive_metropolis_chain" else {}
    out = make_sampler(name, 3, device="cuda", **options).sample(
        psi.cuda(), answers.cuda(), 300, generator=torch.Generator().manual_seed(0)
    )
    g = torch.Generator().manual_seed(0)
    cpu = make_sampler(name, 3, **options).sample(psi, answers, 300, generator=g)
    assert out.samples.device.type == "cuda"
    torch.testing.assert_close(out.samples.norm(dim=1).cpu(), torch.ones(300), rtol=1e-4, atol=1e-4)
    # the same posterior as the CPU's, seeded alike: its mean within 0.15 (seeds on the CPU
    # differ by up to 0.08 for the vectorised sampler)
    torch.testing.assert_close(out.samples.mean(0).cpu(), cpu.samples.mean(0), rtol=0, atol=0.15)


def test_learner_runs_on_cuda():
    pool = QueryPool.sample(envs.make("lds", dim=3), 2000, seed=0)
    runs = {}
    for device in ("cuda", "cpu"):
        user = SimulatedUser(torch.tensor([0.6, -0.64, 0.48]), kind="oracle")
        learner = ActiveLearner(pool, batch_size=10, num_samples=300, w_true=user.w_true, device=device)
        runs[device] = learner.run(user, 30)
        assert learner.pool.psi.device.type == device
    gpu, cpu = runs["cuda"], runs["cpu"]
    assert gpu[0].indices == cpu[0].indices  # the first batch is drawn before any answer
    # the CPU run reaches 0.997 to 1.0 over seeds 0-3; the GPU's within 0.05 of it
    assert abs(gpu[-1].alignment - cpu[-1].alignment) < 0.05
