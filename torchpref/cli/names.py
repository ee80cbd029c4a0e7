"""The registry names and defaults the parsers show, without importing torch.

Building the parsers imports nothing heavy, so ``torchpref --version``, ``--help`` and argument
errors answer in a fraction of a second. The registries' built-in names are listed here (each
object answers ``.names()`` like a :class:`~torchpref.registry.Registry`, adding names
registered at run time), and ``tests/test_cli_fast.py`` checks every list against its registry
in a fresh process, so a new built-in name fails that test until it is added here.
``ActiveLearner``'s keyword defaults, the priors and the person model's defaults are read from
their source with :mod:`ast` (no import), so they never disagree with the code.
"""

from __future__ import annotations

import ast
import functools
import sys
from pathlib import Path
from typing import Any

from torchpref.spec import (  # noqa: F401 (the learner's names and defaults, torch-free)
    BETA_SCORING,
    COMPONENT_OPTIONS,
    FEATURES,
    LEARNED_OPTIONS,
    NONBATCH,
    SCORING,
    SYNTHESIS,
    TRAIN_OPTIONS,
    default_batch_size,
    default_objective,
)


class Names(tuple):
    """A registry's built-in names; ``.names()`` as :class:`~torchpref.registry.Registry` has it.

    ``.names()`` also holds the names registered at run time when the registry's module is
    imported already (it is, by whoever registered one: ``SELECTORS.add("mine", fn)`` before
    ``torchpref.cli.main([...])``), so a new name appears in ``--help`` without editing the
    CLI; a fresh ``torchpref`` process imports nothing heavy to build its parsers.

    >>> Names(("b", "a")).names()
    ['a', 'b']
    """

    def __new__(cls, names, registry: str = ""):
        """``names``, and the live registry as ``"module:ATTRIBUTE"``."""
        made = super().__new__(cls, names)
        made.registry = registry  # "module:ATTRIBUTE" of the live registry
        return made

    def names(self) -> list[str]:
        """The built-in names and those of the live registry (if its module is loaded), sorted."""
        module, _, attr = self.registry.partition(":")
        live = getattr(sys.modules.get(module), attr, None) if module else None
        return sorted(set(self) | set(live.names() if live is not None else ()))


TASKS = Names(
    ("arm", "driver", "lds", "lunar_lander", "mountain_car", "swimmer", "tosser"), "torchpref.envs:TASKS"
)
VARIABLE_DIM = {"lds": "dim"}  # tasks whose feature dimension is an option, and that option
NOISE_MODELS = Names(("paper", "softmax", "weak"), "torchpref.likelihood:NOISE_MODELS")
OBJECTIVES = Names(("information_gain", "volume_removal"), "torchpref.objectives:OBJECTIVES")
SAMPLERS = Names(("adaptive_metropolis", "adaptive_metropolis_chain", "nuts"), "torchpref.posterior:SAMPLERS")
SELECTORS = Names(
    ("boundary_medoids", "dpp", "greedy", "medoids", "random", "successive_elimination"),
    "torchpref.selectors:SELECTORS",
)
USERS = Names(("oracle", "softmax", "weak"), "torchpref.users:USERS")
FEATURE_NETS = Names(("conv", "mlp"), "torchpref.features:FEATURE_NETS")

_PACKAGE = Path(__file__).resolve().parents[1]
_LEARNER = _PACKAGE / "learner" / "active.py"
# constants read from the source when asked for (``names.PRIORS``): name -> module file
_CONSTANTS = {
    "DEFAULT_BETA_PRIOR": _PACKAGE / "learner" / "options.py",
    "PRIORS": _PACKAGE / "posterior" / "base.py",
}


@functools.cache
def _source(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"))


def _learner_source() -> ast.Module:
    return _source(_LEARNER)


def learner_defaults() -> dict[str, Any]:
    """``ActiveLearner``'s keyword defaults that are literals (strings, numbers, None, tuples).

    >>> learner_defaults()["num_samples"]
    1000
    """
    for node in _learner_source().body:
        if isinstance(node, ast.ClassDef) and node.name == "ActiveLearner":
            init = next(n for n in node.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
            args = init.args.args[len(init.args.args) - len(init.args.defaults) :]
            pairs = [*zip(args, init.args.defaults), *zip(init.args.kwonlyargs, init.args.kw_defaults)]
            out = {}
            for arg, default in pairs:
                if default is None:
                    continue
                try:
                    out[arg.arg] = ast.literal_eval(default)
                except ValueError:  # not a literal: a flag states its own default
                    continue
            return out
    raise LookupError(f"no class ActiveLearner in {_LEARNER}")


def constant(name: str, path: Path = _LEARNER) -> Any:
    """The literal value of the module-level constant ``name`` in the source file ``path``.

    >>> constant("SAVE_FORMAT", _PACKAGE / "learner" / "active_state.py")
    'torchpref.learner/1'
    """
    for node in _source(path).body:
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        if any(isinstance(t, ast.Name) and t.id == name for t in targets) and node.value is not None:
            return ast.literal_eval(node.value)
    raise LookupError(f"no constant {name} in {path}")


def __getattr__(name: str) -> Any:
    if name in _CONSTANTS:  # the priors and the person model's defaults, read from their source
        return constant(name, _CONSTANTS[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def is_import_path(name: str) -> bool:
    """Whether ``name`` is a ``module:factory`` import path rather than a registry name."""
    return ":" in name
