"""Options as values: their text form, the read-only dict a spec holds, and whose keywords they are.

Options text is ``key=value`` pairs (``"warmup=100,thin=10"``, after a preset such as
``"legacy"`` where one exists): :func:`parse_options` reads it, :func:`options_text` writes its
one form (sorted keys). A learner spec holds a sampler's or selector's options as a
:class:`PlainOptions`; :func:`own_options` says which keywords each sampler and selector takes
(the live registry's signature, else the built-in tables), and :func:`changed_options` which of
a built one's saved options differ from its defaults. The rules these serve are
:mod:`torchpref.spec_rules`'. Nothing here imports torch until a function asks a registry.
"""

from __future__ import annotations

import math
import sys
from typing import Any

from .spec_errors import SpecError


def option_value(text: str) -> Any:
    """One ``key=value`` value as written in options text: ``true``/``false``, a number, else text.

    >>> option_value("true"), option_value("200"), option_value("0.2"), option_value("relu")
    (True, 200, 0.2, 'relu')
    """
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def write_value(value: Any) -> str:
    """A value as options text writes it (:func:`option_value` reads it back)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


def parse_options(text: Any, name: str, presets: tuple[str, ...] = ()) -> tuple[str | None, dict[str, Any]]:
    """Options text (``"legacy,epochs=200"``) as its preset (or None) and its ``key=value`` pairs.

    Raises:
        SpecError: not text, or a part that is neither a preset (first) nor ``key=value``.
    """
    if not isinstance(text, str):
        raise SpecError("{" + name + ":name} must be text such as a=1,b=true, got {" + name + ":repr}",
                        **{name: text})  # fmt: skip
    preset, options = None, {}
    for i, part in enumerate(p.strip() for p in text.split(",")):
        if i == 0 and part in presets:
            preset = part
            continue
        key, eq, value = part.partition("=")
        if not eq or not key.strip() or not value.strip() or key.strip() in options:
            known = "".join(f"{p!r} or " for p in presets)
            raise SpecError(
                "{" + name + ":name} must be " + known + "key=value pairs separated by commas (each key "
                "once), got {" + name + ":repr}",
                **{name: text},
            )  # fmt: skip
        options[key.strip()] = option_value(value.strip())
    return preset, options


def options_text(preset: str | None, options: dict[str, Any]) -> str | None:
    """Options text in its one written form: the preset, then the pairs sorted by key (None: empty)."""
    parts = ([preset] if preset else []) + [f"{k}={write_value(options[k])}" for k in sorted(options)]
    return ",".join(parts) or None


# each built-in sampler's and selector's own keyword options, by registry name (a test checks
# they agree with the signatures; a name registered at run time is asked itself, by its signature)
SAMPLER_OPTIONS: dict[str, tuple[str, ...]] = {
    "adaptive_metropolis": ("num_chains", "warmup", "warm_warmup", "thin", "min_draws", "adapt_every",
                            "warm_start", "eps", "diagnostics"),
    "adaptive_metropolis_chain": ("burn_in", "thin", "initial_cov", "adapt_start", "adapt_every", "eps",
                                  "warm_start"),
    "nuts": ("warmup", "target_accept", "max_tree_depth", "full_mass", "jit_compile", "init_scale",
             "progress_bar", "warm_start"),
}  # fmt: skip
SELECTOR_OPTIONS: dict[str, tuple[str, ...]] = {
    "boundary_medoids": ("exact_max_dim", "num_directions", "max_iter"),
    "dpp": ("gamma", "bandwidth", "min_quality", "tol"),
    "greedy": (),
    "medoids": ("max_iter",),
    "random": (),
    "successive_elimination": ("backend",),
}
# the constructor keywords the learner sets itself, from its own options (-> the option, if any)
SAMPLER_SET = {"dim": None, "likelihood": "likelihood", "beta": "beta", "device": None, "dtype": None,
               "num_threads": None, "prior": "prior", "beta_median": "beta_prior",
               "beta_sigma": "beta_prior", "beta_metric": None}  # fmt: skip
SELECTOR_SET = {"psi": None, "values": None, "b": "batch_size", "prefilter": "prefilter", "generator": None}
_REGISTRIES = {
    "sampler": ("torchpref.posterior", "SAMPLERS"),
    "selector": ("torchpref.selectors", "SELECTORS"),
}


class PlainOptions(dict):
    """A read-only dict of plain options (text, numbers, true/false, None), hashable; equal to a dict.

    >>> options = PlainOptions({"warmup": 100})
    >>> options == {"warmup": 100}, hash(options) == hash(PlainOptions(warmup=100))
    (True, True)
    """

    def _read_only(self, *args: Any, **kwargs: Any) -> Any:
        raise TypeError("a learner spec's options are read-only; make a new spec (dataclasses.replace)")

    __setitem__ = __delitem__ = __ior__ = clear = pop = popitem = setdefault = update = _read_only

    def __hash__(self) -> int:  # type: ignore[override]
        return hash(tuple(sorted(self.items())))

    def __reduce__(self):
        return PlainOptions, (dict(self),)


def own_options(kind: str, name: Any) -> tuple[str, ...] | None:
    """The keyword options of the sampler or selector ``name`` (``kind``) a spec may set.

    The constructor's (a sampler class's) or the function's (a selector's keyword-only) keywords
    other than those the learner sets itself (:data:`SAMPLER_SET`, :data:`SELECTOR_SET`). The
    live registry answers when its module is loaded (so a name registered at run time is asked
    itself), else the built-in tables; None: any (a ``**options`` signature), or unknown here.
    """
    import inspect

    module, attribute = _REGISTRIES[kind]
    registry = getattr(sys.modules.get(module), attribute, None)
    if registry is None or not isinstance(name, str) or name not in registry:
        return {"sampler": SAMPLER_OPTIONS, "selector": SELECTOR_OPTIONS}[kind].get(name)
    made = registry.get(name)
    params = inspect.signature(made.__init__ if kind == "sampler" else made).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return None
    fixed = SAMPLER_SET if kind == "sampler" else SELECTOR_SET
    kinds = inspect.Parameter
    wanted = (kinds.POSITIONAL_OR_KEYWORD, kinds.KEYWORD_ONLY) if kind == "sampler" else (kinds.KEYWORD_ONLY,)
    return tuple(n for n, p in params.items() if n != "self" and p.kind in wanted and n not in fixed)


def is_plain(value: Any) -> bool:
    """Whether ``value`` is a plain option value: text, a finite number, a bool or None."""
    if isinstance(value, float):
        return math.isfinite(value)
    return value is None or isinstance(value, (str, int, bool))


def changed_options(kind: str, name: str, options: Any) -> dict[str, Any] | None:
    """Of a built sampler's or selector's saved ``options``, its own that differ from its defaults.

    Reads the defaults from the registry's signature (importing it: only what reads a saved
    learner asks this). None: none differ.
    """
    import importlib
    import inspect

    if not options:
        return None
    module, attribute = _REGISTRIES[kind]
    registry = getattr(importlib.import_module(module), attribute)
    if name not in registry:
        return None
    made = registry.get(name)
    params = inspect.signature(made.__init__ if kind == "sampler" else made).parameters
    own = own_options(kind, name)
    changed = {
        key: value
        for key, value in options.items()
        if (own is None or key in own) and key in params and params[key].default != value
    }
    return changed or None
