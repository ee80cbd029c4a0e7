"""Noise models: the probability of a human answer given reward weights w.

With ``y = I * w . psi`` (``I = +1`` when A is preferred, ``-1`` for B):

- ``softmax`` (Bradley-Terry): ``P(I | w) = sigmoid(beta * y)``;
- ``paper`` (the paper's sampling approximation): ``P(I | w) = min(1, exp(beta * y))``,
  i.e. ``log P = -relu(-beta * y)``;
- ``weak`` (Biyik et al. 2019, "Asking Easy Questions"): answers ``+1``, ``-1`` or ``0``
  ("about the same"). With ``Delta = beta * w . psi`` and a threshold ``delta > 0``:
  ``P(+1) = sigmoid(Delta - delta)``, ``P(-1) = sigmoid(-Delta - delta)`` and
  ``P(0) = 1 - P(+1) - P(-1)``.

Every model gives the strict answers' ``log_lik(y)``; only a model whose ``supports_ties`` is
true gives the ties' ``log_lik_tie(u)`` (``u = w . psi``) and accepts ``0`` in ``log_prob``.
"""

from __future__ import annotations

import hashlib
import inspect
import math
import threading
from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .checks import check_answers, check_matrix, check_positive
from .errors import UnsupportedError, ValidationError
from .registry import Registry

NOISE_MODELS: Registry[type[NoiseModel]] = Registry("likelihood")


class NoiseModel(nn.Module):
    """Base class: subclasses implement ``log_lik(y)`` elementwise, numerically safe.

    A model with ties (``supports_ties = True``) also implements ``log_lik_tie(u)``.

    Args:
        beta: rationality; larger is less noisy.
    """

    name = ""
    supports_ties = False  # whether answers may be 0 ("about the same")

    def __init__(self, beta: float = 1.0):
        super().__init__()
        check_positive(beta, "beta")
        self.beta = float(beta)

    def log_lik(self, y: Tensor) -> Tensor:
        """``log P(I | w)`` for ``y = I * w . psi`` of any shape (same shape out)."""
        raise NotImplementedError

    def log_lik_tie(self, u: Tensor) -> Tensor:
        """``log P(0 | w)`` for ``u = w . psi`` of any shape (same shape out); symmetric in ``u``.

        Raises:
            UnsupportedError: the model has no tie answers (only ``"weak"`` has).
        """
        raise UnsupportedError(
            f'the "{self.name}" noise model has no tie answers (0, "about the same"); '
            'use likelihood "weak" for them'
        )

    def prob(self, y: Tensor) -> Tensor:
        """``P(I | w)`` for ``y = I * w . psi``."""
        return self.log_lik(y).exp()

    def options(self) -> dict[str, float]:
        """The model's constructor options besides ``beta`` (``{}``; ``{"delta": ...}`` for weak)."""
        return {}

    def check_answers(self, answers: Tensor, n: int) -> Tensor:
        """``answers [n]`` checked for this model: ``+1`` / ``-1``, and ``0`` where ties are supported.

        Raises:
            ValidationError: other values, a wrong shape, or ties for a model without them.
            TorchprefTypeError: not a tensor, or booleans.
        """
        if (
            not self.supports_ties
            and isinstance(answers, Tensor)
            and answers.dtype != torch.bool
            and answers.dim() == 1
            and bool((answers == 0).any())
        ):
            raise ValidationError(
                f'answers must be in (-1, 1) for the "{self.name}" noise model, got '
                f'{int((answers == 0).sum())} tie(s) (0, "about the same"); ties need likelihood "weak"'
            )
        return check_answers(answers, n, allow_ties=self.supports_ties)

    def log_prob(self, psi: Tensor, answers: Tensor, W: Tensor) -> Tensor:
        """Log-likelihood of all answers under each weight sample.

        Args:
            psi: ``[n, d]`` feature differences of the answered queries.
            answers: ``[n]`` answers in {+1, -1}, or {+1, -1, 0} for a model with ties.
            W: ``[M, d]`` weight samples.

        Returns:
            ``M`` log-likelihoods (same dtype as ``W``).

        Raises:
            ValidationError: answers outside those values (``0`` for a model without ties).
        """
        check_matrix(psi, "psi")
        self.check_answers(answers, psi.shape[0])
        u = W @ psi.to(W.dtype).T  # M x n
        a = answers.to(W.dtype)
        strict = self.log_lik(u * a)
        if not self.supports_ties:
            return strict.sum(-1)
        return torch.where(a == 0, self.log_lik_tie(u), strict).sum(-1)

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


