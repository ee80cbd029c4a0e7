"""Feature maps over raw trajectories: hand-crafted (:class:`TaskFeatures`) and learned.

``FeatureMap.forward(states [N, T, s], actions [N, T, a] | None, lengths [N] | None) -> [N, d]``.
Learned maps (:data:`FEATURE_NETS`: ``"mlp"``, ``"conv"``) are trained from preference answers
by :class:`NeuralActiveLearner` (in :mod:`torchpref.learner.neural`, loaded lazily), which
``ActiveLearner(pool, features=Learned(...))`` gives.
"""

from __future__ import annotations

from typing import Any

from .maps import (
    FEATURE_NETS,
    ConvFeatures,
    FeatureMap,
    LearnedFeatures,
    MLPFeatures,
    Normaliser,
    ResidualFeatures,
    TaskFeatures,
    make_feature_net,
)
from .spec import Learned, Residual
from .trajectories import RawTrajectories, TrajectorySource, simulate_raw

_LAZY = {"NeuralActiveLearner", "HeldOut", "spearman"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from ..learner import neural

        return getattr(neural, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "FEATURE_NETS",
    "ConvFeatures",
    "FeatureMap",
    "HeldOut",
    "Learned",
    "LearnedFeatures",
    "MLPFeatures",
    "NeuralActiveLearner",
    "Normaliser",
    "RawTrajectories",
    "Residual",
    "ResidualFeatures",
    "TaskFeatures",
    "TrajectorySource",
    "make_feature_net",
    "simulate_raw",
    "spearman",
]
