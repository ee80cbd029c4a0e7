"""torchpref: batch active preference-based learning of reward functions in PyTorch.

Public names load lazily, so ``import torchpref`` is fast and pulls in no simulator, Pyro or
TensorBoard.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_NAMES = {
    "QueryPool": "torchpref.pool",
    "ActiveLearner": "torchpref.learner",
    "Batch": "torchpref.learner",
    "BatchRecord": "torchpref.learner",
    "SimulatedUser": "torchpref.users",
    "Callback": "torchpref.callbacks",
    "TensorBoardCallback": "torchpref.callbacks",
}
_MODULES = {
    "envs",
    "objectives",
    "selectors",
    "posterior",
    "likelihood",
    "pool",
    "learner",
    "users",
    "optim",
    "behaviour",
    "callbacks",
}

__all__ = sorted([*_NAMES, *_MODULES])


def __getattr__(name: str) -> Any:
    if name in _NAMES:
        return getattr(importlib.import_module(_NAMES[name]), name)
    if name in _MODULES:
        return importlib.import_module(f"torchpref.{name}")
    raise AttributeError(f"module 'torchpref' has no attribute '{name}'")
