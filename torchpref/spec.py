"""A learner's recipe: :class:`LearnerSpec`, its names and plain options, checked by every rule.

Like Gymnasium's ``EnvSpec``, a spec is frozen, compares by value and round-trips through a
dict and JSON; ``torchpref run``, studies, ``torchpref reproduce``, :mod:`torchpref.experiment`
and saved learner files all build their learner from one
(:func:`torchpref.learner.make_learner`), whether over the task's features or learned ones.

Each rule of a learner's configuration is stated once, in :mod:`torchpref.spec_rules`, as a
``check_*`` function that raises :class:`SpecError` (:mod:`torchpref.spec_errors`); the names
of both are importable from here too.
:class:`LearnerSpec` runs them all when it is made; the learners run the same functions on what
they are given directly (names or objects). An error names the options it is about as terms, so
each caller words it in its own terms: the library as keywords (``objective="volume_removal"``),
the command line as flags (``--objective volume_removal``, :meth:`SpecError.worded`).

Registry names (selectors, objectives, samplers, feature nets, a net's options) are checked by
their registries when the learner is built. Nothing here imports torch, so the command line
checks a spec before it loads.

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
>>> LearnerSpec(features="residual", train="legacy,epochs=300", disagreement=False).train
'legacy,epochs=300'
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .spec_errors import SpecError, keyword
from .spec_rules import (
    BETA_SCORING,
    COMPONENT_OPTIONS,
    DEFAULT_DELTA,
    DEFAULT_FEATURE_DIM,
    FEATURES,
    LEARNED_OPTIONS,
    NONBATCH,
    OBJECTIVE_LIKELIHOODS,
    SCORING,
    SYNTHESIS,
    TIES,
    TRAIN_OPTIONS,
    TRAIN_PRESETS,
    PlainOptions,
    changed_options,
    check_batch_size,
    check_component_options,
    check_count,
    check_delta,
    check_disagreement,
    check_features,
    check_learned_options,
    check_name,
    check_net_options,
    check_objective_likelihood,
    check_person_model,
    check_synthesis,
    check_ties,
    check_train,
    default_batch_size,
    default_feature_dim,
    default_objective,
    infers_beta,
    likelihoods_of,
    options_text,
    own_options,
    parse_options,
)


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
        features: ``"task"`` (the pool's), ``"learned"`` or ``"residual"`` (the task's,
            standardised, plus a small learned part).
        feature_net, feature_dim, ensemble, pretrain: the learned features' net, ``d`` per
            member (None: the kind's default, :func:`default_feature_dim`: 4, residual 1),
            members and self-supervised pre-training.
        feature_net_options: the net's keyword options as text, ``"hidden=16,layers=1"``
            (None: the kind's default).
        disagreement: score by the whole ensemble's information gain, which adds how much the
            members disagree (None: exactly where it applies, information gain under softmax).
        bayesian_head: sample each member's head from its posterior (None: True); False:
            each member's fitted head alone.
        train: how each member is fitted, as text: ``"legacy"`` (the earlier scheme) and/or
            ``key=value`` pairs of ``TrainConfig``'s fields, ``"epochs=200,lr=0.005"``
            (None: ``TrainConfig()``).
        sampler_options: the sampler class's own keyword options, ``{"warmup": 100, "thin": 10}``
            (None: its defaults); not those the learner sets (``prior``, ``beta``, ``device``, ...).
        selector_options: the selector's own keyword options, ``{"bandwidth": 1.0}`` for
            ``"dpp"`` (None: its defaults); not ``prefilter`` (a field of its own).

    The four before the last two are learned features' own (None with the task's). The last two
    take a mapping or options text (``"warmup=100,thin=10"``) and hold a read-only dict
    (:class:`~torchpref.spec_options.PlainOptions`), left out of :meth:`to_dict` when None.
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
    feature_net_options: str | None = None
    disagreement: bool | None = None
    bayesian_head: bool | None = None
    train: str | None = None
    sampler_options: Mapping[str, Any] | None = None
    selector_options: Mapping[str, Any] | None = None

    def __post_init__(self):
        for name in ("weak", "allow_repeats", "pretrain", "disagreement", "bayesian_head"):
            value = getattr(self, name)
            if not isinstance(value, bool) and not (value is None and name in LEARNED_OPTIONS):
                raise SpecError("{" + name + ":name} must be True or False, got {" + name + ":value}",
                                **{name: value})  # fmt: skip
        check_name(self.method, "method")
        check_name(self.objective, "objective", optional=True)
        check_name(self.likelihood, "likelihood", optional=True)
        check_name(self.sampler, "sampler")
        check_name(self.prior, "prior", optional=True)
        check_name(self.scoring, "scoring", SCORING)
        check_name(self.beta_scoring, "beta_scoring", BETA_SCORING)
        check_name(self.feature_net, "feature_net")
        check_count(self.samples, "samples")
        if self.prefilter is not None:
            check_count(self.prefilter, "prefilter")
        check_count(self.ensemble, "ensemble")
        if self.feature_dim is not None:
            check_count(self.feature_dim, "feature_dim")
        check_batch_size(self.method, self.batch_size)
        likelihood = check_ties(self.weak, self.likelihood, self.method)
        object.__setattr__(self, "likelihood", likelihood)
        check_delta(self.delta, likelihood)
        if self.delta is not None:
            object.__setattr__(self, "delta", float(self.delta))
        if self.objective is not None and likelihood is not None:
            supported = likelihoods_of(self.objective)
            check_objective_likelihood(self.objective, likelihood, supported, weak=self.weak)
        check_features(
            self.features, self.method, self.scoring,
            beta_prior=self.beta_prior, prior=self.prior, beta_scoring=self.beta_scoring,
        )  # fmt: skip
        beta_prior = check_person_model(self.beta, self.beta_prior, self.prior, likelihood)
        object.__setattr__(self, "beta_prior", beta_prior)
        if self.beta is not None:
            object.__setattr__(self, "beta", float(self.beta))
        check_synthesis(self.method, self.synthesis)
        object.__setattr__(self, "train", check_train(self.train))
        object.__setattr__(self, "feature_net_options", check_net_options(self.feature_net_options))
        check_learned_options(self.features, **{name: getattr(self, name) for name in LEARNED_OPTIONS})
        if self.features != "task":
            check_disagreement(self.disagreement, self.objective, likelihood)
        for kind, name in (("sampler", self.sampler), ("selector", self.method)):
            options = check_component_options(kind, name, getattr(self, f"{kind}_options"))
            object.__setattr__(self, f"{kind}_options", options)

    # ---- what the spec says ---------------------------------------------------------------
    @property
    def num_batch(self) -> int:
        """b, the batch size (its default when ``batch_size`` is None)."""
        return default_batch_size(self.method) if self.batch_size is None else self.batch_size

    @property
    def infers_beta(self) -> bool:
        """Whether the learner infers the rationality (:func:`infers_beta`; never with learned features)."""
        return self.features == "task" and infers_beta(self.beta, self.prior, self.likelihood)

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
        """The learned features' :class:`~torchpref.features.Learned` (None for the task's).

        Its :meth:`~torchpref.features.Learned.options` are the keyword arguments of
        :class:`~torchpref.features.NeuralActiveLearner` about the features; options left
        None take the kind's defaults.
        """
        if self.features == "task":
            return None
        from .features.spec import Learned, Residual
        from .features.training import TrainConfig

        options: dict[str, Any] = dict(net=self.feature_net, ensemble=self.ensemble, pretrain=self.pretrain)
        if self.feature_dim is not None:
            options["feature_dim"] = self.feature_dim
        if self.feature_net_options is not None:
            options["net_options"] = parse_options(self.feature_net_options, "feature_net_options")[1]
        if self.train is not None:
            options["train"] = TrainConfig.from_text(self.train)
        if self.disagreement is not None:
            options["disagreement"] = self.disagreement
        if self.bayesian_head is not None:
            options["bayesian_head"] = self.bayesian_head
        return (Residual if self.features == "residual" else Learned)(**options)

    def learner_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :class:`~torchpref.ActiveLearner` this spec makes.

        All but the run's own (``pool``, ``seed``, ``w_true``, ``holdout``, ``callbacks``,
        ``device``, ``workers``, ``task``). With learned features, ``features`` is the
        :meth:`features_object` (or its kind's name for the defaults), which makes
        ``ActiveLearner`` a :class:`~torchpref.features.NeuralActiveLearner`;
        :func:`torchpref.learner.make_learner` builds either class from the spec directly.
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
        for name in COMPONENT_OPTIONS:
            if getattr(self, name) is not None:
                kwargs[name] = dict(getattr(self, name))
        if self.features == "task":
            kwargs.update(scoring=self.scoring, beta_scoring=self.beta_scoring, synthesis=self.synthesis)
        else:  # the kind's name for its defaults, else its options
            learned = self.features_object()
            kwargs["features"] = self.features if learned == type(learned)() else learned
        return kwargs

    # ---- serialising ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Every field as a JSON-able dict (``beta_prior`` as a list).

        The sampler's and the selector's options are plain dicts, left out when None, so a spec
        without them reads as one made before they existed.
        """
        out = dataclasses.asdict(self)
        if out["beta_prior"] is not None:
            out["beta_prior"] = list(out["beta_prior"])
        for name in COMPONENT_OPTIONS:
            if out[name] is None:
                del out[name]
            else:
                out[name] = dict(out[name])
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

        The selector's saved options, and the sampler's that differ from its defaults
        (:func:`~torchpref.spec_options.changed_options`), are its ``selector_options`` and
        ``sampler_options``; the file's own objects carry them when it loads
        (:func:`~torchpref.learner.load_checkpoint`).
        """
        selector = config["selector"]
        options = config.get("likelihood_options") or {}
        sampler_options = config.get("sampler", {}).get("options") or {}
        prior = sampler_options.get("prior")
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
            sampler_options=changed_options("sampler", config["sampler"]["name"], sampler_options),
            selector_options=dict(selector.get("options") or {}) or None,
        )


FIELDS = tuple(f.name for f in dataclasses.fields(LearnerSpec))

__all__ = [
    "BETA_SCORING",
    "COMPONENT_OPTIONS",
    "DEFAULT_DELTA",
    "DEFAULT_FEATURE_DIM",
    "FEATURES",
    "FIELDS",
    "LEARNED_OPTIONS",
    "NONBATCH",
    "OBJECTIVE_LIKELIHOODS",
    "SCORING",
    "SYNTHESIS",
    "TIES",
    "TRAIN_OPTIONS",
    "TRAIN_PRESETS",
    "LearnerSpec",
    "PlainOptions",
    "SpecError",
    "check_batch_size",
    "check_component_options",
    "check_count",
    "check_delta",
    "check_disagreement",
    "check_features",
    "check_learned_options",
    "check_name",
    "check_net_options",
    "check_objective_likelihood",
    "check_person_model",
    "check_synthesis",
    "check_ties",
    "check_train",
    "default_batch_size",
    "default_feature_dim",
    "default_objective",
    "infers_beta",
    "keyword",
    "likelihoods_of",
    "options_text",
    "own_options",
    "parse_options",
]
