"""Saving and loading the learned-features learner: its options, members, answers and file."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ..errors import UnsupportedError, ValidationError
from ..features.training import TrainConfig
from ..spec import LearnerSpec, SpecError, options_text
from .files import read_learner_file, saved_user, write_learner_file
from .records import BatchRecord

if TYPE_CHECKING:
    from ..envs import Task
    from ..pool import QueryPool
    from ..users import User

SAVE_FORMAT = "torchpref.neural_learner/1"

# what the options of a file written before they existed mean (that learner's behaviour)
LEGACY_OPTIONS = {"residual": False, "disagreement": False, "bayesian_head": True}


def saved_options(options: dict[str, Any]) -> dict[str, Any]:
    """A file's options completed with the meaning of those it predates (:data:`LEGACY_OPTIONS`)."""
    import dataclasses

    out = {**LEGACY_OPTIONS, **options}
    out["train"] = dataclasses.asdict(TrainConfig.from_saved(options["train"]))
    return out


def _check_answered_indices(tensors: dict[str, Tensor], size: int) -> None:
    """Refuse saved ``answered.indices [n]`` outside the pool of ``size`` or not marked asked."""
    idx, asked = tensors["answered.indices"].long(), tensors["asked"].bool()
    if asked.shape != (size,):
        raise ValidationError(f"the saved learner's asked mask has shape {list(asked.shape)}, not [{size}]")
    bad = (idx < 0) | (idx >= size)
    if not bool(bad.any()):
        bad = ~asked[idx]
    if bool(bad.any()):
        row = int(bad.nonzero()[0])
        raise ValidationError(
            f"the saved learner's answered.indices entry {row} is not a query of the pool it asked "
            "(a damaged file, or a learner of another pool)"
        )


def neural_kwargs(spec: LearnerSpec) -> dict[str, Any]:
    """The keyword arguments of :class:`~torchpref.features.NeuralActiveLearner` a spec makes.

    All but the run's own (``pool``, ``task``, ``seed``, ``w_true``, ``holdout``, ``callbacks``,
    ``device``, ``workers``); ``spec`` is one of learned features.
    """
    kwargs = spec.learner_kwargs()
    kwargs.pop("features")
    return {**kwargs, **spec.features_object().options()}


# what a learner file keeps beside its spec, its own: the seed, and how trajectories are read
# and fitted (``train`` exactly as written, whatever the defaults of a later version)
FILE_OWN = ("seed", "chunk", "trajectories", "train")


