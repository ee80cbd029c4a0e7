"""A study's configuration: fixed when the study is created, stored in its database."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from ..checks import check_integer, check_positive
from ..errors import StudyError, ValidationError
from ..spec import COMPONENT_OPTIONS, FIELDS, LearnerSpec

ANSWERS = ("left", "right")
SAME = "same"
POPULATION = "samples=50,candidates=500"
"""A new study's round scoring (:class:`~torchpref.population.PopulationScoring` text): the
fastest setting measured within 0.005 alignment of exact scoring at N = 30
(``benchmarks/bench_population_quality.py``). A study stored without one scores exactly."""


@dataclass(frozen=True)
class StudyConfig:
    """Everything that decides which queries a participant sees.

    Attributes:
        task: the pool's task name (a registry name or a ``module:factory`` path).
        pool: absolute path of the pool folder.
        pool_identity: the pool's spec and size, checked whenever the study opens it.
        method: the batch selector's registry name (``nonbatch`` has no pool clips: refused).
        queries: N, the queries each participant answers.
        batch_size: b, the queries asked per batch (the last batch may be smaller).
        seed: the study seed; participant ``n`` (1, 2, ...) learns with seed ``seed + n - 1``.
        weak: "about the same" answers are allowed (the tie noise model with information gain).
        delta: the tie model's threshold (used when ``weak``).
        objective, likelihood, beta, samples, prefilter, sampler, prior: the learner's options
            (``None``: the learner's default).
        features: ``"task"`` (the pool's features), ``"learned"`` (an ensemble of feature
            nets trained on the answers, :class:`~torchpref.features.NeuralActiveLearner`) or
            ``"residual"`` (the pool's task features plus a small learned part).
        ensemble, feature_net, feature_dim, pretrain: the learned features' members, net, d and
            pre-training, as the learner spec's (:class:`~torchpref.spec.LearnerSpec`).
        feature_net_options, disagreement, bayesian_head, train: learned features' own options,
            as the spec's (``None``: the learner's default).
        sampler_options, selector_options: the sampler's and the selector's own keyword
            options, as the spec's (``None``: their defaults; left out of :meth:`to_json` then).
        clips: whether trajectories have video clips (a task that cannot render has none).
        repeats: queries asked a second time (sides swapped) to measure each participant's
            consistency, one per batch after the first; they are not told to the learner.
        frames, fps: at most ``frames`` frames per clip, played at ``fps``.
        public_url: the base of participant links (``http://127.0.0.1:8000`` by default).
        population: how much the rounds compute per participant, as
            :class:`~torchpref.population.PopulationScoring` text (``"exact"``, or e.g.
            ``"samples=200,candidates=2000"``; default :data:`POPULATION`).
    """

    task: str
    pool: str
    pool_identity: dict[str, Any]
    method: str = "successive_elimination"
    queries: int = 20
    batch_size: int = 5
    seed: int = 0
    weak: bool = False
    delta: float = 1.0
    objective: str | None = None
    likelihood: str | None = None
    beta: float | None = None  # None: each participant's rationality is inferred
    samples: int = 1000
    prefilter: int | None = None
    sampler: str = "adaptive_metropolis"
    prior: str | None = None
    features: str = "task"
    ensemble: int = 3
    feature_net: str = "mlp"
    feature_dim: int | None = None
    pretrain: bool = False
    feature_net_options: str | None = None
    disagreement: bool | None = None
    bayesian_head: bool | None = None
    train: str | None = None
    sampler_options: dict[str, Any] | None = None
    selector_options: dict[str, Any] | None = None
    clips: bool = True
    repeats: int = 0
    frames: int = 60
    fps: int = 15
    public_url: str = "http://127.0.0.1:8000"
    versions: dict[str, str] = field(default_factory=dict)
    population: str = POPULATION

    def __post_init__(self):
        check_integer(self.queries, "queries")
        check_positive(self.queries, "queries")
        check_integer(self.batch_size, "batch_size")
        check_positive(self.batch_size, "batch_size")
        check_integer(self.repeats, "repeats", low=0)
        check_positive(self.frames, "frames")
        check_positive(self.fps, "fps")
        self.learner_spec().check_study()  # every rule of the learner's options, and a study's own
        if not self.public_url.startswith(("http://", "https://")):
            raise ValidationError(f"public_url must start with http:// or https://, got {self.public_url!r}")
        self.population_scoring()  # a bad setting: one line naming it

    def population_scoring(self):
        """The rounds' :class:`~torchpref.population.PopulationScoring` (from :attr:`population`).

        Raises:
            ValidationError: text that is no setting.
        """
        from ..learner.batched import PopulationScoring

        return PopulationScoring.from_text(self.population)

    @property
    def answers(self) -> tuple[str, ...]:
        """The answers a participant may give: ``left``, ``right`` (and ``same`` when weak)."""
        return (*ANSWERS, SAME) if self.weak else ANSWERS

    @property
    def num_batches(self) -> int:
        """Batches of learning queries per participant: ``ceil(queries / batch_size)``."""
        return -(-self.queries // self.batch_size)

    @property
    def planted_repeats(self) -> int:
        """Repeats actually planted: one per batch after the first, at most ``repeats``."""
        return min(self.repeats, self.num_batches - 1)

    @property
    def total(self) -> int:
        """Queries each participant answers: the learning queries plus the planted repeats."""
        return self.queries + self.planted_repeats

    def participant_seed(self, number: int) -> int:
        """The learner seed of participant ``number`` (1-based): ``seed + number - 1``."""
        return self.seed + number - 1

    def learner_spec(self) -> LearnerSpec:
        """The participants' learner (:class:`~torchpref.spec.LearnerSpec`; seeds are per participant).

        Raises:
            SpecError: options that do not fit together.
        """
        # every field of the config that is a field of the spec (the same names)
        return LearnerSpec.from_settings({name: getattr(self, name) for name in SPEC_FIELDS})

    def learner_options(self) -> dict[str, Any]:
        """Keyword arguments for :class:`~torchpref.ActiveLearner` (all but pool, seed, device)."""
        return self.learner_spec().learner_kwargs()

    def to_json(self) -> str:
        """The configuration as JSON text (the sampler's and selector's options only when given)."""
        data = dataclasses.asdict(self)
        for name in COMPONENT_OPTIONS:
            if data[name] is None:
                del data[name]  # a study without them is stored as before they existed
            else:
                data[name] = dict(data[name])
        return json.dumps(data, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> StudyConfig:
        """The configuration :meth:`to_json` wrote, each value checked against its field's type.

        Raises:
            StudyError: unreadable JSON, a value of the wrong type, or one out of range (a
                damaged or edited database), in one line naming the field.
        """
        try:
            data = json.loads(text)
        except (TypeError, json.JSONDecodeError) as err:
            raise StudyError(f"the study's stored configuration is unreadable ({err})") from err
        if not isinstance(data, dict):
            raise StudyError("the study's stored configuration is not a JSON object (table meta is damaged)")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        data.setdefault("population", "exact")  # stored before the setting existed: exact rounds
        for name, value in data.items():
            if name in fields and not _has_type(value, fields[name].type):
                raise StudyError(
                    f"the study's stored configuration is damaged (table meta): {name} is {value!r}, "
                    f"not of type {fields[name].type}"
                )
        try:
            return cls(**{k: v for k, v in data.items() if k in fields})
        except (TypeError, ValueError) as err:
            raise StudyError(f"the study's stored configuration is damaged (table meta): {err}") from err


SPEC_FIELDS = tuple(f.name for f in dataclasses.fields(StudyConfig) if f.name in FIELDS)

_TYPES = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,), "None": (type(None),)}


def _has_type(value: Any, annotation: str) -> bool:
    """Whether a JSON value fits a field annotation written as text (``int``, ``float | None``, ...)."""
    for part in str(annotation).split("|"):
        part = part.strip()
        if part.startswith("dict"):
            if isinstance(value, dict):
                return True
            continue
        kinds = _TYPES.get(part)
        if kinds is None:
            return True  # a type this check does not know: left to the constructor
        if isinstance(value, bool) and bool not in kinds:
            continue  # JSON true is no number here
        if isinstance(value, kinds):
            return not (isinstance(value, float) and value != value)  # NaN is no value of a study
    return False
