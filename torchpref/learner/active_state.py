"""Saving and loading an :class:`~torchpref.ActiveLearner`: its configuration, its state, its file.

A saved learner is rebuilt from its configuration over the same pool (checked by task spec,
size and a digest of ``psi``), then takes the saved state, so that a resumed run continues
exactly where it stopped.
"""

from __future__ import annotations

import inspect
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from .. import selectors
from ..checks import check_answers
from ..errors import PoolError, UnknownNameError, UnsupportedError, ValidationError
from ..likelihood import make_noise_model
from ..pool import QueryPool, content_hash, describe_spec, spec_identity
from ..posterior import SAMPLERS, ChainState, make_sampler
from ..posterior.samples import Samples
from ..selectors import Selector
from ..spec import COMPONENT_OPTIONS, LearnerSpec, SpecError
from .files import read_learner_file, saved_user, write_learner_file
from .options import NONBATCH
from .records import BatchRecord

if TYPE_CHECKING:
    from ..users import User

SAVE_FORMAT = "torchpref.learner/1"


class Saving:
    """The saving half of :class:`~torchpref.ActiveLearner` (configuration, state, file)."""

    def config(self) -> dict[str, Any]:
        """The learner's configuration as JSON: what :meth:`load` rebuilds it from.

        Raises:
            UnsupportedError: a part given as an object that cannot be named (a selector
                function or objective factory outside the registries, an unregistered sampler
                class, a sampler option that is not a plain value).
        """
        return {
            "selector": self._selector_config(),
            "objective": self._objective_config(),
            "likelihood": self.likelihood,
            "beta": self.beta,
            **({"beta_prior": list(self.beta_prior)} if self.infers_beta else {}),
            **({"beta_scoring": self.beta_scoring} if self.infers_beta else {}),
            **({"likelihood_options": self.noise.options()} if self.noise.options() else {}),
            "sampler": self._sampler_config(),
            "batch_size": self.batch_size,
            "num_samples": self.num_samples,
            "scoring": self.scoring,
            "allow_repeats": self.allow_repeats,
            "seed": self.seed,
            "workers": self.workers,
            **({"synthesis": self.synthesis} if self.synthesis != "auto" else {}),  # files before it: auto
        }

    def spec(self) -> LearnerSpec:
        """The learner's recipe, :class:`~torchpref.spec.LearnerSpec`, of its :meth:`config`.

        Names and plain options only: a selector's or sampler's own options (a DPP's ``gamma``,
        the chains) are the file's, beside it (:func:`~torchpref.learner.load_checkpoint`).

        Raises:
            UnsupportedError: a part given as an object that cannot be named (see :meth:`config`).
        """
        return LearnerSpec.from_config(self.config())

    def _selector_config(self) -> dict[str, Any]:
        if self.selector is None:
            if self.task is not None and spec_identity(self.task.spec()) != spec_identity(self.pool.spec):
                raise UnsupportedError(
                    "cannot save the learner: its task differs from the pool's task spec, and only "
                    "the pool's task can be rebuilt"
                )
            return {"name": NONBATCH}
        name, fn = self.selector.name, self.selector.fn
        if name not in selectors.SELECTORS or selectors.SELECTORS.get(name) is not fn:
            raise UnsupportedError(
                f"cannot save the learner: its selector function {name!r} is not in the selector "
                "registry; register it (torchpref.selectors.register_selector) or pass a registry name"
            )
        options = dict(self.selector.options)
        _check_json(options, f"the options of selector {name!r}")
        return {"name": name, "prefilter": self.selector.prefilter, "options": options}

    def _objective_config(self) -> str:
        from ..objectives import OBJECTIVES

        name = self.objective_name
        if name not in OBJECTIVES or OBJECTIVES.get(name) is not self.objective_factory:
            raise UnsupportedError(
                f"cannot save the learner: its objective {name!r} is a factory or class outside the "
                "objective registry; pass a registry name (torchpref.objectives.OBJECTIVES)"
            )
        return name

    def _sampler_config(self) -> dict[str, Any]:
        sampler, cls = self.sampler, type(self.sampler)
        if sampler.name not in SAMPLERS or SAMPLERS.get(sampler.name) is not cls:
            raise UnsupportedError(
                f"cannot save the learner: its sampler class {cls.__name__} is not in the sampler registry"
            )
        options: dict[str, Any] = {}
        for key, param in inspect.signature(cls.__init__).parameters.items():
            if key in ("self", "dim", "likelihood", "beta", "device"):
                continue
            if key in ("beta_median", "beta_sigma") and not sampler.infers_beta:
                continue  # the prior of an inferred beta: no option of a fixed-beta sampler's file
            if key == "beta_metric" and sampler.beta_metric is None:
                continue  # its default: files from before the option read the same
            if key == "dtype":
                options[key] = str(sampler.dtype).removeprefix("torch.")
            elif key == "initial_cov":
                given = (getattr(self, "sampler_options", None) or {}).get(key, param.default)
                eye = torch.eye(sampler.state_width, device=sampler.device, dtype=sampler.dtype)
                if not isinstance(given, (int, float)) or not torch.equal(
                    sampler.initial_chol, torch.linalg.cholesky(given * eye)
                ):
                    raise UnsupportedError(
                        f"cannot save the learner: sampler option initial_cov of {cls.__name__} is not "
                        "a number it was given, and only plain option values are saved"
                    )
                if given != param.default:  # a number given (sampler_options): files before it read the same
                    options[key] = given
            elif hasattr(sampler, key):
                options[key] = getattr(sampler, key)
            else:
                raise UnsupportedError(
                    f"cannot save the learner: sampler option {key!r} of {cls.__name__} cannot be read back"
                )
        _check_json(options, f"the options of sampler {sampler.name!r}")
        return {"name": sampler.name, "options": options}

    def pool_identity(self) -> dict[str, Any]:
        """What identifies the learner's pool in a saved file: its task spec, size and psi digest."""
        return {
            "spec": self.pool.spec,
            "size": len(self.pool),
            "digest": content_hash({"psi": self.pool.psi.float().cpu()}),
        }

    def state_dict(self) -> dict[str, Any]:
        """The learner's whole state: tensors by name, plus JSON-able ``config``, ``pool``, ``state``.

        Tensors (CPU): ``answered.psi [n, d]``, ``answered.answers [n]``, ``asked [K]`` (bool),
        ``pending.{ids, indices} [p]``, ``pending.psi [p, d]``, ``pending.inputs [p, 2, z]``,
        ``rng.{sampler, selector, scoring, synth}`` (generator states, uint8),
        ``chain.{samples, psi, answers}`` (the sampler's warm start, when drawn),
        ``posterior.samples [M, d]`` (the current draw, when drawn), ``w_true [d]`` and
        ``holdout [H, d]`` (when given). :meth:`save` writes it as one safetensors file.

        Raises:
            UnsupportedError: see :meth:`config`.
        """
        z = self.pool.inputs.shape[-1] if self.pool.inputs is not None else 0
        tensors: dict[str, Tensor] = {**self.ledger.state_tensors(z), **self.streams.state_tensors()}
        if self.chain_state is not None:
            tensors.update({f"chain.{k}": v for k, v in self.chain_state.to_tensors().items()})
        drawn = self._samples is not None and self._samples_n >= 0
        if drawn:
            tensors["posterior.samples"] = self._samples.samples
            if self._samples.beta is not None:
                tensors["posterior.beta"] = self._samples.beta
        if self.w_true is not None:
            tensors["w_true"] = self.w_true
        if self.holdout is not None:
            tensors["holdout"] = self.holdout
        state = {
            "next_id": self.ledger.next_id,
            "samples_n": self._samples_n if drawn else -1,
            "diagnostics": {k: float(v) for k, v in self._samples.diagnostics.items()} if drawn else {},
            "sample_seconds": self._sample_seconds,
            "last_batch": self._last_batch,
        }
        out: dict[str, Any] = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
        out.update(config=self.config(), pool=self.pool_identity(), state=state)
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Take the state :meth:`state_dict` returned (for a learner of the same config and pool).

        Raises:
            PoolError: the state belongs to a pool of another task spec, size or content.
            ValidationError: the state is of a learner configured otherwise, or malformed.
        """
        saved, mine = state["pool"], self.pool_identity()
        if spec_identity(saved["spec"]) != spec_identity(mine["spec"]) or saved["size"] != mine["size"]:
            raise PoolError(
                f"the saved learner was built for a pool of {_describe_pool(saved)}, "
                f"not for this pool of {_describe_pool(mine)}"
            )
        if saved["digest"] != mine["digest"]:
            raise PoolError(
                f"the saved learner was built for another pool of {_describe_pool(saved)} "
                f"(psi digest {saved['digest'][:12]}, this pool's {mine['digest'][:12]})"
            )
        ignore = ("workers",)
        theirs = {k: v for k, v in _upgraded(state["config"]).items() if k not in ignore}
        ours = {k: v for k, v in self.config().items() if k not in ignore}
        if json.dumps(theirs, sort_keys=True) != json.dumps(ours, sort_keys=True):
            keys = theirs.keys() | ours.keys()
            diff = sorted(k for k in keys if _json(theirs.get(k)) != _json(ours.get(k)))
            raise ValidationError(
                f"the saved learner is configured otherwise (differs in: {', '.join(diff)}); "
                "rebuild it with ActiveLearner.load"
            )
        dev, meta = self.device, state["state"]
        psi, answers = state["answered.psi"], state["answered.answers"]
        check_answers(answers, psi.shape[0], allow_ties=self.noise.supports_ties)
        if self.selector is not None:  # pool queries: each answered psi is a row the learner asked
            _check_pool_rows(psi, self.pool.psi[state["asked"].to(self.pool.psi.device, torch.bool)])
        self.ledger.load_state_tensors(state, meta["next_id"])
        self.streams.load_state_tensors(state)
        chain = {k: state[f"chain.{k}"] for k in ChainState.KEYS if f"chain.{k}" in state}
        self.chain_state = (
            ChainState.from_tensors({k: v.to(dev) for k, v in chain.items()}) if chain else None
        )
        if "posterior.samples" in state and meta["samples_n"] >= 0:
            beta = state.get("posterior.beta")
            self._samples = Samples(
                state["posterior.samples"].to(dev),
                dict(meta["diagnostics"]),
                self.chain_state,
                None if beta is None else beta.to(dev),
            )
            self._samples_n = int(meta["samples_n"])
        else:
            self._samples, self._samples_n = None, -1
        self._sample_seconds = float(meta["sample_seconds"])
        self._last_batch = meta["last_batch"]

    def save(
        self,
        path: str | os.PathLike,
        *,
        user: User | None = None,
        records: Sequence[BatchRecord] = (),
        extra: dict[str, Any] | None = None,
    ) -> None:
        """Write the learner's state to ``path`` atomically: one safetensors file, no pickle.

        The tensors of :meth:`state_dict` (and the user's, prefixed ``user.``) are the file's
        tensors; its JSON (config, pool identity, counters, ``records``, ``extra``) is the
        metadata entry ``"torchpref"``. A crash mid-write leaves the previous file intact.

        Args:
            path: the file to write (its folder is created).
            user: a user whose state to save with it (a :class:`~torchpref.users.SimulatedUser`),
                so that a resumed simulated run is exact.
            records: the records of the batches so far, to hand back on loading.
            extra: more JSON for the caller (the CLI keeps its flags here).

        Raises:
            UnsupportedError: a part that cannot be named (see :meth:`config`), or a user
                without a ``state_dict``.

        >>> import tempfile, torch
        >>> from torchpref import ActiveLearner, QueryPool, SimulatedUser, envs
        >>> pool = QueryPool.sample(envs.make("lds", dim=2), 50, seed=0)
        >>> learner = ActiveLearner(pool, batch_size=2, num_samples=50)
        >>> records = learner.run(SimulatedUser(torch.tensor([1.0, 0.0]), seed=0), 4)
        >>> path = tempfile.mkdtemp() + "/learner.safetensors"
        >>> learner.save(path)
        >>> ActiveLearner.load(path, pool).num_answered
        4
        """
        state = self.state_dict()
        tensors = {k: v for k, v in state.items() if isinstance(v, Tensor)}
        meta = {k: v for k, v in state.items() if not isinstance(v, Tensor)}
        write_learner_file(path, tensors, meta, SAVE_FORMAT, user=user, records=records, extra=extra)

    @classmethod
    def load(cls, path: str | os.PathLike, pool: QueryPool, **overrides: Any) -> Saving:
        """The learner saved in ``path`` by :meth:`save`, over ``pool``.

        Args:
            path: a file written by :meth:`save`.
            pool: the pool it was saved with (the same task spec and content).
            **overrides: ``callbacks``, ``device``, ``workers`` or ``task`` for the rebuilt learner.

        Raises:
            PoolError: a pool of another spec, size or content.
            ValidationError: not a torchpref learner file.
        """
        return load_checkpoint_of(cls, path, pool, **overrides).learner


def _upgraded(config: dict[str, Any]) -> dict[str, Any]:
    """A saved config in today's terms (files from before ``beta_scoring`` scored each sample at its beta)."""
    if "beta_prior" in config and "beta_scoring" not in config:
        return {**config, "beta_scoring": "joint"}
    return config


def _json(value: object) -> str:
    return json.dumps(value, sort_keys=True)  # 1 and 1.0 differ here, as in the saved file


def _check_pool_rows(psi: Tensor, asked: Tensor) -> None:
    """Refuse a saved ``answered.psi [n, d]`` with a row that is none of the ``asked [k, d]`` pool rows."""
    if psi.shape[0] == 0:
        return
    asked = asked.detach().cpu().float()
    if asked.shape[0] and psi.shape[-1] == asked.shape[-1]:
        found = (psi.detach().cpu().float()[:, None, :] == asked[None]).all(-1).any(-1)
    else:
        found = torch.zeros(psi.shape[0], dtype=torch.bool)
    if not bool(found.all()):
        row = int((~found).nonzero()[0])
        raise ValidationError(
            f"the saved learner's answered.psi row {row} is not a row of the pool it asked "
            "(a damaged file, or a learner of another pool)"
        )


def _describe_pool(identity: dict[str, Any]) -> str:
    return f"{describe_spec(identity['spec'])}, K={identity['size']}"


def _check_json(value: object, what: str) -> None:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise UnsupportedError(f"cannot save the learner: {what} are not plain JSON values ({err})") from err


@dataclass(frozen=True)
class Checkpoint:
    """What a file written by :meth:`ActiveLearner.save` holds, rebuilt.

    Attributes:
        learner: the learner, in the state it was saved in.
        user: the saved :class:`~torchpref.users.SimulatedUser` (its generator included), or None.
        records: the saved :class:`BatchRecord` list.
        extra: the caller's JSON given to ``save``.
    """

    learner: Any
    user: Any
    records: list[BatchRecord]
    extra: dict[str, Any]


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """The JSON and the tensors of a file written by :meth:`ActiveLearner.save`.

    Raises:
        FileNotFoundError: no file there. ValidationError: not a torchpref learner file.
    """
    return read_learner_file(path, SAVE_FORMAT, "torchpref learner")


def load_checkpoint_of(cls: type, path: str | os.PathLike, pool: QueryPool, **overrides: Any) -> Checkpoint:
    """A ``cls`` learner (an ``ActiveLearner``), user, records and extra JSON saved in ``path``.

    The learner is rebuilt from the saved configuration over ``pool`` (refused unless it is the
    pool it was saved with), then takes the saved state.

    Args:
        cls: the learner class to rebuild (:class:`~torchpref.ActiveLearner`).
        path: a file written by :meth:`ActiveLearner.save`.
        pool: the pool it was saved with.
        **overrides: ``callbacks``, ``device``, ``workers`` or ``task`` for the rebuilt learner.
    """
    meta, tensors = read_checkpoint(path)
    unknown = sorted(set(overrides) - {"callbacks", "device", "workers", "task"})
    if unknown:
        raise UnknownNameError(
            f"unknown override(s) {', '.join(unknown)}; valid: callbacks, device, task, workers"
        )
    cfg = _upgraded(meta["config"])
    try:
        spec = LearnerSpec.from_config(cfg)  # the recipe the file carries, checked by every rule
    except SpecError as err:
        raise ValidationError(f"{os.fspath(path)} holds a learner that cannot be built: {err}") from None
    saved = meta["pool"]
    if spec_identity(saved["spec"]) != spec_identity(pool.spec) or saved["size"] != len(pool):
        raise PoolError(
            f"{os.fspath(path)} was saved with a pool of {_describe_pool(saved)}, not "
            f"{_describe_pool({'spec': pool.spec, 'size': len(pool)})}"
        )
    device = torch.device(overrides.get("device", "cpu"))
    beta = 1.0 if cfg["beta"] is None else cfg["beta"]  # inferred: the saved sampler's prior carries it
    noise = make_noise_model(cfg["likelihood"], beta, **cfg.get("likelihood_options", {}))
    options = dict(cfg["sampler"]["options"])
    if "dtype" in options:
        options["dtype"] = getattr(torch, options["dtype"])
    sampler = make_sampler(cfg["sampler"]["name"], pool.dim, likelihood=noise, device=device, **options)
    sel = cfg["selector"]
    selector = (
        NONBATCH
        if sel["name"] == NONBATCH
        else Selector(sel["name"], prefilter=sel["prefilter"], **sel["options"])
    )
    kwargs = spec.learner_kwargs()
    for name in ("selector", "prefilter", "likelihood", "delta", "sampler", "prior", *COMPONENT_OPTIONS):
        kwargs.pop(name, None)  # the file's own objects carry them, with their options
    learner = cls(
        pool,
        **kwargs,
        selector=selector,
        likelihood=noise,
        sampler=sampler,
        w_true=tensors.get("w_true"),
        holdout=tensors.get("holdout"),
        callbacks=overrides.get("callbacks", ()),
        seed=cfg["seed"],
        device=device,
        task=overrides.get("task"),
        workers=overrides.get("workers", cfg["workers"]),
    )
    if spec.sampler_options is not None:  # what its sampler was made with, as a learner given them keeps
        learner.sampler_options = dict(spec.sampler_options)
    state: dict[str, Any] = {k: v for k, v in tensors.items() if not k.startswith("user.")}
    state.update(config=cfg, pool=saved, state=meta["state"])
    try:
        learner.load_state_dict(state)
    except (KeyError, TypeError, AttributeError, IndexError, RuntimeError) as err:
        what = f"no entry {err}" if isinstance(err, KeyError) else str(err)
        raise ValidationError(f"{os.fspath(path)} is malformed: {what}") from err
    records = [BatchRecord.from_json(r) for r in meta.get("records", [])]
    return Checkpoint(learner, saved_user(meta, tensors), records, dict(meta.get("extra") or {}))
