"""Tasks: bounded inputs in, trajectories and features out (imported as ``torchpref.envs``).

Entry points are lazy, so ``import torchpref.envs`` pulls in no simulator.
"""

from __future__ import annotations

import importlib
from typing import Any

from torchpref.registry import Registry

from .base import FeatureMap, Rollout, Task

TASKS: Registry[str] = Registry("task")
for _name, _entry in {
    "lds": "lds:LDS",
    "driver": "driver:Driver",
    "mountain_car": "mountain_car:make_mountain_car",
    "lunar_lander": "lunar_lander:LunarLander",
    "swimmer": "swimmer:Swimmer",
    "tosser": "tosser:Tosser",
    "arm": "arm:Arm",
}.items():
    TASKS.add(_name, _entry)

# Tasks whose feature dimension is an option.
VARIABLE_DIM = {"lds": "dim"}


def make(name: str, **options: Any) -> Task:
    """Build a task by its registry name, e.g. ``make("lds", dim=4)``.

    Raises:
        ValueError: for an unknown name (listing the known ones) or bad options.
    """
    module, attr = TASKS.get(name).split(":")
    factory = getattr(importlib.import_module(f"{__name__}.{module}"), attr)
    try:
        return factory(**options)
    except TypeError as err:
        raise ValueError(f"bad options for task '{name}': {err}") from None


__all__ = ["TASKS", "VARIABLE_DIM", "FeatureMap", "Rollout", "Task", "make"]
