"""One experiment run as a library call: settings -> pool, simulated user, learner, records, run JSON.

``torchpref run`` and ``torchpref reproduce`` both run through here. The settings of a run are
one flat mapping named as ``torchpref run``'s flags (``method``, ``queries``, ``pool_size``, ...;
:func:`run_settings` fills in the defaults), and the same mapping, completed with what the run
resolved, is the ``config`` of the run JSON. Command-line wording stays in ``torchpref.cli``:
callers pass hooks (``before_build``) and reword errors themselves.

>>> from torchpref.experiment import run_experiment, run_settings
>>> settings = run_settings(pool_size=200, queries=4, batch_size=2, samples=50, holdout=0)
>>> records, result = run_experiment(settings)
>>> [r.queries for r in records], sorted(result)[:3]
([2, 4], ['batches', 'config', 'pool_seconds'])

The module imports no torch until a function needs it.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ValidationError
from .spec import (
    COMPONENT_OPTIONS,
    LEARNED_OPTIONS,
    NONBATCH,
    LearnerSpec,
    default_batch_size,
    default_feature_dim,
    parse_options,
)

# the task and pool when the settings leave them out
RUN_DEFAULTS = {"task": "lds", "task_dim": 4, "pool_size": 50_000, "pool_seed": 0}
NONBATCH_STARTS = 1000  # the default pool of nonbatch on a simulator: starts for its search

# every setting of a run, in the order of the run JSON's config, with its default (None: resolved
# from the task, the pool or the learner). The learner's defaults are ActiveLearner's (a test
# checks that these agree with its signature and with `torchpref run`'s flags).
SETTINGS: dict[str, Any] = {
    "debug": False, "task": None, "task_dim": None, "method": "successive_elimination",
    "objective": None, "likelihood": None, "beta": None, "beta_prior": None, "weak": False,
    "delta": 1.0, "queries": 100, "batch_size": None, "prefilter": None, "scoring": "exact",
    "pool_size": None, "pool_seed": None, "pool": None, "pairs_from": None, "samples": 1000,
    "sampler": "adaptive_metropolis", "prior": None, "beta_scoring": "median", "sampler_options": None,
    "selector_options": None, "user": "softmax", "user_beta": 1.0,
    "user_agreement": None, "holdout": 1000, "w_true": None, "true_features": None,
    "allow_repeats": False, "synthesis": "auto", "seed": 0, "features": "task", "ensemble": 3,
    "feature_net": "mlp", "feature_dim": None, "pretrain": False, "feature_net_options": None,
    "disagreement": None, "bayesian_head": None, "train": None, "device": "cpu", "threads": None,
    "logdir": None, "out": None, "quiet": False, "save": None, "resume": None, "yes": False,
}  # fmt: skip


# settings recorded only when given (None: their default), so a run that does not set them reads
# as a run made before they existed: learned features' own options, the sampler's and the
# selector's options, and how an inferred beta is scored ("median", its default)
RECORDED_WHEN_GIVEN = {**dict.fromkeys(LEARNED_OPTIONS + COMPONENT_OPTIONS), "beta_scoring": "median"}


def recorded(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The settings as a run records them (the run JSON's ``config``, a saved run's flags).

    The settings of :data:`RECORDED_WHEN_GIVEN` at their default are left out, so a run that does
    not set them reads as a run made before they existed; the sampler's and selector's options
    are recorded as dicts (the spec's), whether given as a mapping or as options text; a
    ``feature_dim`` left out as the one its kind of features takes
    (:func:`~torchpref.spec.default_feature_dim`: 1 for residual features, else 4).
    """
    out = {
        k: v for k, v in settings.items() if not (k in RECORDED_WHEN_GIVEN and v == RECORDED_WHEN_GIVEN[k])
    }
    for name in COMPONENT_OPTIONS:
        if isinstance(out.get(name), str):
            out[name] = parse_options(out[name], name)[1]
    if "feature_dim" in out and out["feature_dim"] is None:
        out["feature_dim"] = default_feature_dim(out.get("features", "task"))
    return out


