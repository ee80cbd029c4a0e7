"""What a learner with learned features learns: the options of ``ActiveLearner(features=...)``."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from torchpref.errors import UnknownNameError, ValidationError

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
        ensemble: E, members (initialisations and bootstrap resamples of the answers).
        pretrain: self-supervised pre-training of each member on the pool's trajectories.
        net_options: options of the net (``hidden``, ``layers``, ...).
        train: how each member is fitted (:class:`~torchpref.features.training.TrainConfig`).
        trajectories: ``"auto"`` (the pool's stored table if any, else re-simulate),
            ``"stored"`` or ``"simulate"``.
        chunk: trajectories simulated and embedded at once.

    >>> Learned(ensemble=5).feature_dim
    4
    """

    net: str = "mlp"
    feature_dim: int = 4
    ensemble: int = 3
    pretrain: bool = False
    net_options: dict[str, Any] | None = None
    train: TrainConfig = field(default_factory=TrainConfig)
    trajectories: str = "auto"
    chunk: int = 8192

    def options(self) -> dict[str, Any]:
        """The fields as keyword arguments of :class:`~torchpref.features.NeuralActiveLearner`."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


FEATURE_KINDS = ("learned", "task")


def learned_spec(features: str | Learned | None) -> Learned | None:
    """The :class:`Learned` spec ``features`` asks for, or None for the task's own features.

    Raises:
        UnknownNameError: a name other than ``"task"`` or ``"learned"``.
        ValidationError: neither a name nor a :class:`Learned`.
    """
    if features is None or isinstance(features, Learned):
        return features
    if not isinstance(features, str):
        raise ValidationError(
            "features must be 'task', 'learned' or a torchpref.features.Learned, "
            f"got {type(features).__name__}"
        )
    if features not in FEATURE_KINDS:
        raise UnknownNameError(f"unknown features '{features}'; known: {', '.join(FEATURE_KINDS)}")
    return Learned() if features == "learned" else None


__all__ = ["FEATURE_KINDS", "Learned", "learned_spec"]
