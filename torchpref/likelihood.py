"""Noise models: the probability of a human answer given reward weights w.

With ``y = I * w . psi`` (``I = +1`` when A is preferred, ``-1`` for B):

- ``softmax`` (Bradley-Terry): ``P(I | w) = sigmoid(beta * y)``;
- ``paper`` (the paper's sampling approximation): ``P(I | w) = min(1, exp(beta * y))``,
  i.e. ``log P = -relu(-beta * y)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .checks import check_answers, check_matrix, check_positive
from .registry import Registry

NOISE_MODELS: Registry[type[NoiseModel]] = Registry("likelihood")


class NoiseModel(nn.Module):
    """Base class: subclasses implement ``log_lik(y)`` elementwise, numerically safe.

    Args:
        beta: rationality; larger is less noisy.
    """

    name = ""

    def __init__(self, beta: float = 1.0):
        super().__init__()
        check_positive(beta, "beta")
        self.beta = float(beta)

    def log_lik(self, y: Tensor) -> Tensor:
        """``log P(I | w)`` for ``y = I * w . psi`` of any shape (same shape out)."""
        raise NotImplementedError

    def prob(self, y: Tensor) -> Tensor:
        """``P(I | w)`` for ``y = I * w . psi``."""
        return self.log_lik(y).exp()

    def log_prob(self, psi: Tensor, answers: Tensor, W: Tensor) -> Tensor:
        """Log-likelihood of all answers under each weight sample.

        Args:
            psi: ``[n, d]`` feature differences of the answered queries.
            answers: ``[n]`` answers in {+1, -1}.
            W: ``[M, d]`` weight samples.

        Returns:
            ``M`` log-likelihoods (same dtype as ``W``).
        """
        check_matrix(psi, "psi")
        check_answers(answers, psi.shape[0])
        y = (W @ psi.to(W.dtype).T) * answers.to(W.dtype)
        return self.log_lik(y).sum(-1)

    def extra_repr(self) -> str:
        """``beta=...`` for the module's repr."""
        return f"beta={self.beta}"


@NOISE_MODELS.register("softmax")
class BradleyTerry(NoiseModel):
    """Bradley-Terry / softmax answers: ``P(I | w) = sigmoid(beta * I * w . psi)``."""

    name = "softmax"

    def log_lik(self, y: Tensor) -> Tensor:
        """``log sigmoid(beta * y)``, elementwise."""
        return F.logsigmoid(self.beta * y)


@NOISE_MODELS.register("paper")
class PaperApproximation(NoiseModel):
    """The paper's approximation ``min(1, exp(beta * I * w . psi))``.

    Answers consistent with w cost nothing, inconsistent ones decay exponentially.
    """

    name = "paper"

    def log_lik(self, y: Tensor) -> Tensor:
        """``min(0, beta * y)``, elementwise."""
        return -F.relu(-self.beta * y)


def make_noise_model(name: str, beta: float = 1.0) -> NoiseModel:
    """A noise model by registry name (``"softmax"`` or ``"paper"``).

    >>> model = make_noise_model("softmax", beta=2.0)
    >>> model, model.prob(torch.tensor([0.0, 1.0]))  # y = I * w . psi
    (BradleyTerry(beta=2.0), tensor([0.5000, 0.8808]))
    """
    return NOISE_MODELS.get(name)(beta=beta)


def answer_probability(psi: Tensor, W: Tensor, beta: float = 1.0) -> Tensor:
    """``P(I = +1 | w)`` under Bradley-Terry: ``psi [N, d]``, ``W [M, d]`` -> ``[N, M]``.

    >>> answer_probability(torch.tensor([[1.0, 0.0]]), torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    tensor([[0.7311, 0.5000]])
    """
    return torch.sigmoid(beta * psi @ W.T)