def run_settings(**given: Any) -> dict[str, Any]:
    """A complete settings mapping: :data:`SETTINGS`' defaults updated with ``given``.

    Raises:
        ValidationError: a name that is not a setting of a run.
    """
    unknown = sorted(set(given) - set(SETTINGS))
    if unknown:
        raise ValidationError(f"unknown run setting '{unknown[0]}'; known: {', '.join(SETTINGS)}")
    return {**SETTINGS, **given}


def batch_size_of(settings: Mapping[str, Any]) -> int:
    """The run's b: its ``batch_size`` or the method's default."""
    b = settings.get("batch_size")
    return b if b is not None else default_batch_size(settings["method"])


def make_task(name: str, task_dim: int | None, *, dim_name: str = "task_dim"):
    """The task ``name``, with ``task_dim`` features where its dimension is an option.

    ``name`` is a registry name or a ``module:factory`` import path (Gymnasium's convention).

    Args:
        name: the task.
        task_dim: its feature dimension (None: the default of a variable-dimension task).
        dim_name: how errors name ``task_dim`` (the command line says ``--task-dim``).

    Raises:
        ValidationError: ``task_dim`` given for a task of fixed dimension.
        UnknownNameError: an unknown task name, or a path that does not import.
    """
    from torchpref import envs

    if envs.is_import_path(name):
        if task_dim is not None:
            raise ValidationError(
                f"{dim_name} applies to registered tasks only; '{name}' sets its own features"
            )
        return envs.load_task(name)
    envs.TASKS.get(name)
    options = {}
    if task_dim is not None:
        if name not in envs.VARIABLE_DIM:
            raise ValidationError(
                f"{dim_name} applies only to tasks of variable dimension ({', '.join(envs.VARIABLE_DIM)}); "
                f"'{name}' has a fixed feature dimension"
            )
        options[envs.VARIABLE_DIM[name]] = task_dim
    elif name in envs.VARIABLE_DIM:
        options[envs.VARIABLE_DIM[name]] = RUN_DEFAULTS["task_dim"]
    return envs.make(name, **options)


def git_rev() -> str | None:
    """The short git revision of the checkout torchpref runs from, if it is one."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def pool_size_of(settings: Mapping[str, Any]) -> int:
    """The pool's K: ``pool_size``, all pairs of ``pairs_from`` trajectories, or the default."""
    if settings.get("pool_size") is not None:
        return settings["pool_size"]
    n = settings.get("pairs_from")
    return n * (n - 1) // 2 if n is not None else RUN_DEFAULTS["pool_size"]


@dataclass
class OpenedPool:
    """A run's pool and where it came from.

    Attributes:
        pool: the :class:`~torchpref.pool.QueryPool`.
        task: its task (None for a pool of features computed elsewhere).
        source: ``"loaded"`` (a saved pool), ``"cached"`` or ``"built"``.
        directory: the pool's folder.
        seconds: wall seconds it took to get it.
    """

    pool: Any
    task: Any
    source: str
    directory: Path
    seconds: float = 0.0

    @property
    def place(self) -> str:
        """Where the pool came from, in words: ``built in DIR``, ``cached in DIR``, ``loaded from DIR``."""
        return f"{self.source} {'from' if self.source == 'loaded' else 'in'} {self.directory}"