@NOISE_MODELS.register("weak")
class WeakPreference(NoiseModel):
    """Weak preferences with "about the same" answers (Biyik et al. 2019, "Asking Easy Questions").

    With ``Delta = beta * w . psi`` and the threshold ``delta``: ``P(+1) = sigmoid(Delta - delta)``,
    ``P(-1) = sigmoid(-Delta - delta)``, ``P(0) = 1 - P(+1) - P(-1)``; a larger ``delta``
    widens the band of queries answered "about the same".

    Args:
        beta: rationality; larger is less noisy.
        delta: the tie threshold, ``> 0``.

    >>> model = WeakPreference(beta=1.0, delta=1.0)
    >>> model.log_probs(torch.tensor([0.0, 2.0])).exp()  # u = w . psi -> [P(+1), P(-1), P(0)]
    tensor([[0.2689, 0.2689, 0.4621],
            [0.7311, 0.0474, 0.2215]])
    """

    name = "weak"
    supports_ties = True

    def __init__(self, beta: float = 1.0, delta: float = 1.0):
        super().__init__(beta)
        check_positive(delta, "delta")
        self.delta = float(delta)

    def log_lik(self, y: Tensor) -> Tensor:
        """``log sigmoid(beta * y - delta)`` for strict answers, ``y = I * w . psi``, elementwise."""
        return F.logsigmoid(self.beta * y - self.delta)

    def log_lik_tie(self, u: Tensor) -> Tensor:
        """``log P(0 | w)`` for ``u = w . psi``, elementwise; finite for any finite ``u``.

        See :func:`weak_log_tie`.
        """
        return weak_log_tie(self.beta * u, self.delta)

    def log_probs(self, u: Tensor) -> Tensor:
        """``[..., 3]`` log-probabilities of ``(+1, -1, 0)`` for ``u = w . psi`` of shape ``[...]``."""
        return weak_log_probs(self.beta * u, self.delta)

    def options(self) -> dict[str, float]:
        """``{"delta": delta}``."""
        return {"delta": self.delta}

    def extra_repr(self) -> str:
        """``beta=..., delta=...`` for the module's repr."""
        return f"beta={self.beta}, delta={self.delta}"


def weak_log_tie(Delta: Tensor, delta: float) -> Tensor:
    """``log P(0)`` of the weak model for ``Delta = beta * w . psi`` of any shape (same shape out).

    With ``a = |Delta|``: ``P(0) = sigmoid(delta - a) - sigmoid(-delta - a)``, i.e.
    ``log P(0) = (delta - a) + logsigmoid(a - delta) + logsigmoid(a + delta)
    + log(-expm1(-2 delta))``: no cancellation for large ``a`` or small ``delta``, finite for
    any finite ``Delta`` and ``delta > 0``.

    >>> weak_log_tie(torch.tensor([0.0, 1e4]), 1e-6)
    tensor([   -14.5087, -10013.1221])
    """
    a = Delta.abs()
    return (delta - a) + F.logsigmoid(a - delta) + F.logsigmoid(a + delta) + math.log(-math.expm1(-2 * delta))


def weak_log_probs(Delta: Tensor, delta: float) -> Tensor:
    """``[..., 3]`` log-probabilities of the answers ``(+1, -1, 0)`` for ``Delta [...]`` (``beta * w . psi``).

    ``log sigmoid(Delta - delta)``, ``log sigmoid(-Delta - delta)`` and :func:`weak_log_tie`.
    """
    return torch.stack(
        [F.logsigmoid(Delta - delta), F.logsigmoid(-Delta - delta), weak_log_tie(Delta, delta)], -1
    )


def make_noise_model(name: str, beta: float = 1.0, **options: float) -> NoiseModel:
    """A noise model by registry name (``"softmax"``, ``"paper"`` or ``"weak"``).

    ``options`` are the model's own (``delta`` for ``"weak"``); one it does not take is an error.

    >>> model = make_noise_model("softmax", beta=2.0)
    >>> model, model.prob(torch.tensor([0.0, 1.0]))  # y = I * w . psi
    (BradleyTerry(beta=2.0), tensor([0.5000, 0.8808]))
    >>> make_noise_model("weak", delta=0.5)
    WeakPreference(beta=1.0, delta=0.5)
    """
    cls = NOISE_MODELS.get(name)
    valid = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "beta")]
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise UnsupportedError(
            f"unknown option(s) {', '.join(unknown)} for likelihood '{name}'; "
            f"valid: {', '.join(valid) or 'none besides beta'}"
        )
    return cls(beta=beta, **options)


