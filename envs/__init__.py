"""Tasks: bounded inputs in, trajectories and features out (imported as ``torchpref.envs``).

Entry points are lazy, so ``import torchpref.envs`` pulls in no simulator.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from typing import Any

from torchpref.errors import TaskOptionError, TorchprefTypeError, UnknownNameError
from torchpref.registry import Registry

from .base import FeatureMap, Rollout, Task

TASKS: Registry[Any] = Registry("task")  # "module:Name" inside this package, or a factory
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
    entry = TASKS.get(name)
    if isinstance(entry, str):
        module, attr = entry.split(":")
        factory = getattr(importlib.import_module(f"{__name__}.{module}"), attr)
    else:
        factory = entry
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


def register(name: str, factory: Callable[..., Task]) -> None:
    """Register ``factory`` (``(**options) -> Task``) as task ``name``, for :func:`make`.

    Raises:
        RegistryError: ``name`` is registered already.
        TorchprefTypeError: ``factory`` is not callable.

    >>> register("tutorial_lds", lambda: make("lds", dim=3))
    >>> make("tutorial_lds").feature_dim
    3
    """
    if not callable(factory):
        raise TorchprefTypeError(f"task factory for '{name}' must be callable, got {type(factory).__name__}")
    TASKS.add(name, factory)


def is_import_path(name: str) -> bool:
    """Whether ``name`` is a ``module:Name`` import path rather than a registry name."""
    return ":" in name


def load_task(path: str) -> Task:
    """Import the factory at ``path`` (``"mypkg.tasks:make_pendulum"``), call it, return its task.

    The task is renamed ``path``, so pools built with it name the path in their manifest (and
    the CLI asks for ``--task path`` to load them: a data file never makes torchpref import
    code; only a user naming the path does).

    Raises:
        UnknownNameError: the module or the name cannot be imported (a ``ValueError``).
        TorchprefTypeError: the object is not callable or does not return a ``Task``.

    >>> load_task("torchpref.envs.lds:LDS").name
    'torchpref.envs.lds:LDS'
    """
    module, _, attr = path.partition(":")
    if not module or not attr:
        raise UnknownNameError(f"task path {path!r} must look like 'package.module:factory'")
    try:
        obj = importlib.import_module(module)
    except ModuleNotFoundError as err:
        raise UnknownNameError(
            f"cannot import module '{module}' of task '{path}' ({err}); is it on PYTHONPATH?"
        ) from err
    try:
        for part in attr.split("."):
            obj = getattr(obj, part)
    except AttributeError:
        raise UnknownNameError(f"module '{module}' has no '{attr}' (task '{path}')") from None
    if not callable(obj):
        got = type(obj).__name__
        raise TorchprefTypeError(f"task '{path}' must name a callable returning a Task, got {got}")
    task = obj()
    if not isinstance(task, Task):
        raise TorchprefTypeError(f"task '{path}' returned {type(task).__name__}, not a torchpref.envs.Task")
    task.name = path
    return task


def __getattr__(name: str):
    if name == "GymnasiumTask":  # lazy, so that importing torchpref.envs imports no simulator
        from .gymnasium_task import GymnasiumTask

        return GymnasiumTask
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "TASKS",
    "VARIABLE_DIM",
    "FeatureMap",
    "GymnasiumTask",
    "Rollout",
    "Task",
    "is_import_path",
    "load_task",
    "make",
    "register",
]
