"""Every rule a learner's options must fit, each stated once as a ``check_*`` function.

:class:`~torchpref.spec.LearnerSpec` runs them all when it is made; the learners run the same
functions on what they are given directly (names or objects). Each raises
:class:`~torchpref.spec_errors.SpecError`, whose message names the options it is about as
terms, so each caller words it in its own terms: the library as keywords
(``objective="volume_removal"``), the command line as flags (``--objective volume_removal``).

The rules:

- an objective is defined for some likelihoods only (information gain needs probabilities that
  sum to 1 over the answers, so not the paper's likelihood; volume removal has no form for tie
  answers): :func:`check_objective_likelihood`;
- tie answers (``weak``) need the weak likelihood, and its tie threshold ``delta`` goes with it
  alone: :func:`check_ties`, :func:`check_delta`; the non-batch method has no tie answers;
- an inferred rationality (``beta`` left out) is what ``prior="scaled"`` and ``beta_prior``
  are about: :func:`check_person_model`;
- the non-batch method asks one query at a time, and only it synthesises queries (``synthesis``):
  :func:`check_batch_size`, :func:`check_synthesis`;
- learned features choose from the pool, score exactly and fix the rationality (each member's
  head carries the person's scale): :func:`check_features`; their own options (``disagreement``,
  ``bayesian_head``, ``train``, ``feature_net_options``) go with them alone and are plain
  values: :func:`check_learned_options`, :func:`check_train`, :func:`check_net_options`;
  the ensemble's disagreement is a term of information gain under the softmax model:
  :func:`check_disagreement`;
- the sampler's and the selector's own options (``sampler_options``, ``selector_options``) are
  keywords of the chosen class's constructor (a selector function's), not those the learner sets
  itself from its other options, with plain values: :func:`check_component_options`.

Options text, the read-only dict of a sampler's or selector's options and the tables of which
keywords each takes are :mod:`torchpref.spec_options`' (their names importable from here too).
Nothing here imports torch, so the command line checks a spec before it loads.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

from .spec_errors import SpecError, keyword  # noqa: F401 (the rules' error, importable from here too)
from .spec_options import (  # noqa: F401 (options text and tables, importable from here too)
    SAMPLER_OPTIONS,
    SAMPLER_SET,
    SELECTOR_OPTIONS,
    SELECTOR_SET,
    PlainOptions,
    changed_options,
    is_plain,
    option_value,
    options_text,
    own_options,
    parse_options,
    write_value,
)

NONBATCH = "nonbatch"  # the method that synthesises each query instead of choosing from the pool
SCORING = ("exact", "two_stage")
BETA_SCORING = ("median", "joint")
FEATURES = ("task", "learned", "residual")  # the task's own, learned from the answers, or both
# d of each member's learned part when none is given: a learned map's 4, residual features' small
# repair of 1 (torchpref.features.Learned and Residual take these)
DEFAULT_FEATURE_DIM = {"learned": 4, "residual": 1}
DEFAULT_DELTA = 1.0  # the weak likelihood's tie threshold when none is given
# the likelihoods each built-in objective is defined for (its class's ``likelihoods``; a test
# checks they agree; an objective registered at run time is asked itself)
OBJECTIVE_LIKELIHOODS = {"information_gain": ("softmax", "weak"), "volume_removal": ("paper", "softmax")}
TIES = ("weak",)  # the likelihoods with tie answers ("about the same")
# how the non-batch method searches for its query (torchpref.optim's gradients, and "auto")
SYNTHESIS = ("auto", "autograd", "finite_difference", "surrogate")


# ---- the rules --------------------------------------------------------------------------------
def likelihoods_of(objective: str) -> tuple[str, ...] | None:
    """The likelihoods the objective named ``objective`` is defined for (None: unknown here).

    The live registry answers when :mod:`torchpref.objectives` is loaded (so an objective
    registered at run time is asked itself), else the built-in table.
    """
    registry = getattr(sys.modules.get("torchpref.objectives"), "OBJECTIVES", None)
    if registry is not None and objective in registry:
        return tuple(getattr(registry.get(objective), "likelihoods", ()) or ()) or None
    return OBJECTIVE_LIKELIHOODS.get(objective)


def default_objective(likelihood: str | None) -> str:
    """The objective a learner uses unless given: volume removal for the paper's likelihood.

    >>> default_objective(None), default_objective("weak"), default_objective("paper")
    ('information_gain', 'information_gain', 'volume_removal')
    """
    return "volume_removal" if likelihood == "paper" else "information_gain"


def default_feature_dim(features: str) -> int:
    """``feature_dim`` when none is given: 1 for residual features, else 4 (a learned map's).

    >>> default_feature_dim("residual"), default_feature_dim("learned"), default_feature_dim("task")
    (1, 4, 4)
    """
    return DEFAULT_FEATURE_DIM.get(features, DEFAULT_FEATURE_DIM["learned"])


def default_batch_size(method: object) -> int:
    """``b`` when none is given: 1 for the non-batch method, else 10 (the paper's).

    >>> default_batch_size("nonbatch"), default_batch_size("greedy")
    (1, 10)
    """
    return 1 if method == NONBATCH else 10


def check_objective_likelihood(
    objective: str, likelihood: str, supported: tuple[str, ...] | None, *, weak: bool = False
) -> None:
    """The rule of likelihood with objective: the objective is defined for ``supported`` only.

    Args:
        objective: the objective's name.
        likelihood: the noise model's name.
        supported: the likelihoods the objective is defined for (None: any).
        weak: the tie answers were asked for as ``weak`` (named so in the error).
    """
    if supported is None or likelihood in supported:
        return
    if likelihood in TIES:
        ties = "weak" if weak else "likelihood"
        raise SpecError(
            "{objective} has no form for tie answers ({" + ties + "}); "
            "use {objective:=information_gain} or leave {objective:name} out",
            objective=objective, **{ties: True if weak else likelihood},
        )  # fmt: skip
    why = ": the paper's likelihood does not sum to 1 over the answers" if likelihood == "paper" else ""
    alternatives = " or ".join("{likelihood:=" + json.dumps(n) + "}" for n in supported)
    raise SpecError(
        "{objective} needs " + alternatives + ", not {likelihood}" + why
        + "; use one of those or leave {likelihood:name} out",
        objective=objective, likelihood=likelihood,
    )  # fmt: skip


def check_ties(weak: bool, likelihood: str | None, method: str | None = None) -> str | None:
    """Tie answers (``weak``) need the weak likelihood, and a batch method.

    Returns:
        The likelihood the answers need: ``"weak"`` with ``weak``, else ``likelihood``.
    """
    if weak and likelihood not in (None, *TIES):
        raise SpecError(
            "{weak} answers need the weak likelihood, not {likelihood}; leave {likelihood:name} out",
            weak=True, likelihood=likelihood,
        )  # fmt: skip
    if weak and method == NONBATCH:
        raise SpecError("{weak} does not work with {method}; choose a batch method", weak=True, method=method)
    return "weak" if weak else likelihood


def check_delta(delta: float | None, likelihood: Any) -> None:
    """``delta`` is the tie threshold of the weak likelihood given by name, and a positive number.

    ``likelihood``: a name, None, or a noise model object (which carries its own ``delta``).
    """
    if delta is None:
        return
    check_positive_number(delta, "delta")
    if likelihood is None or isinstance(likelihood, str):
        if likelihood not in TIES:
            raise SpecError(
                "{delta} is the tie threshold of {likelihood:=weak}; add that or leave {delta:name} out",
                delta=delta, likelihood=likelihood,
            )  # fmt: skip
    else:
        raise SpecError(
            "{delta} is given beside a noise model object; set it there (WeakPreference(delta=...))",
            delta=delta,
        )


def infers_beta(beta: float | None, prior: str | None, likelihood: str | None) -> bool:
    """Whether a learner of these options infers the rationality with the weights.

    It does when ``beta`` is left out, unless a fixed-direction prior (``"ball"``,
    ``"sphere"``) or the paper's likelihood (whose answer probabilities do not sum to 1, so it
    cannot carry an inferred beta: the paper's fixed 1) is asked for.
    """
    return beta is None and prior in (None, "scaled") and likelihood != "paper"


def check_person_model(
    beta: float | None,
    beta_prior: Any,
    prior: str | None,
    likelihood: str | None,
    *,
    inferred: bool | None = None,
) -> tuple[float, float] | None:
    """``beta``, ``beta_prior`` and ``prior`` fit together; ``beta`` and ``beta_prior`` are numbers.

    Args:
        beta: the fixed rationality, or None.
        beta_prior: ``(median, sigma)`` of an inferred one, or None.
        prior: the sampler's prior by name, or None.
        likelihood: the noise model by name, or None.
        inferred: whether the learner infers beta, where its objects decided it (default
            :func:`infers_beta` of the names).

    Returns:
        ``beta_prior`` as ``(median, sigma)`` floats, or None.
    """
    if beta is not None:
        check_positive_number(beta, "beta")
    if prior == "scaled" and beta is not None:
        raise SpecError("{prior} infers the rationality; leave {beta:name} out", prior=prior, beta=beta)
    if prior == "scaled" and likelihood == "paper":
        raise SpecError(
            "{prior} infers the rationality, which {likelihood} cannot carry (its answer probabilities "
            "do not sum to 1); use {likelihood:=softmax} or leave {prior:name} out",
            prior=prior, likelihood=likelihood,
        )  # fmt: skip
    if beta_prior is None:
        return None
    if (
        isinstance(beta_prior, (str, bytes))
        or not hasattr(beta_prior, "__len__")
        or len(beta_prior) != 2
        or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
            for v in beta_prior
        )
    ):
        raise SpecError(
            "{beta_prior:name} must be a pair of positive numbers (median, sigma), got {beta_prior:value}",
            beta_prior=list(beta_prior) if isinstance(beta_prior, (list, tuple)) else beta_prior,
        )
    beta_prior = (float(beta_prior[0]), float(beta_prior[1]))
    if not (infers_beta(beta, prior, likelihood) if inferred is None else inferred):
        terms = {"beta_prior": list(beta_prior)}
        if beta is not None:
            terms["beta"] = beta
        elif prior not in (None, "scaled"):
            terms["prior"] = prior
        elif likelihood == "paper":
            terms["likelihood"] = likelihood
        else:
            raise SpecError(
                "{beta_prior:name} is the prior of an inferred rationality, but the sampler or noise "
                "model object given fixes it",
                **terms,
            )
        fixes = next(k for k in terms if k != "beta_prior")
        raise SpecError(
            "{beta_prior:name} is the prior of an inferred rationality; it does not go with {" + fixes + "}",
            **terms,
        )
    return beta_prior


def check_batch_size(method: str, batch_size: int | None) -> int:
    """``batch_size`` is a positive integer, and 1 for the non-batch method.

    Returns:
        The batch size, its default (:func:`default_batch_size`) when None.
    """
    if batch_size is None:
        return default_batch_size(method)
    check_count(batch_size, "batch_size")
    if method == NONBATCH and batch_size != 1:
        raise SpecError(
            "the {method:value} method asks one query at a time; got {batch_size}",
            method=method, batch_size=batch_size,
        )  # fmt: skip
    return batch_size


def check_synthesis(method: str, synthesis: str) -> None:
    """``synthesis`` is a known search, and how the non-batch method searches: it goes with it only."""
    check_name(synthesis, "synthesis", SYNTHESIS)
    if synthesis != "auto" and method != NONBATCH:
        raise SpecError(
            "{synthesis} is how the non-batch method searches for its query; it does not apply to {method}",
            synthesis=synthesis, method=method,
        )  # fmt: skip


def check_features(
    features: str,
    method: str | None = None,
    scoring: str = "exact",
    *,
    beta_prior: Any = None,
    prior: str | None = None,
    beta_scoring: str = "median",
) -> None:
    """Learned features choose from the pool, score exactly and fix the rationality.

    Each member's head carries the person's scale (its length over ``beta``, 1 when left
    out), so an inferred rationality's options (``beta_prior``, ``prior="scaled"``,
    ``beta_scoring``) do not apply.
    """
    if features not in FEATURES:
        raise SpecError(
            "{features:name} must be one of " + ", ".join(FEATURES) + ", got {features:repr}",
            features=features,
        )
    if features == "task":
        return
    if method == NONBATCH:
        raise SpecError(
            "{features} choose from the pool; {method} is not supported", features=features, method=method
        )
    if scoring != "exact":
        raise SpecError(
            "{features} score exactly; {scoring} is not supported", features=features, scoring=scoring
        )
    fixed = {"beta_prior": beta_prior, "prior": prior if prior == "scaled" else None,
             "beta_scoring": beta_scoring if beta_scoring != "median" else None}  # fmt: skip
    for name, value in fixed.items():
        if value is not None:
            raise SpecError(
                "{features} fix the rationality (each member's head carries the person's scale); "
                "{" + name + "} is about an inferred one, leave it out",
                features=features, **{name: list(value) if isinstance(value, tuple) else value},
            )  # fmt: skip


def check_count(value: Any, name: str) -> None:
    """``value`` (the option ``name``) is a positive integer."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise SpecError("{" + name + ":name} must be an integer, got {" + name + ":repr}", **{name: value})
    if value < 1:
        raise SpecError("{" + name + ":name} must be positive, got {" + name + ":value}", **{name: value})


def check_positive_number(value: Any, name: str) -> None:
    """``value`` (the option ``name``) is a positive finite number."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not (math.isfinite(value) and value > 0)
    ):
        raise SpecError(
            "{" + name + ":name} must be a positive finite number, got {" + name + ":value}", **{name: value}
        )


def check_name(
    value: Any, name: str, known: tuple[str, ...] | None = None, *, optional: bool = False
) -> None:
    """``value`` (the option ``name``) is a name, one of ``known`` if given (None too if ``optional``)."""
    if value is None and optional:
        return
    if not isinstance(value, str):
        raise SpecError("{" + name + ":name} must be a name, got {" + name + ":value}", **{name: value})
    if known is not None and value not in known:
        raise SpecError("unknown {" + name + "}; known: " + ", ".join(known), **{name: value})


# ---- learned features' own options ------------------------------------------------------------
# the fields of torchpref.features.training.TrainConfig and their types (a test checks they agree)
TRAIN_OPTIONS: dict[str, type] = {
    "epochs": int, "lr": float, "weight_decay": float, "holdout": float, "patience": int,
    "bootstrap": bool, "scale_lr": float, "folds": int, "min_steps": int, "exact_head": bool,
    "head_decay": float, "learned_decay": float, "reselect": float, "shared_folds": bool,
}  # fmt: skip
TRAIN_PRESETS = ("legacy",)  # TrainConfig.legacy(): bootstrap, a held-out fifth, early stopping
# the options that only learned features have (None: their default)
LEARNED_OPTIONS = ("disagreement", "bayesian_head", "train", "feature_net_options")


def check_train(train: Any) -> str | None:
    """``train`` is how each member is fitted: ``"legacy"`` and/or ``key=value`` pairs of its fields.

    The keys are :data:`TRAIN_OPTIONS` (``TrainConfig``'s fields), each a value of its type and
    not negative; a preset (:data:`TRAIN_PRESETS`) comes first.

    Returns:
        The text in its one written form (:func:`options_text`), or None for None.

    >>> check_train("legacy, epochs=200,holdout=0")
    'legacy,epochs=200,holdout=0.0'
    """
    if train is None:
        return None
    preset, options = parse_options(train, "train", TRAIN_PRESETS)
    for key, value in options.items():
        kind = TRAIN_OPTIONS.get(key)
        if kind is None:
            raise SpecError(
                "unknown {train:name} option {option:repr}; known: " + ", ".join(TRAIN_OPTIONS),
                train=train, option=key,
            )  # fmt: skip
        fits = isinstance(value, bool) if kind is bool else (
            not isinstance(value, bool) and isinstance(value, int if kind is int else (int, float))
        )  # fmt: skip
        if not fits or (kind is not bool and not (math.isfinite(value) and value >= 0)):
            what = {bool: "true or false", int: "a whole number, 0 or more", float: "a number, 0 or more"}
            raise SpecError(
                "{train:name} option " + key + " must be " + what[kind] + ", got {value:repr}",
                train=train, value=value,
            )  # fmt: skip
        options[key] = float(value) if kind is float else value
    return options_text(preset, options)


def check_net_options(feature_net_options: Any) -> str | None:
    """``feature_net_options`` are the learned net's keyword options as ``key=value`` pairs.

    Which keys a net takes is its own (checked when it is built).

    Returns:
        The text in its one written form, or None for None.
    """
    if feature_net_options is None:
        return None
    _, options = parse_options(feature_net_options, "feature_net_options")
    return options_text(None, options)


def check_learned_options(features: str, **given: Any) -> None:
    """The options of :data:`LEARNED_OPTIONS` in ``given`` (None: not given) need learned features."""
    if features != "task":
        return
    for name in LEARNED_OPTIONS:
        if given.get(name) is not None:
            raise SpecError(
                "{" + name + "} is an option of learned features; add {features:=learned} or leave {"
                + name + ":name} out",
                **{name: given[name]}, features=features,
            )  # fmt: skip


def check_disagreement(disagreement: bool | None, objective: str | None, likelihood: str | None) -> None:
    """The ensemble's disagreement term is part of information gain under the softmax model.

    Args:
        disagreement: asked for (True), refused (False) or the default (None: where it applies).
        objective: the objective's name (None: :func:`default_objective` of ``likelihood``).
        likelihood: the noise model's name (None: the objective's own, softmax for information gain).
    """
    if not disagreement:
        return
    if likelihood not in (None, "softmax"):
        raise SpecError(
            "{disagreement} adds the ensemble's disagreement term to information gain under "
            "{likelihood:=softmax}; it does not go with {likelihood}",
            disagreement=True, likelihood=likelihood,
        )  # fmt: skip
    if objective not in (None, "information_gain"):
        raise SpecError(
            "{disagreement} adds the ensemble's disagreement term to {objective:=information_gain}; it "
            "does not go with {objective}",
            disagreement=True, objective=objective,
        )  # fmt: skip


# ---- the sampler's and the selector's own options ---------------------------------------------
COMPONENT_OPTIONS = ("sampler_options", "selector_options")  # the spec's fields of them (None: none)


def check_component_options(
    kind: str, name: Any, options: Any, *, term: str | None = None
) -> PlainOptions | None:
    """``options`` are the sampler's or selector's own keyword options: known keys, plain values.

    ``<kind>_options`` (``sampler_options``, ``selector_options``) is a mapping, or options
    text (``"warmup=100,thin=10"``), of keywords of the chosen class's constructor (a selector
    function's keyword options) other than those the learner sets itself from its own options
    (``prior``, ``beta``, ``prefilter``, ...), each a plain JSON value; the non-batch method
    has no selector.

    Args:
        kind: ``"sampler"`` or ``"selector"``.
        name: the sampler's or selector's registry name (from the option ``term``).
        options: the options, or None.
        term: the option that names it in errors (default ``"sampler"``, ``"method"``).

    Returns:
        The options, read-only and sorted by key (:class:`PlainOptions`), or None for None.

    >>> check_component_options("sampler", "adaptive_metropolis", "warmup=100,thin=10")
    {'thin': 10, 'warmup': 100}
    >>> check_component_options("sampler", "nuts", {"thin": 10})
    Traceback (most recent call last):
    ...
    torchpref.spec_errors.SpecError: unknown sampler_options key 'thin' for sampler="nuts"; valid: warmup, ...
    """
    if options is None:
        return None
    field = f"{kind}_options"
    term = term or ("sampler" if kind == "sampler" else "method")
    if isinstance(options, str):
        options = parse_options(options, field)[1]
    if not hasattr(options, "items"):
        raise SpecError(
            "{" + field + ":name} must be a mapping of keyword options (or text such as a=1,b=true), "
            "got {" + field + ":repr}",
            **{field: options},
        )
    if kind == "selector" and name == NONBATCH and options:
        raise SpecError(
            "{" + term + "} synthesises its queries, with no selector; leave {" + field + ":name} out",
            **{term: name, field: dict(options)},
        )  # fmt: skip
    valid = own_options(kind, name)
    fixed = SAMPLER_SET if kind == "sampler" else SELECTOR_SET
    known = "; valid: " + (", ".join(valid) or "none") if valid is not None else ""
    for key, value in options.items():
        terms = {field: dict(options), term: name}
        if not isinstance(key, str):
            raise SpecError("{" + field + ":name} keys must be names, got {key:repr}", **terms, key=key)
        if key in fixed:
            instead = fixed[key]
            raise SpecError(
                "{" + field + ":name} cannot set {key:repr}: the learner sets it"
                + (" from {" + instead + ":name}; set that instead" if instead else " itself") + known,
                **terms, key=key, **({instead: None} if instead and instead != term else {}),
            )  # fmt: skip
        if valid is not None and key not in valid:
            raise SpecError(
                "unknown {" + field + ":name} key {key:repr} for {" + term + "}" + known, **terms, key=key
            )
        if not is_plain(value):
            raise SpecError(
                "{" + field + ":name} " + key + " must be a plain value (text, a number, true, false or "
                "None), got {value:repr}",
                **terms, value=value,
            )  # fmt: skip
    return PlainOptions(sorted(options.items()))
