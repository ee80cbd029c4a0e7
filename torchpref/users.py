"""Users answer queries: ``+1`` when they prefer A, ``-1`` when they prefer B."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch
from torch import Tensor

from .checks import as_float32, as_unit, check_matrix, check_positive
from .errors import UnknownNameError, ValidationError
from .registry import Registry

USERS: Registry[type[User]] = Registry("user")


class User(ABC):
    """Something that answers a batch of queries: ``answer(psi [b, d]) -> answers [b]``.

    :meth:`torchpref.ActiveLearner.run` takes one; subclass it for a human interface or
    another simulation.
    """

    @abstractmethod
    def answer(self, psi: Tensor) -> Tensor:
        """Answers to ``b`` queries given their ``psi [b, d]``: int64 ``answers [b]`` in {+1, -1}."""


def random_w_true(dim: int, seed: int = 0) -> Tensor:
    """A direction drawn uniformly on the unit sphere from ``seed``: ``w [d]`` float32."""
    g = torch.Generator().manual_seed(int(seed) + 7_919)  # stream apart from the learner's
    return as_unit(torch.randn(dim, generator=g, dtype=torch.float64)).float()


class SimulatedUser(User):
    """A simulated human with true weights ``w_true``.

    ``w_true`` is normalised to unit length, so the noise is set by ``beta`` alone.

    Args:
        w_true: ``[d]`` true reward weights (any non-zero length).
        kind: ``"softmax"`` (Bradley-Terry: ``P(+1) = sigmoid(beta w . psi)``) or
            ``"oracle"`` (always the sign of ``w . psi``; a tie answers +1).
        beta: rationality of the softmax user.
        seed: seeds the user's own generator (its noise).

    Raises:
        ValueError: a ``w_true`` that is not a vector, is all zeros, or holds NaN, infinite or
            float32-overflowing values (e.g. ``1e39``); an unknown ``kind``; a non-positive beta.

    >>> user = SimulatedUser(torch.tensor([2.0, 0.0]), kind="oracle")
    >>> user.w_true
    tensor([1., 0.])
    >>> user.answer(torch.tensor([[0.5, 1.0], [-0.2, 3.0]]))  # psi [b, d] -> answers [b]
    tensor([ 1, -1])
    """

    def __init__(self, w_true: Tensor, kind: str = "softmax", beta: float = 1.0, seed: int | None = None):
        w_true = as_float32(w_true, "w_true")
        if w_true.dim() != 1:
            raise ValidationError(f"w_true must be a vector, got shape {tuple(w_true.shape)}")
        if kind not in ("softmax", "oracle"):
            raise UnknownNameError(f"unknown user '{kind}'; known: oracle, softmax")
        check_positive(beta, "user beta")
        self.w_true = as_unit(w_true, "w_true")
        self.kind, self.beta = kind, float(beta)
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(int(seed))

    def state_dict(self) -> dict[str, Any]:
        """The user's state: tensors ``w_true [d]`` and ``generator`` (uint8), and ``kind``, ``beta``.

        >>> user = SimulatedUser(torch.tensor([1.0, 0.0]), seed=3)
        >>> copy = SimulatedUser.from_state_dict(user.state_dict())
        >>> psi = torch.randn(8, 2, generator=torch.Generator().manual_seed(0))
        >>> bool(torch.equal(user.answer(psi), copy.answer(psi)))
        True
        """
        return {
            "w_true": self.w_true.clone(),
            "generator": self.generator.get_state(),
            "kind": self.kind,
            "beta": self.beta,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Take the generator state :meth:`state_dict` returned, for a user of the same weights.

        Raises:
            ValidationError: the state is of a user with other weights, kind or beta.
        """
        same = (
            state["kind"] == self.kind
            and float(state["beta"]) == self.beta
            and torch.equal(torch.as_tensor(state["w_true"], dtype=torch.float32), self.w_true)
        )
        if not same:
            raise ValidationError("the saved user has other weights, kind or beta than this one")
        self.generator.set_state(state["generator"].to(torch.uint8))

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> SimulatedUser:
        """The user :meth:`state_dict` describes, its generator state included."""
        user = cls(state["w_true"], kind=state["kind"], beta=state["beta"])
        user.load_state_dict(state)
        return user

    @property
    def dim(self) -> int:
        """``d``, the length of ``w_true``."""
        return self.w_true.numel()

    def preference(self, psi: Tensor) -> Tensor:
        """The noiseless answer ``sign(w_true . psi)`` (ties +1): int64 ``answers [b]``."""
        check_matrix(psi, "psi", cols=self.dim)
        y = psi.to(self.w_true) @ self.w_true.to(psi.device)
        return torch.where(y >= 0, 1, -1).long()

    def answer(self, psi: Tensor) -> Tensor:
        """Answers to ``psi [b, d]``: int64 ``answers [b]`` in {+1, -1} (noisy for softmax)."""
        if self.kind == "oracle":
            return self.preference(psi)
        check_matrix(psi, "psi", cols=self.dim)
        p = torch.sigmoid(self.beta * (psi.detach().cpu().float() @ self.w_true))
        u = torch.rand(p.shape, generator=self.generator)
        return torch.where(u < p, 1, -1).long().to(psi.device)


USERS.add("softmax", SimulatedUser)
USERS.add("oracle", SimulatedUser)