def open_pool(
    settings: Mapping[str, Any],
    *,
    task: Any = None,
    device: Any = "cpu",
    progress: bool = False,
    before_build: Callable[[Any, int, int, int | None], None] | None = None,
) -> OpenedPool:
    """The cached pool of the settings' task, size and seed (built and cached if missing).

    Args:
        settings: a run's settings (``task``, ``task_dim``, ``pool_size``, ``pool_seed``,
            ``pairs_from``, ``method``, ``features``).
        task: the task, if the caller made it (default: :func:`make_task` of the settings).
        device: where the pool's tensors go.
        progress: show a progress bar while building.
        before_build: called as ``before_build(task, size, seed, pairs_from)`` before the pool is
            looked up or built (the command line checks memory and announces slow builds there).
    """
    from torchpref.pool import cached_pool

    if task is None:
        task = make_task(settings.get("task") or RUN_DEFAULTS["task"], settings.get("task_dim"))
    pairs_from = settings.get("pairs_from")
    size = settings.get("pool_size") if pairs_from is not None else pool_size_of(settings)
    seed = settings.get("pool_seed")
    seed = seed if seed is not None else RUN_DEFAULTS["pool_seed"]
    if (
        settings.get("method") == NONBATCH
        and not task.differentiable
        and settings.get("pool_size") is None
        and pairs_from is None
    ):
        size = NONBATCH_STARTS  # its pool only seeds each search: a few starts, not 50 000 pairs
    if before_build is not None:
        before_build(task, size, seed, pairs_from)
    start = time.perf_counter()
    # learned features read raw trajectories: a black-box simulator's are stored with the pool,
    # a differentiable task's are re-simulated when needed (docs/pool_trajectories.md)
    store = settings.get("features", "task") != "task" and not task.differentiable
    pool, directory, was_cached = cached_pool(
        task, size, seed, pairs_from=pairs_from, device=device, progress=progress, trajectories=store
    )
    source = "cached" if was_cached else "built"
    return OpenedPool(pool, task, source, Path(directory), time.perf_counter() - start)


def holdout_seed(pool) -> int:
    """The seed of a pool's held-out pairs (independent of the pool's own pairs)."""
    from torchpref.learner import derive_seed

    return derive_seed(pool.manifest["seed"], "holdout") % (2**31)


def make_user(settings: Mapping[str, Any], pool) -> Any:
    """The simulated user of the settings over ``pool`` (its ``w_true`` from the seed if not given).

    Raises:
        ValidationError: ``w_true`` of another length than the pool's features.
    """
    import torch

    from torchpref.learner import derive_seed
    from torchpref.users import SimulatedUser, beta_for_agreement, random_w_true

    psi_true = true_pool_psi(settings, pool)  # None: the user answers with the pool's features
    dim = pool.dim if psi_true is None else psi_true.shape[1]
    owner = "the pool has" if psi_true is None else "the true features have"
    if settings.get("w_true") is not None:
        if len(settings["w_true"]) != dim:
            raise ValidationError(f"w_true has {len(settings['w_true'])} entries but {owner} {dim} features")
        w_true = torch.tensor(settings["w_true"], dtype=torch.float32)
    else:
        w_true = random_w_true(dim, settings["seed"])
    if psi_true is not None:
        from torchpref.users import TrueFeaturesUser

        kind, seed = settings["user"], derive_seed(settings["seed"], "user")
        return TrueFeaturesUser(
            w_true, psi_true, kind=kind, beta=settings["user_beta"], seed=seed,
            delta=settings["delta"] if kind == "weak" else None,
        )  # fmt: skip
    beta = settings["user_beta"]
    if settings.get("user_agreement") is not None:  # the rationality that agrees this often over this pool
        beta = beta_for_agreement(w_true, pool.psi, settings["user_agreement"])
    return SimulatedUser(
        w_true,
        kind=settings["user"],
        beta=beta,
        seed=derive_seed(settings["seed"], "user"),
        delta=settings["delta"] if settings["user"] == "weak" else None,
    )


def true_pool_psi(settings: Mapping[str, Any], pool):
    """``[K, d']`` the pool's queries under the settings' ``true_features`` (None without them)."""
    if not settings.get("true_features"):
        return None
    from torchpref.features.trajectories import TrajectorySource
    from torchpref.users import load_true_features, true_features_of

    fn = load_true_features(settings["true_features"])
    source = TrajectorySource.from_pool(pool, pool.make_task())
    phi = true_features_of(fn, source)
    pairs = source.pairs.cpu()
    return phi[pairs[:, 0]] - phi[pairs[:, 1]]


