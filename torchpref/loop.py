"""What both learners share: the records of a batch, the seeds of a run, the option defaults.

:class:`~torchpref.ActiveLearner` (the task's features) and
:class:`~torchpref.features.NeuralActiveLearner` (learned features) hand out the same
:class:`Batch` and emit the same :class:`BatchRecord`, derive their random streams with
:func:`derive_seed`, and resolve their selector and noise model the same way.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .errors import TorchprefTypeError, TorchprefWarning, UnsupportedError, ValidationError
from .likelihood import NoiseModel, make_noise_model
from .objectives import Objective, objective_factory, objective_name
from .posterior import Sampler
from .selectors import Selector


@dataclass(frozen=True)
class Batch:
    """Queries handed to a user.

    Attributes:
        ids: ``[b]`` int64 query ids (unique within a learner; pass them back to ``tell``).
        indices: ``[b]`` int64 pool indices (``-1`` for synthesised queries).
        inputs: ``[b, 2, z]`` both sides' inputs.
        psi: ``[b, d]`` feature differences.
        values: ``[b]`` objective values (NaN for the random first batch).
    """

    ids: Tensor
    indices: Tensor
    inputs: Tensor
    psi: Tensor
    values: Tensor

    def __len__(self) -> int:
        return self.ids.numel()


@dataclass(frozen=True)
class BatchRecord:
    """What happened in one batch, emitted to callbacks after its answers.

    Attributes:
        queries: queries answered so far.
        alignment: ``w_true . w_hat / |w_hat|`` (None without ``w_true``).
        w_hat: ``[d]`` posterior mean of the unit samples.
        diagnostics: the sampler's (acceptance rate, ESS, R-hat, ...).
        indices: pool indices of the batch (``-1`` where synthesised).
        answers: the batch's answers.
        objective: objective values of the chosen queries (NaN for a random batch).
        sample_seconds: seconds to draw the posterior after this batch's answers.
        select_seconds: seconds to score and select this batch (0 for the random first batch).
        holdout_accuracy: share of held-out pairs whose true answer ``w_hat`` predicts.
        beta_mean: the posterior mean of the person's rationality, where it is inferred.
        beta_interval: its central 90% posterior interval ``[5%, 95%]``, where it is inferred.
        extra: method-specific fields (e.g. synthesised inputs and psi).
    """

    queries: int
    alignment: float | None
    w_hat: list[float]
    diagnostics: dict[str, float]
    indices: list[int]
    answers: list[int]
    objective: list[float]
    sample_seconds: float
    select_seconds: float
    holdout_accuracy: float | None = None
    beta_mean: float | None = None
    beta_interval: list[float] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The record as a flat JSON-able dict (the ``extra`` fields merged in)."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "extra"}
        out.update(self.extra)
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> BatchRecord:
        """The record :meth:`to_json` wrote (fields it does not know go back into ``extra``)."""
        names = [k for k in cls.__dataclass_fields__ if k != "extra"]
        known = {k: data[k] for k in names if k in data}
        return cls(**known, extra={k: v for k, v in data.items() if k not in names})


def derive_seed(seed: int, stream: str) -> int:
    """A seed for one named random stream of a run (sampler, selector, ...)."""
    words = [int(seed), *stream.encode()]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint64)[0] >> np.uint64(1))


NONBATCH = "nonbatch"  # the selector value that synthesises each query instead of choosing from the pool
SCORING = ("exact", "two_stage")


DEFAULT_OBJECTIVE = "information_gain"  # measured best against the paper's setting: docs/results/same_work.md


def default_objective(likelihood: str | NoiseModel | None) -> str:
    """The objective a run uses unless given: it follows the noise model.

    Information gain under Bradley-Terry learns best in the paper's setting (a noisy softmax
    user; measured in ``docs/results/same_work.md``), so it is the default; asking for the
    paper's likelihood gives the paper's volume removal, its exact configuration.

    >>> default_objective(None), default_objective("softmax"), default_objective("paper")
    ('information_gain', 'information_gain', 'volume_removal')
    >>> default_objective("weak")  # volume removal has no form for tie answers
    'information_gain'

    """
    name = likelihood.name if isinstance(likelihood, NoiseModel) else likelihood
    return "volume_removal" if name == "paper" else DEFAULT_OBJECTIVE


def default_likelihood(objective: str | type[Objective] | Callable[..., Objective]) -> str:
    """The noise model an objective implies: its class's ``default_likelihood``.

    ``"softmax"`` for information gain (a proper distribution over the answers), the paper's
    ``"paper"`` for volume removal.

    >>> default_likelihood("information_gain"), default_likelihood("volume_removal")
    ('softmax', 'paper')
    """
    cls = objective_factory(objective)[1]
    return cls.default_likelihood if cls is not None else "paper"


def default_batch_size(selector: object) -> int:
    """``b`` when none is given: 1 for the non-batch method, else 10 (the paper's)."""
    return 1 if selector == NONBATCH else 10


def resolve_selector(selector, prefilter: int | None) -> Selector | None:
    """The run's selector object (``None`` for the non-batch method)."""
    if isinstance(selector, Selector):
        if prefilter is not None:
            raise UnsupportedError(
                f"prefilter={prefilter} given beside {selector!r}; set it on the Selector instead"
            )
        return selector
    if selector == NONBATCH:
        return None
    if isinstance(selector, str) or callable(selector):
        return Selector(selector, prefilter=prefilter)
    raise TorchprefTypeError(
        f"selector must be a Selector, a selector function or a registry name, got {type(selector).__name__}"
    )


def resolve_noise(
    likelihood, beta: float, delta: float | None, sampler, objective, objective_class
) -> NoiseModel:
    """The run's one noise model, checked against the objective."""
    if delta is not None and likelihood != "weak":
        if isinstance(likelihood, NoiseModel):
            where = "given beside a NoiseModel object; set it there (WeakPreference(delta=...))"
        else:
            where = f'given beside likelihood={likelihood!r}; pass likelihood="weak" with it'
        raise UnsupportedError(f'delta={delta!r} is the tie threshold of likelihood="weak", {where}')
    if isinstance(likelihood, NoiseModel):
        noise = likelihood
    elif likelihood is None and isinstance(sampler, Sampler):
        noise = sampler.noise
    elif likelihood is None:
        noise = make_noise_model(default_likelihood(objective), beta)
    elif isinstance(likelihood, str):
        noise = make_noise_model(likelihood, beta, **({} if delta is None else {"delta": delta}))
    else:
        raise TorchprefTypeError(
            f"likelihood must be a name, a NoiseModel or None, got {type(likelihood).__name__}"
        )
    supported = getattr(objective_class, "likelihoods", None)
    if supported is not None and noise.name not in supported:
        raise UnsupportedError(
            f'objective "{objective_name(objective_class, objective_class)}" needs likelihood='
            + " or ".join(f'"{n}"' for n in supported)
            + f', not "{noise.name}"'
            + (" (the paper's likelihood does not sum to 1 over the answers)" * (noise.name == "paper"))
            + (
                " (it has no form for tie answers; use objective information_gain with them)"
                * noise.supports_ties
            )
            + "; pass one of those or leave likelihood out"
        )
    return noise


# ---- saved learner files ----------------------------------------------------------------------
def write_learner_file(
    path: str | os.PathLike,
    tensors: dict[str, Tensor],
    meta: dict[str, Any],
    fmt: str,
    *,
    user: Any = None,
    records: Sequence[BatchRecord] = (),
    extra: dict[str, Any] | None = None,
) -> None:
    """Write a learner's ``tensors`` and JSON ``meta`` to ``path`` atomically: one safetensors file.

    The user's state (a simulated user's ``state_dict``) goes in as ``user.*`` tensors and the
    ``"user"`` entry, ``records`` and ``extra`` into the JSON, which is the metadata entry
    ``"torchpref"`` with ``"format": fmt``. A crash mid-write leaves the previous file intact.

    Raises:
        UnsupportedError: a user without a ``state_dict``.
    """
    from safetensors.torch import save

    from .pool import _write_bytes

    tensors, meta = dict(tensors), dict(meta)
    if user is not None:
        if not hasattr(user, "state_dict"):
            raise UnsupportedError(
                f"cannot save the user: {type(user).__name__} has no state_dict; save without user="
            )
        user_state = user.state_dict()
        tensors.update({f"user.{k}": v for k, v in user_state.items() if isinstance(v, Tensor)})
        meta["user"] = {k: v for k, v in user_state.items() if not isinstance(v, Tensor)}
    meta["records"] = [r.to_json() for r in records]
    meta["extra"] = extra or {}
    meta["format"] = fmt
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.contiguous() for k, v in tensors.items()}
    text = json.dumps(meta, allow_nan=True)
    digests = json.dumps(content_digests(tensors, json.loads(text)), sort_keys=True)
    data = save(tensors, metadata={"torchpref": text, DIGESTS_KEY: digests})
    _write_bytes(path, data, fsync=True)


