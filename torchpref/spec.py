"""A learner's recipe: :class:`LearnerSpec`, its names and plain options, and every rule they must fit.

Like Gymnasium's ``EnvSpec``, a spec is frozen, compares by value and round-trips through a
dict and JSON; ``torchpref run``, studies, ``torchpref reproduce``, :mod:`torchpref.experiment`
and saved learner files all build their learner from one (:meth:`LearnerSpec.learner_kwargs`).

Each rule of a learner's configuration is stated once, here, as a ``check_*`` function that
raises :class:`SpecError`. :class:`LearnerSpec` runs them all when it is made; the learners
run the same functions on what they are given directly (names or objects). An error names
the options it is about as terms, so each caller words it in its own terms: the library as
keywords (``objective="volume_removal"``), the command line as flags
(``--objective volume_removal``, :meth:`SpecError.worded`).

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
- learned features choose from the pool, score exactly and re-simulate a task's trajectories:
  :func:`check_features`, :meth:`LearnerSpec.check_pool`;
- a study shows pre-rendered pairs, offers "about the same" exactly when the model has ties:
  :meth:`LearnerSpec.check_study`.

Registry names (selectors, objectives, samplers, ...) are checked by their registries when the
learner is built. Nothing here imports torch, so the command line checks a spec before it loads.

>>> spec = LearnerSpec(method="dpp", samples=200, weak=True)
>>> spec.likelihood, LearnerSpec.from_json(spec.to_json()) == spec
('weak', True)
>>> try:
...     LearnerSpec(objective="volume_removal", weak=True)
... except SpecError as err:
...     print(err)
...     print(err.worded(lambda name, value: f"--{name}" + ("" if value in (None, True) else f" {value}")))
objective="volume_removal" has no form for tie answers (weak=True); use ... or leave objective out
--objective volume_removal has no form for tie answers (--weak); use ... or leave --objective out
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from .errors import UnsupportedError, ValidationError

NONBATCH = "nonbatch"  # the method that synthesises each query instead of choosing from the pool
SCORING = ("exact", "two_stage")
BETA_SCORING = ("median", "joint")
FEATURES = ("task", "learned", "residual")  # the task's own, learned from the answers, or both
DEFAULT_DELTA = 1.0  # the weak likelihood's tie threshold when none is given
# the likelihoods each built-in objective is defined for (its class's ``likelihoods``; a test
# checks they agree; an objective registered at run time is asked itself)
OBJECTIVE_LIKELIHOODS = {"information_gain": ("softmax", "weak"), "volume_removal": ("paper", "softmax")}
TIES = ("weak",)  # the likelihoods with tie answers ("about the same")
# how the non-batch method searches for its query (torchpref.optim's gradients, and "auto")
SYNTHESIS = ("auto", "autograd", "finite_difference", "surrogate")


# ---- errors worded by the caller --------------------------------------------------------------
class SpecError(UnsupportedError, ValidationError):
    """A learner configuration that cannot work, in one line naming the options involved.

    Attributes:
        template: the message with ``{name}`` fields for the options (see :meth:`worded`).
        terms: the options' names and given values.
    """

    def __init__(self, template: str, **terms: Any):
        """An error whose message is ``template`` with the options ``terms`` written as keywords.

        The fields of ``template`` name ``terms``: ``{x}`` is the option with its value,
        ``{x:name}`` the option alone, ``{x:value}`` its value alone (``{x:repr}``: as Python
        writes it) and ``{x:=v}`` the option with the value ``v`` (JSON, else text).
        """
        self.template, self.terms = template, terms
        super().__init__(self.worded(keyword))

    def worded(self, word: Callable[[str, Any], str], name: Callable[[str], str] | None = None) -> str:
        """The message with each option written by ``word(name, value)`` (and ``name(name)``).

        ``name`` defaults to ``word(name, None)``. The library writes keywords
        (:func:`keyword`); the command line writes flags.
        """
        name = name or (lambda n: word(n, None))
        return self.template.format(**{k: _Term(k, v, word, name) for k, v in self.terms.items()})

    def __reduce__(self):
        """Pickled as its template and terms (it crosses to and from worker processes)."""
        return _spec_error, (type(self), self.template, self.terms)


def _spec_error(cls: type, template: str, terms: dict[str, Any]) -> SpecError:
    return cls(template, **terms)


def keyword(name: str, value: Any) -> str:
    """An option as a keyword argument: ``objective="volume_removal"`` (the name alone for None)."""
    if value is None:
        return name
    text = json.dumps(value) if isinstance(value, str) else repr(value)
    return f"{name}={text}"


class _Term:
    def __init__(self, name: str, value: Any, word: Callable[[str, Any], str], bare: Callable[[str], str]):
        self.name, self.value, self.word, self.bare = name, value, word, bare

    def __format__(self, spec: str) -> str:
        if spec == "name":
            return self.bare(self.name)
        if spec == "repr":
            return repr(self.value)
        if spec == "value":
            value = self.value
            return ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
        if spec.startswith("="):
            return self.word(self.name, _literal(spec[1:]))
        return self.word(self.name, self.value)


def _literal(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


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
    _check_positive_number(delta, "delta")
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
        _check_positive_number(beta, "beta")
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
    _check_count(batch_size, "batch_size")
    if method == NONBATCH and batch_size != 1:
        raise SpecError(
            "the {method:value} method asks one query at a time; got {batch_size}",
            method=method, batch_size=batch_size,
        )  # fmt: skip
    return batch_size


def check_synthesis(method: str, synthesis: str) -> None:
    """``synthesis`` is a known search, and how the non-batch method searches: it goes with it only."""
    _check_name(synthesis, "synthesis", SYNTHESIS)
    if synthesis != "auto" and method != NONBATCH:
        raise SpecError(
            "{synthesis} is how the non-batch method searches for its query; it does not apply to {method}",
            synthesis=synthesis, method=method,
        )  # fmt: skip


def check_features(features: str, method: str | None = None, scoring: str = "exact") -> None:
    """Learned features choose from the pool and score exactly."""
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


def _check_count(value: Any, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SpecError("{" + name + ":name} must be an integer, got {" + name + ":repr}", **{name: value})
    if value < 1:
        raise SpecError("{" + name + ":name} must be positive, got {" + name + ":value}", **{name: value})


def _check_positive_number(value: Any, name: str) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not (math.isfinite(value) and value > 0)
    ):
        raise SpecError(
            "{" + name + ":name} must be a positive finite number, got {" + name + ":value}", **{name: value}
        )


def _check_name(
    value: Any, name: str, known: tuple[str, ...] | None = None, *, optional: bool = False
) -> None:
    if value is None and optional:
        return
    if not isinstance(value, str):
        raise SpecError("{" + name + ":name} must be a name, got {" + name + ":value}", **{name: value})
    if known is not None and value not in known:
        raise SpecError("unknown {" + name + "}; known: " + ", ".join(known), **{name: value})


# ---- the spec ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class LearnerSpec:
    """What a learner is: its names and plain options, checked against every rule when made.

    The fields are named as ``torchpref run``'s flags (and a run's settings); ``None`` means the
    learner's default, resolved when it is built (the learner reports what it resolved).

    Attributes:
        method: a selector registry name, or ``"nonbatch"`` (synthesise each query).
        objective: ``"information_gain"``, ``"volume_removal"`` or another registered name.
        likelihood: the model's noise model: ``"paper"``, ``"softmax"``, ``"weak"``.
        beta: the person's rationality, fixed (None: inferred, see :func:`infers_beta`).
        beta_prior: ``(median, sigma)`` of an inferred beta's prior (None: the default).
        weak: answers may be ties ("about the same"): the weak likelihood.
        delta: the weak likelihood's tie threshold (None: its default, 1.0).
        batch_size: b (None: 10, 1 for ``"nonbatch"``).
        prefilter: B, candidates of the diversity selectors (None: 20 b).
        samples: M posterior samples.
        sampler: a sampler registry name.
        prior: ``"scaled"``, ``"ball"`` or ``"sphere"`` (None: the learner's choice).
        scoring: ``"exact"`` or ``"two_stage"``.
        allow_repeats: ask a query again that was answered before.
        beta_scoring: ``"median"`` or ``"joint"`` (how an inferred beta's samples are scored).
        synthesis: how the non-batch method searches for its query: ``"auto"`` (autograd where
            the task has cheap gradients, else a surrogate), ``"autograd"``, ``"surrogate"`` or
            ``"finite_difference"`` (the paper's).
        features: ``"task"`` (the pool's) or ``"learned"``.
        feature_net, feature_dim, ensemble, pretrain: the learned features' net, ``d`` per
            member (None: the kind's default), members and self-supervised pre-training.
    """

    method: str = "successive_elimination"
    objective: str | None = None
    likelihood: str | None = None
    beta: float | None = None
    beta_prior: tuple[float, float] | None = None
    weak: bool = False
    delta: float | None = None
    batch_size: int | None = None
    prefilter: int | None = None
    samples: int = 1000
    sampler: str = "adaptive_metropolis"
    prior: str | None = None
    scoring: str = "exact"
    allow_repeats: bool = False
    beta_scoring: str = "median"
    synthesis: str = "auto"
    features: str = "task"
    feature_net: str = "mlp"
    feature_dim: int | None = None
    ensemble: int = 3
    pretrain: bool = False

    def __post_init__(self):
        for name in ("weak", "allow_repeats", "pretrain"):
            if not isinstance(getattr(self, name), bool):
                raise SpecError("{" + name + ":name} must be True or False, got {" + name + ":value}",
                                **{name: getattr(self, name)})  # fmt: skip
        _check_name(self.method, "method")
        _check_name(self.objective, "objective", optional=True)
        _check_name(self.likelihood, "likelihood", optional=True)
        _check_name(self.sampler, "sampler")
        _check_name(self.prior, "prior", optional=True)
        _check_name(self.scoring, "scoring", SCORING)
        _check_name(self.beta_scoring, "beta_scoring", BETA_SCORING)
        _check_name(self.feature_net, "feature_net")
        _check_count(self.samples, "samples")
        if self.prefilter is not None:
            _check_count(self.prefilter, "prefilter")
        _check_count(self.ensemble, "ensemble")
        if self.feature_dim is not None:
            _check_count(self.feature_dim, "feature_dim")
        check_batch_size(self.method, self.batch_size)
        likelihood = check_ties(self.weak, self.likelihood, self.method)
        object.__setattr__(self, "likelihood", likelihood)
        check_delta(self.delta, likelihood)
        if self.delta is not None:
            object.__setattr__(self, "delta", float(self.delta))
        if self.objective is not None and likelihood is not None:
            supported = likelihoods_of(self.objective)
            check_objective_likelihood(self.objective, likelihood, supported, weak=self.weak)
        beta_prior = check_person_model(self.beta, self.beta_prior, self.prior, likelihood)
        object.__setattr__(self, "beta_prior", beta_prior)
        if self.beta is not None:
            object.__setattr__(self, "beta", float(self.beta))
        check_synthesis(self.method, self.synthesis)
        check_features(self.features, self.method, self.scoring)

    # ---- what the spec says ---------------------------------------------------------------
    @property
    def num_batch(self) -> int:
        """b, the batch size (its default when ``batch_size`` is None)."""
        return default_batch_size(self.method) if self.batch_size is None else self.batch_size

    @property
    def infers_beta(self) -> bool:
        """Whether the learner infers the rationality (:func:`infers_beta`)."""
        return infers_beta(self.beta, self.prior, self.likelihood)

    def check_pool(self, has_task: bool) -> None:
        """The spec against its pool: learned features re-simulate a task's trajectories."""
        if self.features != "task" and not has_task:
            raise SpecError(
                "{features} re-simulate trajectories; give a pool built from a task", features=self.features
            )

    def check_study(self) -> None:
        """The spec of a study's participants: pre-rendered pairs, ties offered iff modelled."""
        if self.method == NONBATCH:
            raise SpecError(
                "a study cannot use {method}: its queries are synthesised, so they have no pre-rendered "
                "clips; choose a batch method",
                method=self.method,
            )
        if self.likelihood in TIES and not self.weak:
            raise SpecError(
                '{likelihood} is the model of "about the same" answers, which a study offers with '
                "{weak:=true}",
                likelihood=self.likelihood, weak=False,
            )  # fmt: skip

    # ---- building -------------------------------------------------------------------------
    def features_object(self) -> Any:
        """The learned features' :class:`~torchpref.features.Learned` (None for the task's)."""
        if self.features == "task":
            return None
        from .features.spec import Learned, Residual

        options = {"net": self.feature_net, "ensemble": self.ensemble, "pretrain": self.pretrain}
        if self.feature_dim is not None:
            options["feature_dim"] = self.feature_dim
        return (Residual if self.features == "residual" else Learned)(**options)

    def learner_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :class:`~torchpref.ActiveLearner` this spec makes.

        All but the run's own (``pool``, ``seed``, ``w_true``, ``holdout``, ``callbacks``,
        ``device``, ``workers``, ``task``).
        """
        kwargs: dict[str, Any] = dict(
            selector=self.method,
            objective=self.objective,
            likelihood=self.likelihood,
            beta=self.beta,
            **({} if self.beta_prior is None else {"beta_prior": self.beta_prior}),
            **({} if self.delta is None else {"delta": self.delta}),
            batch_size=self.num_batch,
            prefilter=self.prefilter,
            num_samples=self.samples,
            sampler=self.sampler,
            prior=self.prior,
            allow_repeats=self.allow_repeats,
        )
        if self.features == "task":
            kwargs.update(scoring=self.scoring, beta_scoring=self.beta_scoring, synthesis=self.synthesis)
        else:  # the kind's name for its defaults, else its options
            learned = self.features_object()
            kwargs["features"] = self.features if learned == type(learned)() else learned
        return kwargs

    # ---- serialising ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Every field as a JSON-able dict (``beta_prior`` as a list)."""
        out = dataclasses.asdict(self)
        if out["beta_prior"] is not None:
            out["beta_prior"] = list(out["beta_prior"])
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LearnerSpec:
        """The spec of :meth:`to_dict` (fields left out take their defaults).

        Raises:
            SpecError: a key that is no field, or a value that breaks a rule.
        """
        if not isinstance(data, Mapping):
            raise SpecError("a learner spec must be a mapping of its fields, got {spec:value}", spec=data)
        unknown = sorted(set(data) - set(FIELDS))
        if unknown:
            raise SpecError(
                "unknown learner option {option:repr}; known: " + ", ".join(FIELDS), option=unknown[0]
            )  # fmt: skip
        return cls(**data)

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> LearnerSpec:
        """The spec of a run's settings (named as ``torchpref run``'s flags; other keys ignored).

        A ``delta`` of the default 1.0 is left out: it is the weak likelihood's default, and
        without ties it is the command line's ``--delta`` default, not a request.
        """
        data = {k: settings[k] for k in FIELDS if k in settings}
        if data.get("delta") == DEFAULT_DELTA:
            data.pop("delta")  # the weak likelihood's default, or the flag's default without it
        return cls.from_dict(data)

    def to_json(self) -> str:
        """The spec as JSON text (sorted keys)."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> LearnerSpec:
        """The spec of :meth:`to_json`.

        Raises:
            SpecError: not JSON, not an object, or a value that breaks a rule.
        """
        try:
            data = json.loads(text)
        except (TypeError, ValueError) as err:
            raise SpecError(
                "a learner spec must be JSON, got {spec:value} ({why:value})", spec=text, why=err
            ) from None
        return cls.from_dict(data)

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> LearnerSpec:
        """The spec a saved learner's ``config`` (:meth:`ActiveLearner.config`) carries.

        Selector and sampler options beyond the names (a DPP's ``gamma``, the chains) are the
        file's own: :func:`~torchpref.learner.load_checkpoint` passes them beside the spec.
        """
        selector = config["selector"]
        options = config.get("likelihood_options") or {}
        prior = (config.get("sampler", {}).get("options") or {}).get("prior")
        return cls(
            method=selector["name"],
            objective=config["objective"],
            likelihood=config["likelihood"],
            beta=config["beta"],
            beta_prior=config.get("beta_prior"),
            delta=options.get("delta"),
            batch_size=config["batch_size"],
            prefilter=selector.get("prefilter"),
            samples=config["num_samples"],
            sampler=config["sampler"]["name"],
            prior=prior,
            scoring=config["scoring"],
            allow_repeats=config["allow_repeats"],
            beta_scoring=config.get("beta_scoring", "median"),
            synthesis=config.get("synthesis", "auto"),
        )


FIELDS = tuple(f.name for f in dataclasses.fields(LearnerSpec))

__all__ = [
    "BETA_SCORING",
    "FEATURES",
    "FIELDS",
    "NONBATCH",
    "SCORING",
    "SYNTHESIS",
    "LearnerSpec",
    "SpecError",
    "check_batch_size",
    "check_delta",
    "check_features",
    "check_objective_likelihood",
    "check_person_model",
    "check_synthesis",
    "check_ties",
    "default_batch_size",
    "default_objective",
    "infers_beta",
    "keyword",
    "likelihoods_of",
]