def task_holdout(
    settings: Mapping[str, Any],
    opened: OpenedPool,
    *,
    progress: bool = False,
    before_build: Callable[[Any, int, int, int | None], None] | None = None,
):
    """The held-out pairs' feature differences (``[H, d]``) of a task-features run, or None.

    They are independent pairs, not in the pool, from their own seed, and cached (simulators are
    slow); ``before_build`` is called as for :func:`open_pool`.
    """
    from torchpref.pool import cached_pool

    if not settings["holdout"] or opened.task is None:
        return None
    task, size, seed = opened.task, settings["holdout"], holdout_seed(opened.pool)
    if before_build is not None:
        before_build(task, size, seed, None)
    return cached_pool(task, size, seed, progress=progress, desc="holdout")[0].psi


def learned_holdout(settings: Mapping[str, Any], pool, task):
    """``holdout`` independent pairs of trajectories for a learned-features run (or None)."""
    from torchpref.features import HeldOut

    if not settings["holdout"] or task is None:
        return None
    true = settings.get("true_features")
    if true:
        from torchpref.users import load_true_features

        true = load_true_features(true)
    return HeldOut.sample(task, settings["holdout"], holdout_seed(pool), true_features=true or None)


def learner_spec(settings: Mapping[str, Any]) -> LearnerSpec:
    """The learner's recipe in a run's settings (:meth:`~torchpref.spec.LearnerSpec.from_settings`).

    Raises:
        SpecError: options that do not fit together (the rule, in keyword words).
    """
    return LearnerSpec.from_settings(settings)


def make_learner(
    settings: Mapping[str, Any],
    opened: OpenedPool,
    user,
    *,
    holdout=None,
    callbacks: Sequence = (),
    device: Any = "cpu",
    workers: int = 1,
):
    """The learner of the settings' spec over the opened pool (learned features: the neural learner).

    Raises:
        SpecError: the settings' learner options do not fit together, or learned features over
            a pool without a task.
    """
    from torchpref.learner import make_learner as learner_of

    spec = learner_spec(settings)
    spec.check_pool(opened.task is not None)
    # with true features of their own, the task-features learner has no w_true in its space
    own = settings.get("true_features") and spec.features == "task"
    return learner_of(
        spec,
        opened.pool,
        task=opened.task,
        seed=settings["seed"],
        w_true=None if own else user.w_true,
        holdout=holdout,
        callbacks=list(callbacks),
        device=device,
        workers=workers,
    )


@dataclass
class Experiment:
    """One run, set up: the settings, the opened pool, the simulated user and the learner.

    :meth:`run` answers the learner's queries with the user up to ``settings["queries"]`` and
    :meth:`result` is the run JSON. ``previous`` holds the records of a saved run it continues.

    Attributes:
        settings: the run's settings (see :func:`run_settings`).
        opened: the pool (:func:`open_pool`).
        user: the simulated user.
        learner: an ``ActiveLearner`` or the learned-features learner.
        workers: scoring threads (recorded as ``threads``).
        previous: the records of the saved run continued (empty for a fresh run).
        started: ``time.perf_counter()`` when :meth:`run` began (None before).
        seconds: wall seconds of :meth:`run` (None before it returns).
    """

    settings: dict[str, Any]
    opened: OpenedPool
    user: Any
    learner: Any
    workers: int = 1
    previous: list = field(default_factory=list)
    started: float | None = None
    seconds: float | None = None

    def run(self) -> list:
        """Run the loop to ``queries`` answers; every record, the saved run's first.

        Ctrl-C (``KeyboardInterrupt``) propagates; the callbacks have seen every finished batch.
        """
        self.started = time.perf_counter()
        records = self.previous + self.learner.run(self.user, self.settings["queries"])
        self.seconds = time.perf_counter() - self.started
        return records

    def config(self) -> dict[str, Any]:
        """The settings completed with what the run resolved (the ``config`` of the run JSON)."""
        import torch

        from torchpref import envs
        from torchpref.pool import versions

        learner, pool, task = self.learner, self.opened.pool, self.opened.task
        config = recorded(self.settings)
        config.update(
            task=None if task is None else task.name,
            task_options=None if task is None else task.options,
            pool_source_description=pool.manifest.get("source"),
            objective=learner.objective_name,
            likelihood=learner.likelihood,
            prior=learner.prior,
            beta=learner.beta,
            beta_prior=list(learner.beta_prior) if getattr(learner, "infers_beta", False) else None,
            batch_size=batch_size_of(self.settings),
            pool_size=len(pool),
            pool_seed=pool.manifest["seed"],
            task_dim=task.feature_dim if task is not None and task.name in envs.VARIABLE_DIM else None,
            pool_dir=str(self.opened.directory.resolve()),
            pool_source=self.opened.source,
            versions=versions(),
            threads=self.workers,
            intra_op_threads=torch.get_num_threads(),
            git=git_rev(),
        )
        return config

    def result(self, records: Sequence) -> dict[str, Any]:
        """The run JSON: ``config``, ``w_true``, ``pool_seconds``, ``run_seconds`` and ``batches``."""
        return {
            "config": self.config(),
            "w_true": self.user.w_true.tolist(),
            "pool_seconds": self.opened.seconds,
            "run_seconds": self.seconds,
            "batches": [r.to_json() for r in records],
        }


