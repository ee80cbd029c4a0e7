"""What a learner with learned features learns: the options of ``ActiveLearner(features=...)``.

:class:`Learned` is the object a library caller passes; a learner spec
(:class:`~torchpref.spec.LearnerSpec`, its ``features`` and learned options) makes one with
:meth:`~torchpref.spec.LearnerSpec.features_object`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from torchpref.errors import UnknownNameError, ValidationError
from torchpref.spec_rules import DEFAULT_FEATURE_DIM, FEATURES

from .training import TrainConfig


@dataclass(frozen=True)
class Learned:
    """Learned features for :class:`~torchpref.ActiveLearner`: ``r(xi) = w . f_theta(xi)``.

    ``ActiveLearner(pool, features=Learned(...))`` (or ``features="learned"`` for the defaults)
    gives a :class:`~torchpref.features.NeuralActiveLearner`, which trains an ensemble of
    feature maps from the answers and chooses batches in their learned space.

    Attributes:
        net: learned feature net, a :data:`~torchpref.features.FEATURE_NETS` name (``"mlp"``,
            ``"conv"``).
        feature_dim: ``d``, learned features per member.
        ensemble: E, members (different initialisations and orders of the answers).
        pretrain: self-supervised pre-training of each member on the pool's trajectories.
        net_options: options of the net (``hidden``, ``layers``, ...).
        train: how each member is fitted (:class:`~torchpref.features.training.TrainConfig`).
        trajectories: ``"auto"`` (the pool's stored table if any, else re-simulate),
            ``"stored"`` or ``"simulate"``.
        chunk: trajectories simulated and embedded at once.
        disagreement: score queries by the whole ensemble's information gain, which adds how
            much the members disagree (None: with information gain under the softmax model).
        bayesian_head: sample each member's head weights from their posterior (False: each
            member's fitted head alone).

    >>> Learned(ensemble=5).feature_dim
    4
    """

    net: str = "mlp"
    feature_dim: int = DEFAULT_FEATURE_DIM["learned"]
    ensemble: int = 3
    pretrain: bool = False
    net_options: dict[str, Any] | None = None
    train: TrainConfig = field(default_factory=TrainConfig)
    trajectories: str = "auto"
    chunk: int = 8192
    disagreement: bool | None = None
    bayesian_head: bool = True

    def options(self) -> dict[str, Any]:
        """The fields as keyword arguments of :class:`~torchpref.features.NeuralActiveLearner`."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


# the learned part of residual features: small (it repairs, it does not replace)
RESIDUAL_NET = {"hidden": 16, "layers": 1}


@dataclass(frozen=True)
class Residual(Learned):
    """Residual features: the task's own features, standardised, plus a small learned part.

    ``psi = [standardised phi(xi), g_theta(xi)]`` with ``feature_dim`` (1 or 2) learned
    outputs (by default of a per-step MLP with one hidden layer of 16, :data:`RESIDUAL_NET`),
    whose head weights have a tighter prior (``TrainConfig.learned_decay``), so the reward
    falls back to the hand-crafted one when ``g_theta`` is of no use. The other attributes are
    those of :class:`Learned`.

    >>> Residual().feature_dim, Residual().options()["residual"]
    (1, True)
    """

    feature_dim: int = DEFAULT_FEATURE_DIM["residual"]
    net_options: dict[str, Any] | None = field(default_factory=lambda: dict(RESIDUAL_NET))

    def options(self) -> dict[str, Any]:
        """The fields as keyword arguments of :class:`~torchpref.features.NeuralActiveLearner`."""
        return {**super().options(), "residual": True}


FEATURE_KINDS = tuple(sorted(FEATURES))  # the learner spec's kinds of features


def learned_spec(features: str | Learned | None) -> Learned | None:
    """The :class:`Learned` spec ``features`` asks for, or None for the task's own features.

    Raises:
        UnknownNameError: a name other than ``"task"``, ``"learned"`` or ``"residual"``.
        ValidationError: neither a name nor a :class:`Learned`.
    """
    if features is None or isinstance(features, Learned):
        return features
    if not isinstance(features, str):
        raise ValidationError(
            "features must be 'task', 'learned', 'residual' or a torchpref.features.Learned, "
            f"got {type(features).__name__}"
        )
    if features not in FEATURE_KINDS:
        raise UnknownNameError(f"unknown features '{features}'; known: {', '.join(FEATURE_KINDS)}")
    return {"learned": Learned(), "residual": Residual()}.get(features)


__all__ = ["FEATURE_KINDS", "RESIDUAL_NET", "Learned", "Residual", "learned_spec"]
