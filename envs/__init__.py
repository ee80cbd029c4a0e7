"""Tasks: bounded inputs in, trajectories and features out (imported as ``torchpref.envs``).

Entry points are lazy, so ``import torchpref.envs`` pulls in no simulator.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from torchpref.errors import TaskOptionError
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

    The options are checked against the task constructor's signature before it runs, so a
    ``TypeError`` raised inside a task's own code is a bug and propagates as it is.

    Raises:
        UnknownNameError: an unknown name, listing the known ones (a ``ValueError``).
        TaskOptionError: options the task's constructor does not take (a ``ValueError`` and a
            ``TypeError``), naming them.
        ValidationError: an option with a bad value (raised by the task itself).

    >>> import torch
    >>> task = make("lds", dim=2)
    >>> task, task.input_dim, task.feature_dim
    (LDS(dim=2), 2, 2)
    >>> task.features(task.sample_inputs(3, generator=torch.Generator().manual_seed(0))).shape
    torch.Size([3, 2])
    """
    module, attr = TASKS.get(name).split(":")
    factory = getattr(importlib.import_module(f"{__name__}.{module}"), attr)
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):  # no signature to check against: let the call decide
        signature = None
    if signature is not None:
        try:
            signature.bind(**options)
        except TypeError as err:
            takes = [p for p in signature.parameters.values() if p.kind is not p.VAR_KEYWORD]
            known = ", ".join(p.name for p in takes) or "none"
            raise TaskOptionError(f"bad options for task '{name}': {err} (its options: {known})") from err
    return factory(**options)


__all__ = ["TASKS", "VARIABLE_DIM", "FeatureMap", "Rollout", "Task", "make"]
