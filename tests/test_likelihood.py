import math

import numpy as np
import pytest
import torch

from torchpref.likelihood import NOISE_MODELS, BradleyTerry, PaperApproximation, make_noise_model

from .conftest import unit_rows


def brute_log_prob(kind, psi, answers, W, beta):
    out = np.zeros(len(W))
    for m, w in enumerate(W.double().numpy()):
        for p, a in zip(psi.double().numpy(), answers.numpy()):
            y = beta * a * float(w @ p)
            if kind == "softmax":
                out[m] += math.log(1 / (1 + math.exp(-y)))
            else:
                out[m] += math.log(min(1.0, math.exp(y)))
    return out


@pytest.mark.parametrize("kind", ["softmax", "paper"])
@pytest.mark.parametrize("beta", [0.5, 1.0, 3.0])
def test_log_prob_matches_brute_force(kind, beta):
    g = torch.Generator().manual_seed(1)
    psi = torch.rand(7, 3, generator=g, dtype=torch.float64) * 2 - 1
    answers = torch.tensor([1, -1, 1, 1, -1, -1, 1])
    W = unit_rows(5, 3, seed=2, dtype=torch.float64)
    got = make_noise_model(kind, beta).log_prob(psi, answers, W)
    np.testing.assert_allclose(
        got.numpy(), brute_log_prob(kind, psi, answers, W, beta), rtol=1e-10, atol=1e-12
    )


def test_no_overflow_for_large_products():
    y = torch.tensor([-1e4, -50.0, 0.0, 50.0, 1e4])
    bt = BradleyTerry().log_lik(y)
    paper = PaperApproximation().log_lik(y)
    assert torch.isfinite(bt).all() and torch.isfinite(paper).all()
    assert bt[0] == pytest.approx(-1e4) and bt[-1] == pytest.approx(0.0, abs=1e-6)
    assert paper.tolist() == [-1e4, -50.0, 0.0, 0.0, 0.0]


def test_beta_sharpens_bradley_terry():
    y = torch.tensor([0.5])
    assert BradleyTerry(beta=5).prob(y) > BradleyTerry(beta=1).prob(y) > 0.5


def test_registry_and_errors():
    assert NOISE_MODELS.names() == ["paper", "softmax", "weak"]
    with pytest.raises(ValueError, match="unknown likelihood 'logit'; known: paper, softmax, weak"):
        make_noise_model("logit")
    with pytest.raises(ValueError, match="beta must be positive"):
        BradleyTerry(beta=0)
    W = unit_rows(3, 2)
    with pytest.raises(ValueError, match="answers must be in"):
        BradleyTerry().log_prob(torch.ones(2, 2), torch.tensor([1, 2]), W)
    with pytest.raises(ValueError, match="NaN or infinite"):
        BradleyTerry().log_prob(torch.tensor([[math.nan, 0.0]]), torch.tensor([1]), W)