class NeuralSaving:
    """The saving half of :class:`~torchpref.features.NeuralActiveLearner`."""

    def spec(self) -> LearnerSpec:
        """The learner's recipe: its options as a :class:`~torchpref.spec.LearnerSpec`.

        The options as given (the objective and batch size as resolved, beta 1 when left out);
        :func:`~torchpref.learner.make_learner` of it builds this learner again.

        Raises:
            UnsupportedError: an option given as an object (a selector, objective or sampler
                that is not a registry name), or options no spec can hold.
        """
        o = self.saved_options
        for name in ("selector", "objective", "likelihood", "sampler"):
            if o[name] is not None and not isinstance(o[name], str):
                raise UnsupportedError(
                    "cannot save the learner: give its selector, objective and sampler as registry names"
                )
        try:
            return LearnerSpec(
                method=o["selector"], objective=o["objective"], likelihood=o["likelihood"], beta=o["beta"],
                delta=o["delta"], batch_size=o["batch_size"], prefilter=o["prefilter"],
                samples=o["num_samples"], sampler=o["sampler"], prior=o["prior"],
                allow_repeats=o["allow_repeats"], features="residual" if o["residual"] else "learned",
                feature_net=o["net"], feature_dim=o["feature_dim"], ensemble=o["ensemble"],
                pretrain=bool(o["pretrain"]), feature_net_options=options_text(None, o["net_options"]),
                disagreement=o["disagreement"], bayesian_head=o["bayesian_head"],
                train=TrainConfig(**o["train"]).text(),
                sampler_options=o.get("sampler_options"), selector_options=o.get("selector_options"),
            )  # fmt: skip
        except SpecError as err:
            raise UnsupportedError(
                f"cannot save the learner: its options make no learner spec: {err}"
            ) from None

    def config(self) -> dict[str, Any]:
        """The learner's configuration as JSON: its spec's dict (:meth:`spec`), what a file carries."""
        return self.spec().to_dict()

    def state_dict(self) -> dict[str, Any]:
        """The learner's whole state: CPU tensors by name, plus JSON-able ``options`` and ``state``.

        Tensors: ``member.{e}.{name}`` (each member's parameters and buffers),
        ``rng.{train,sampler}.{e}`` and ``rng.selector`` (generator states, uint8),
        ``roles.{e}.{held,weight} [n]`` (each member's fixed held-out answers and bootstrap weights),
        ``answered.{indices,answers} [n]``, ``asked [K]`` (bool), ``pending.{ids,indices} [p]``,
        ``psi_members [E, K, d]``, ``samples [E, M, d]``, ``reward_std [E]`` and, with residual
        features, ``col_scale [E, d]`` (when drawn),
        ``init.{e}.{name}`` (each member's initial parameters, which refits start from) and
        ``w_true``; so a loaded learner continues exactly where this one stands, without
        retraining.

        Raises:
            UnsupportedError: an option given as an object (a selector, objective or sampler
                that is not a registry name) cannot be saved.
        """
        from ..errors import UnsupportedError

        try:
            json.dumps(self.saved_options)
        except TypeError:
            raise UnsupportedError(
                "cannot save the learner: give its selector, objective and sampler as registry names"
            ) from None
        pending = list(self._pending.items())
        tensors: dict[str, Tensor] = {
            "answered.indices": torch.tensor(self._indices, dtype=torch.long),
            "answered.answers": torch.tensor(self._answers, dtype=torch.long),
            "asked": self._asked,
            "pending.ids": torch.tensor([q for q, _ in pending], dtype=torch.long),
            "pending.indices": torch.tensor([i for _, i in pending], dtype=torch.long),
            "rng.selector": self.selector_stream.get_state(),
        }
        for e, m in enumerate(self.members):
            tensors.update({f"member.{e}.{k}": v for k, v in m.state_dict().items()})
            if self.train_config.holdout == 0:
                tensors.update({f"init.{e}.{k}": v for k, v in self.initial[e].items()})
            tensors[f"rng.train.{e}"] = self.train_streams[e].get_state()
            if self.roles[e] is not None:
                tensors[f"roles.{e}.held"], tensors[f"roles.{e}.weight"] = self.roles[e]
            tensors[f"rng.sampler.{e}"] = self.sampler_streams[e].get_state()
        drawn = self._state_n >= 0 and self.psi_members is not None
        if drawn:
            tensors["psi_members"], tensors["samples"] = self.psi_members, self.samples
            if self.reward_std is not None:
                tensors["reward_std"] = self.reward_std
            if self.residual:
                tensors["col_scale"] = self.col_scale
        if self.w_true is not None:
            tensors["w_true"] = self.w_true
        state = {
            "next_id": self._next_id,
            "state_n": self._state_n if drawn else -1,
            "diagnostics": getattr(self, "diagnostics", {}) if drawn else {},
            "train_stats": self.train_stats,
            "timings": self._timings,
            "last": self._last,
            "pretrain_loss": self.pretrain_loss,
            "pool_size": len(self.pool),
            "pool_digest": self._pool_digest(),
        }
        if self.train_config.holdout == 0:
            state.update(steps=self.steps, steps_n=self.steps_n, cv_stats=self.cv_stats)
        if self.learned_share is not None:
            state["learned_share"] = self.learned_share
        out: dict[str, Any] = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
        out.update(options=dict(self.saved_options), state=state)
        return out

    def _pool_digest(self) -> str:
        from ..pool import content_hash

        return content_hash({"psi": self.pool.psi.float().cpu()})

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Take the state :meth:`state_dict` returned, for a learner built with the same options.

        Raises:
            ValidationError: a state of a learner with other options or another pool size.
        """
        if json.dumps(saved_options(state["options"]), sort_keys=True) != json.dumps(
            {**self.saved_options, "pretrain": state["options"].get("pretrain")}, sort_keys=True
        ):
            raise ValidationError("the saved learner was built with other options; rebuild it with load()")
        meta, dev = state["state"], self.device
        if meta["pool_size"] != len(self.pool):
            raise ValidationError(
                f"the saved learner had a pool of {meta['pool_size']} queries, not {len(self.pool)}"
            )
        if meta["pool_digest"] != self._pool_digest():
            raise ValidationError("the saved learner was built for another pool (its psi differ)")
        for e, m in enumerate(self.members):
            prefix = f"member.{e}."
            m.load_state_dict({k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)})
            self.train_streams[e].set_state(state[f"rng.train.{e}"])
            held = state.get(f"roles.{e}.held")
            self.roles[e] = (
                None if held is None else (held.bool().clone(), state[f"roles.{e}.weight"].clone())
            )
            self.sampler_streams[e].set_state(state[f"rng.sampler.{e}"])
            prefix = f"init.{e}."
            initial = {k[len(prefix) :]: v.clone() for k, v in state.items() if k.startswith(prefix)}
            if initial:
                self.initial[e] = initial
        self.selector_stream.set_state(state["rng.selector"])
        self._indices = [int(i) for i in state["answered.indices"].tolist()]
        self._answers = [int(a) for a in state["answered.answers"].tolist()]
        self._asked = state["asked"].to(dev, torch.bool).clone()
        self._pending = dict(zip(state["pending.ids"].tolist(), state["pending.indices"].tolist()))
        self._next_id = int(meta["next_id"])
        self._state_n = int(meta["state_n"])
        if self._state_n >= 0:
            self.psi_members, self.samples = state["psi_members"].to(dev), state["samples"].to(dev)
            self.diagnostics = dict(meta["diagnostics"])
            self.reward_std = state["reward_std"].to(dev) if "reward_std" in state else None
            if "col_scale" in state:
                self.col_scale = state["col_scale"].to(dev)
        if "steps" in meta:
            self.steps, self.steps_n = list(meta["steps"]), list(meta["steps_n"])
            self.cv_stats = [dict(c) for c in meta["cv_stats"]]
        self.learned_share = meta.get("learned_share")
        self.train_stats, self._timings, self._last = meta["train_stats"], meta["timings"], meta["last"]
        self.pretrain_loss = meta["pretrain_loss"]

    def save(
        self,
        path: str | os.PathLike,
        *,
        user: User | None = None,
        records: Sequence[BatchRecord] = (),
        extra: dict[str, Any] | None = None,
    ) -> None:
        """Write the learner's state to ``path`` atomically, as one safetensors file (no pickle).

        Args:
            path: the file to write (its folder is created).
            user: a simulated user whose state to save with it, so that a resumed run is exact.
            records: the records so far (:meth:`resume` hands them back).
            extra: more JSON for the caller (the CLI keeps its flags here).
        """
        state = self.state_dict()
        tensors = {k: v for k, v in state.items() if isinstance(v, Tensor)}
        meta = {"config": self.config(), "options": state["options"], "state": state["state"]}
        write_learner_file(path, tensors, meta, SAVE_FORMAT, user=user, records=records, extra=extra)

    @staticmethod
    def read(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, Tensor]]:
        """The JSON and tensors of a file :meth:`save` wrote.

        Raises:
            FileNotFoundError: no file there. ValidationError: not a saved learned-features learner.
        """
        return read_learner_file(path, SAVE_FORMAT, "learned-features learner")

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        pool: QueryPool,
        task: Task | None = None,
        **overrides: Any,
    ) -> NeuralSaving:
        """The learner :meth:`save` wrote to ``path``, over ``pool``, continuing where it stood.

        Args:
            path: the saved file.
            pool: the pool it was saved with.
            task: the pool's task (default ``pool.make_task()``).
            **overrides: ``w_true`` is restored; ``holdout``, ``callbacks``, ``device`` and
                ``workers`` may be given again.
        """
        return cls.resume(path, pool, task, **overrides)[0]

    @classmethod
    def resume(
        cls, path: str | os.PathLike, pool: QueryPool, task: Task | None = None, **overrides: Any
    ) -> tuple[NeuralSaving, User | None, list[BatchRecord]]:
        """The learner (as :meth:`load`), the simulated user (None if none was saved) and the records."""
        meta, tensors = cls.read(path)
        try:
            options = dict(saved_options(meta["options"]), pretrain=False)  # the saved parameters replace it
            options["train"] = TrainConfig(**options["train"])
            if "config" in meta:  # the recipe the file carries (files before it: their options alone)
                try:
                    spec = LearnerSpec.from_dict(meta["config"])
                except SpecError as err:
                    what = f"{os.fspath(path)} holds a learner that cannot be built"
                    raise ValidationError(f"{what}: {err}") from None
                own = {k: options[k] for k in FILE_OWN}
                options = {**neural_kwargs(spec), **own, "pretrain": False}
            _check_answered_indices(tensors, len(pool))
            if "w_true" in tensors and "w_true" not in overrides:
                overrides["w_true"] = tensors["w_true"]
            learner = cls(pool, task, **options, **overrides)
            learner.saved_options["pretrain"] = meta["options"]["pretrain"]
            learner.load_state_dict({**tensors, "options": meta["options"], "state": meta["state"]})
        except (KeyError, TypeError, AttributeError, IndexError, RuntimeError) as err:
            what = f"no entry {err}" if isinstance(err, KeyError) else str(err)
            raise ValidationError(f"{os.fspath(path)} is malformed: {what}") from err
        records = [BatchRecord.from_json(r) for r in meta.get("records", [])]
        return learner, saved_user(meta, tensors), records