def set_up(
    settings: Mapping[str, Any],
    opened: OpenedPool,
    *,
    callbacks: Sequence = (),
    device: Any = "cpu",
    workers: int = 1,
    progress: bool = False,
    saved: tuple[Any, Any, list] | None = None,
    user: Any = None,
    before_build: Callable[[Any, int, int, int | None], None] | None = None,
) -> Experiment:
    """The :class:`Experiment` of the settings over ``opened``: its user, holdout and learner.

    Args:
        settings: a complete settings mapping (:func:`run_settings`).
        opened: the pool (:func:`open_pool`, or a loaded one).
        callbacks: the learner's callbacks.
        device: where the posterior and the scoring compute.
        workers: scoring threads.
        progress: progress bars while the holdout builds.
        saved: ``(learner, user, records)`` of a saved run to continue instead of a fresh
            learner (``user`` None: the settings' user).
        user: the simulated user (default :func:`make_user` of the settings).
        before_build: called before the task-features holdout is looked up or built, as
            ``before_build(task, size, seed, None)``.
    """
    settings = dict(settings)
    user = user if user is not None else make_user(settings, opened.pool)
    if settings.get("user_agreement") is not None:  # the rationality it was given, in the run JSON
        settings["user_beta"] = user.beta
    if saved is not None:
        learner, saved_user, previous = saved
        return Experiment(settings, opened, saved_user or user, learner, workers, list(previous))
    if settings["features"] != "task":
        holdout = learned_holdout(settings, opened.pool, opened.task)
    elif settings.get("true_features"):
        holdout = None  # its accuracy needs the truth in the task's features
    else:
        holdout = task_holdout(settings, opened, progress=progress, before_build=before_build)
    learner = make_learner(
        settings, opened, user, holdout=holdout, callbacks=callbacks, device=device, workers=workers
    )
    return Experiment(settings, opened, user, learner, workers)


def run_experiment(
    settings: Mapping[str, Any], *, callbacks: Sequence = (), progress: bool = False
) -> tuple[list, dict[str, Any]]:
    """Run the settings' experiment in this process: its records and its run JSON.

    The pool is the cached one (built if missing); ``threads`` sets the scoring threads
    (default 1 here) and ``device`` where they run.
    """
    import torch

    settings = run_settings(**settings)
    workers = settings["threads"] if settings["threads"] is not None else 1
    settings["threads"] = workers
    torch.set_num_threads(1)
    opened = open_pool(settings, device=settings["device"], progress=progress)
    experiment = set_up(
        settings, opened, callbacks=callbacks, device=settings["device"], workers=workers, progress=progress
    )
    records = experiment.run()
    return records, experiment.result(records)