DIGESTS_KEY = "torchpref.sha256"  # the safetensors metadata entry of a learner file's content digests


def tensor_digest(name: str, t: Tensor) -> str:
    """SHA-256 of one tensor: ``name:dtype:shape;`` then its bytes (any dtype, CPU or not).

    >>> import torch
    >>> tensor_digest("x", torch.zeros(2))[:12] == tensor_digest("x", torch.zeros(2))[:12]
    True
    """
    import hashlib

    t = t.detach().cpu().contiguous()
    h = hashlib.sha256(f"{name}:{str(t.dtype).removeprefix('torch.')}:{list(t.shape)};".encode())
    if t.numel():
        h.update(memoryview(t.reshape(-1).view(torch.uint8).numpy()).cast("B"))
    return h.hexdigest()


def canonical_json(value: Any) -> bytes:
    """``value`` as canonical JSON bytes: sorted keys, no spaces (what a digest is taken of)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()


def content_digests(tensors: dict[str, Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    """The digests that make a learner file or checkpoint self-checking.

    Every tensor by name (:func:`tensor_digest`), the JSON metadata (SHA-256 of its
    :func:`canonical_json`) and the whole (a digest over the sorted names, their digests and
    the metadata's), so that a new tensor or key a learner adds is covered without a change here.

    Args:
        tensors: the file's tensors by name (any dtype and shape).
        meta: its JSON-able metadata, as read back (JSON objects' keys are strings).

    Returns:
        ``{"tensors": {name: hex}, "meta": hex, "all": hex}``.
    """
    import hashlib

    per = {k: tensor_digest(k, tensors[k]) for k in sorted(tensors)}
    meta_digest = hashlib.sha256(canonical_json(meta)).hexdigest()
    whole = hashlib.sha256(canonical_json({"tensors": per, "meta": meta_digest})).hexdigest()
    return {"tensors": per, "meta": meta_digest, "all": whole}


def check_digests(digests: Any, tensors: dict[str, Tensor], meta: dict[str, Any], where: str) -> None:
    """Refuse ``tensors`` and ``meta`` unless they match the ``digests`` written with them.

    Raises:
        ValidationError: one line naming what differs (a tensor by name, a missing or extra
            tensor, the metadata, or the digests themselves).
    """
    if not isinstance(digests, dict) or not isinstance(digests.get("tensors"), dict):
        raise ValidationError(f"{where} is damaged: its content digests are unreadable")
    written = digests["tensors"]
    missing = sorted(set(written) - set(tensors))
    extra = sorted(set(tensors) - set(written))
    if missing or extra:
        what = f"tensor {missing[0]!r} is missing" if missing else f"tensor {extra[0]!r} is not its own"
        raise ValidationError(f"{where} is damaged: {what}")
    for name in sorted(tensors):
        if tensor_digest(name, tensors[name]) != written[name]:
            raise ValidationError(f"{where} is damaged: tensor {name!r} does not match its SHA-256")
    mine = content_digests(tensors, meta)
    if mine["meta"] != digests.get("meta"):
        raise ValidationError(f"{where} is damaged: its JSON metadata does not match its SHA-256")
    if mine["all"] != digests.get("all"):
        raise ValidationError(f"{where} is damaged: its content digests do not match each other")


def read_learner_file(
    path: str | os.PathLike, fmt: str, what: str
) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """The JSON and the tensors of a file :func:`write_learner_file` wrote with format ``fmt``.

    The file's content digests are checked first (:func:`check_digests`); a file written before
    torchpref wrote them loads with a :class:`~torchpref.errors.TorchprefWarning`.

    Raises:
        FileNotFoundError: no file there. ValidationError: a damaged file (naming the tensor or
            the metadata that does not match its SHA-256), or not such a file (``what`` names it).
    """
    from safetensors import safe_open

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no saved learner at {path}")
    try:
        with safe_open(path, framework="pt") as f:
            entries = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
    except Exception as err:  # safetensors raises its own error types for damaged files
        raise ValidationError(
            f"{path} is damaged or not a saved torchpref learner (unreadable safetensors: {err})"
        ) from err
    text, digests = entries.get("torchpref"), entries.get(DIGESTS_KEY)
    try:
        meta = json.loads(text) if text is not None else None
        digests = json.loads(digests) if digests is not None else None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValidationError(f"{path} is damaged: its JSON metadata is unreadable ({err})") from err
    if not isinstance(meta, dict):
        raise ValidationError(f"{path} is not a saved {what} (no torchpref metadata)")
    if digests is None:
        warnings.warn(
            f"{path} has no content digests (saved by an older torchpref), so damage cannot be "
            "detected; save it again to add them",
            TorchprefWarning,
            stacklevel=3,
        )
    else:
        check_digests(digests, tensors, meta, path)
    found = meta.get("format")
    if found != fmt:
        raise ValidationError(f"{path} is not a saved {what}: its format is {found!r}, not {fmt!r}")
    return meta, tensors


def saved_user(meta: dict[str, Any], tensors: dict[str, Tensor]):
    """The simulated user saved with a learner file, or None if none was."""
    if "user" not in meta:
        return None
    from .users import SimulatedUser

    user_state = {k[len("user.") :]: v for k, v in tensors.items() if k.startswith("user.")}
    return SimulatedUser.from_state_dict({**user_state, **meta["user"]})