def reference_beta(psi: Tensor, num_directions: int = 256, max_rows: int = 8192) -> float:
    """The pool's reference rationality: ``1 / median |u . psi|`` over its rows and random unit ``u``.

    At this beta a typical query's answer is ``sigmoid(1) = 73%`` predictable for a typical
    direction, whatever the scale of the task's features; the prior of an inferred beta is
    set relative to it, so that one default means the same on every task. Deterministic: up
    to ``max_rows`` evenly spaced rows and ``num_directions`` directions from a fixed seed.
    Remembered by the content of the rows it uses (the last 32 pools): a study builds a learner
    per participant on one pool, and the median costs about 30 ms at K = 50 000.

    Args:
        psi: ``[K, d]`` feature differences of the pool (any float dtype, any device).
        num_directions: random unit directions ``u``.
        max_rows: the most rows of ``psi`` used.

    Returns:
        A positive float.

    Raises:
        ValidationError: an empty pool, or one whose rows are all zero.

    >>> reference_beta(torch.tensor([[2.0, 0.0], [0.0, -2.0]])) < reference_beta(torch.tensor([[0.2, 0.0]]))
    True
    """
    check_matrix(psi, "psi")
    if psi.shape[0] == 0:
        raise ValidationError("reference_beta needs a pool with at least one query")
    rows = psi[torch.linspace(0, psi.shape[0] - 1, min(max_rows, psi.shape[0])).long()]
    rows = rows.detach().cpu().contiguous()
    digest = hashlib.blake2b(rows.view(torch.uint8).numpy().tobytes(), digest_size=16).digest()
    key = (digest, str(rows.dtype), tuple(rows.shape), num_directions)
    with _REFERENCE_LOCK:
        if key in _REFERENCE_BETAS:
            _REFERENCE_BETAS.move_to_end(key)
            return _REFERENCE_BETAS[key]
    u = torch.randn(
        num_directions, psi.shape[1], generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    u = u / u.norm(dim=1, keepdim=True)
    median = float((rows.double() @ u.T).abs().median())
    if not median > 0:
        raise ValidationError("reference_beta needs a pool whose queries differ (every psi here is 0)")
    with _REFERENCE_LOCK:
        _REFERENCE_BETAS[key] = 1.0 / median
        if len(_REFERENCE_BETAS) > 32:
            _REFERENCE_BETAS.popitem(last=False)
    return 1.0 / median


# (digest of the rows used, their dtype and shape, num_directions) -> reference beta, newest last
_REFERENCE_BETAS: OrderedDict[tuple[bytes, str, tuple[int, ...], int], float] = OrderedDict()
_REFERENCE_LOCK = threading.Lock()  # a study's threads build learners at the same time


def reference_metric(psi: Tensor) -> Tensor:
    """How the pool's answers scale with the direction of ``w``: ``A = d C / trace(C)``.

    ``C`` is the pool's second moment of ``psi``, so ``u' A u`` is the mean square of
    ``u . psi`` at a unit direction ``u`` relative to its average over directions (1 on a pool
    whose features spread alike; far from 1 where one feature's spread dominates; where ``C`` is
    singular, a feature that never varies, it gains ``1e-6`` of its mean eigenvalue on the
    diagonal, so ``A`` is always positive-definite). The prior
    of an inferred beta divides its median by ``sqrt(u' A u)`` (the sampler's
    ``beta_metric``), so the prior expects one agreement with the oracle on every direction.
    Deterministic; every row counts (one ``[d, d]`` product).

    Args:
        psi: ``[K, d]`` feature differences of the pool (any float dtype, any device).

    Returns:
        ``[d, d]`` float64 CPU tensor, symmetric positive-definite with trace ``d``.

    Raises:
        ValidationError: an empty pool, or one whose rows are all zero.

    >>> reference_metric(torch.tensor([[3.0, 0.0], [0.0, 1.0]]))
    tensor([[1.8000, 0.0000],
            [0.0000, 0.2000]], dtype=torch.float64)
    """
    check_matrix(psi, "psi")
    if psi.shape[0] == 0:
        raise ValidationError("reference_metric needs a pool with at least one query")
    rows = psi.detach().cpu().double()
    C = rows.T @ rows / rows.shape[0]
    mean = float(C.trace()) / C.shape[0]
    if not mean > 0:
        raise ValidationError("reference_metric needs a pool whose queries differ (every psi here is 0)")
    if float(torch.linalg.eigvalsh(C)[0]) <= 1e-9 * mean:  # a feature that never varies
        C = C + 1e-6 * mean * torch.eye(C.shape[0], dtype=C.dtype)
    return C * (C.shape[0] / C.trace())


def answer_probability(psi: Tensor, W: Tensor, beta: float = 1.0) -> Tensor:
    """``P(I = +1 | w)`` under Bradley-Terry: ``psi [N, d]``, ``W [M, d]`` -> ``[N, M]``.

    >>> answer_probability(torch.tensor([[1.0, 0.0]]), torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    tensor([[0.7311, 0.5000]])
    """
    return torch.sigmoid(beta * psi @ W.T)
