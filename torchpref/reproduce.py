"""Reproduce the paper's results in one command: configs, paired runs, tables, plots, tests.

An experiment is a TOML file in ``experiments/configs/`` (``lds``, ``tasks``, ``batch_size``,
``query_times``, ``same_work``), read into the dataclasses below and validated with one-line
errors. A curves experiment is a grid of ``torchpref run`` invocations (task x method x seed);
each finished run is written atomically as ``<out>/<name>/[<task>/]<method>/seed_<s>.json`` in
the ``torchpref run --out`` format (``config``, ``w_true``, ``batches``, ...) plus a
``reproduce`` entry holding the exact ``torchpref run`` command line that reruns it alone, and
is skipped when the sweep runs again.

Pairing: under seed s every method runs with ``--seed s`` on the same cached pool (the
config's pool seed), so it sees the same ``w_true`` (drawn from the seed), the same random first
batch (for the same b) and the same stream of user noise (``derive_seed(s, "user")``).

    torchpref reproduce lds --workers 2
    torchpref reproduce tasks --quick --out /tmp/results
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shlex
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ValidationError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]  # the checkout: experiments/ lives beside torchpref/
CONFIG_DIR = ROOT / "experiments" / "configs"
EXPERIMENTS = ("lds", "tasks", "batch-size", "query-times", "same-work", "person-model")
KINDS = ("curves", "query_times", "same_work", "person_model")
SCRIPTED = ("same_work", "person_model")  # kinds run by their own script in experiments/
NONBATCH = "nonbatch"

# Okabe & Ito's colour-blind-safe palette (black first), then line styles once it runs out.
OKABE_ITO = ("#000000", "#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7")
LINESTYLES = ("-", "--", ":", "-.")
AXIS_LABELS = {
    "queries": "queries answered N",
    "seconds": "wall-clock seconds (sampling + selection)",
    "alignment": "alignment m = w_hat . w_true / |w_hat|",
    "holdout": "holdout accuracy (share of held-out pairs)",
}


class ConfigError(ValidationError):
    """A reproduce config that does not fit the schema (one line: file, key, what is wrong)."""


# ---- configs ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class MethodSpec:
    """One line of a plot: a ``torchpref run --method`` with its objective and options.

    Attributes:
        label: the name in tables, legends and the run folder.
        method: a selector name or ``nonbatch``.
        objective: ``volume_removal`` or ``information_gain`` (None: the run's default).
        likelihood: the model's noise model (None: the objective's).
        batch_size: b (None: the experiment's; 1 for nonbatch).
        queries: N for this method (None: the experiment's).
        seeds: at most this many seeds for this method (None: all).
    """

    label: str
    method: str
    objective: str | None = None
    likelihood: str | None = None
    batch_size: int | None = None
    queries: int | None = None
    seeds: int | None = None


@dataclass(frozen=True)
class TaskSpec:
    """A task and its pool.

    Attributes:
        name: a task registry name.
        dim: ``--task-dim`` (tasks of variable dimension only).
        pool_size: K (with ``pairs_from``: a subsample of the pairs, or None for all).
        pairs_from: build the pool from all pairs of this many trajectories.
        holdout: held-out pairs for the holdout accuracy (0: none).
        label: the task's name in tables.
        overrides: method label -> MethodSpec fields for this task (e.g. fewer nonbatch queries).
    """

    name: str
    dim: int | None = None
    pool_size: int | None = None
    pairs_from: int | None = None
    holdout: int = 1000
    label: str | None = None
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass(frozen=True)
class Experiment:
    """One result of the paper: what to run and what to write.

    Attributes:
        name: the experiment (``lds``, ``tasks``, ...), the folder under ``--out``.
        kind: ``curves`` (alignment curves), ``query_times`` (Table 1) or ``same_work``.
        title: what it reproduces, for the reports.
        seeds: seeds 0 .. seeds-1.
        queries, batch_size, samples: N, b and M of every run unless a method says otherwise.
        user, user_beta: the simulated user.
        pool_seed: the pool seed of every run (the pairing holds across methods).
        tasks, methods: the grid.
        checkpoints: the N of the alignment table (and of the Wilcoxon tests).
        wilcoxon: write the pairwise Wilcoxon signed-rank table.
        x: the plots' x axes (``queries``, ``seconds``).
        paper: the paper's figures (``query_times``: task -> method -> seconds per query).
        same_work: the ``experiments/same_work.py`` settings, variants and baseline.
        person_model: the ``experiments/person_model.py`` grid: ``tasks``, ``users``,
            ``learners`` (lists of its names), ``checkpoints`` and ``quick`` (tiny pools).
        settings: more run settings for every run, named as ``torchpref run``'s flags with
            underscores (a TOML table, e.g. ``prior = "ball"``), as ``(name, value)`` pairs.
    """

    name: str
    kind: str = "curves"
    title: str = ""
    seeds: int = 10
    queries: int = 200
    batch_size: int = 10
    samples: int = 1000
    user: str = "softmax"
    user_beta: float = 1.0
    pool_seed: int = 0
    tasks: tuple[TaskSpec, ...] = ()
    methods: tuple[MethodSpec, ...] = ()
    checkpoints: tuple[int, ...] = ()
    wilcoxon: bool = False
    x: tuple[str, ...] = ("queries",)
    paper: dict[str, dict[str, float]] = field(default_factory=dict)
    same_work: dict[str, Any] = field(default_factory=dict)
    person_model: dict[str, Any] = field(default_factory=dict)
    settings: tuple[tuple[str, Any], ...] = ()


_TOP_KEYS = {f.name for f in dataclasses.fields(Experiment)} - {"name"} | {"quick"}
_TASK_KEYS = {f.name for f in dataclasses.fields(TaskSpec)}
_METHOD_KEYS = {f.name for f in dataclasses.fields(MethodSpec)}
_TYPES: dict[str, tuple[type, ...]] = {  # key -> accepted TOML types (bool is not an int here)
    "kind": (str,),
    "title": (str,),
    "seeds": (int,),
    "queries": (int,),
    "batch_size": (int,),
    "samples": (int,),
    "user": (str,),
    "user_beta": (float, int),
    "pool_seed": (int,),
    "tasks": (list,),
    "methods": (list,),
    "checkpoints": (list,),
    "wilcoxon": (bool,),
    "x": (list,),
    "paper": (dict,),
    "same_work": (dict,),
    "person_model": (dict,),
    "settings": (dict,),
    "quick": (dict,),
    "name": (str,),
    "dim": (int,),
    "pool_size": (int,),
    "pairs_from": (int,),
    "holdout": (int,),
    "label": (str,),
    "overrides": (dict,),
    "method": (str,),
    "objective": (str,),
    "likelihood": (str,),
}


def config_path(name: str) -> Path:
    """The TOML file of experiment ``name`` (``batch-size`` -> ``batch_size.toml``)."""
    return CONFIG_DIR / f"{name.replace('-', '_')}.toml"


def _check_type(where: str, key: str, value: Any) -> None:
    types = _TYPES.get(key)
    if types is None:
        return
    ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if not ok:
        want = " or ".join(
            {
                "str": "a string",
                "int": "an integer",
                "float": "a number",
                "bool": "true/false",
                "list": "an array",
                "dict": "a table",
            }[t.__name__]
            for t in types
        )
        raise ConfigError(f"{where}: '{key}' must be {want}, got {value!r}")


def _check_keys(where: str, data: dict, known: set[str]) -> None:
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key '{unknown[0]}'; known: {', '.join(sorted(known))}")
    for key, value in data.items():
        _check_type(where, key, value)


def _known(kind: str) -> list[str]:
    if kind == "task":
        from torchpref.envs import TASKS

        return TASKS.names()
    if kind == "method":
        from torchpref.selectors import SELECTORS

        return [*SELECTORS.names(), NONBATCH]
    if kind == "objective":
        from torchpref.objectives import OBJECTIVES

        return OBJECTIVES.names()
    if kind == "likelihood":
        from torchpref.likelihood import NOISE_MODELS

        return NOISE_MODELS.names()
    from torchpref.users import USERS

    return USERS.names()


def _check_name(where: str, kind: str, value: str | None) -> None:
    if value is None:
        return
    known = _known(kind)
    if value not in known:
        raise ConfigError(f"{where}: unknown {kind} '{value}'; known: {', '.join(sorted(known))}")


def merge_quick(data: dict) -> dict:
    """The config with its ``[quick]`` section applied.

    Top-level keys replace the config's; ``quick.tasks`` and ``quick.methods`` are tables keyed
    by task name / method label whose fields update those entries (``quick.tasks.keep`` and
    ``quick.methods.keep``, arrays, keep only the named ones); ``quick.same_work`` and
    ``quick.person_model`` update theirs key by key.
    """
    quick = dict(data.get("quick") or {})
    out = {k: v for k, v in data.items() if k != "quick"}
    tasks = quick.pop("tasks", None)
    methods = quick.pop("methods", None)
    scripted = {key: quick.pop(key, None) for key in SCRIPTED}
    out.update(quick)
    for key, patch in (("tasks", tasks), ("methods", methods)):
        if patch is None:
            continue
        if not isinstance(patch, dict):
            raise ConfigError(
                f"[quick].{key} must be a table keyed by {'name' if key == 'tasks' else 'label'}"
            )
        patch = dict(patch)
        keep = patch.pop("keep", None)
        entries = []
        for entry in out.get(key, []):
            ident = entry.get("name") if key == "tasks" else entry.get("label", entry.get("method"))
            if keep is not None and ident not in keep:
                continue
            entries.append({**entry, **patch.get(ident, {})})
        out[key] = entries
    for key, patch in scripted.items():
        if patch is not None:
            out[key] = {**out.get(key, {}), **patch}
    return out


def parse_config(data: dict, name: str, *, quick: bool = False, where: str | None = None) -> Experiment:
    """An :class:`Experiment` from a TOML table; every mistake is a one-line :class:`ConfigError`."""
    where = where or f"config '{name}'"
    _check_keys(where, data, _TOP_KEYS)
    if "quick" in data:
        quick_part = {k: v for k, v in data["quick"].items() if k not in ("tasks", "methods")}
        _check_keys(f"{where} [quick]", quick_part, _TOP_KEYS - {"quick"})
        for key in ("tasks", "methods"):
            if not isinstance(data["quick"].get(key, {}), dict):
                raise ConfigError(f"{where} [quick]: '{key}' must be a table keyed by name / label")
    if quick and "quick" not in data:
        raise ConfigError(
            f"{where} has no [quick] section, so --quick would run it at full size; "
            "add one or leave --quick out"
        )
    data = merge_quick(data) if quick else {k: v for k, v in data.items() if k != "quick"}
    kind = data.get("kind", "curves")
    if kind not in KINDS:
        raise ConfigError(f"{where}: unknown kind '{kind}'; known: {', '.join(KINDS)}")
    tasks = []
    for i, t in enumerate(data.get("tasks", [])):
        tw = f"{where} tasks[{i}]"
        if not isinstance(t, dict):
            raise ConfigError(f"{tw}: must be a table")
        _check_keys(tw, t, _TASK_KEYS)
        if "name" not in t:
            raise ConfigError(f"{tw}: missing 'name'")
        _check_name(tw, "task", t["name"])
        for label, o in (t.get("overrides") or {}).items():
            if not isinstance(o, dict):
                raise ConfigError(f"{tw} overrides.{label}: must be a table")
            _check_keys(f"{tw} overrides.{label}", o, _METHOD_KEYS - {"label", "method"})
        tasks.append(TaskSpec(**t))
    methods = []
    for i, m in enumerate(data.get("methods", [])):
        mw = f"{where} methods[{i}]"
        if not isinstance(m, dict):
            raise ConfigError(f"{mw}: must be a table")
        _check_keys(mw, m, _METHOD_KEYS)
        if "method" not in m:
            raise ConfigError(f"{mw}: missing 'method'")
        _check_name(mw, "method", m["method"])
        _check_name(mw, "objective", m.get("objective"))
        _check_name(mw, "likelihood", m.get("likelihood"))
        methods.append(MethodSpec(**{"label": m["method"], **m}))
    labels = [m.label for m in methods]
    if len(set(labels)) != len(labels):
        dup = next(x for x in labels if labels.count(x) > 1)
        raise ConfigError(f"{where}: method label '{dup}' is used twice; give each method its own 'label'")
    for t in tasks:
        for label in t.overrides:
            if label not in labels:
                raise ConfigError(f"{where} task '{t.name}': override for unknown method '{label}'")
    _check_name(where, "user", data.get("user"))
    for key in ("seeds", "queries", "batch_size", "samples"):
        if key in data and data[key] < 1:
            raise ConfigError(f"{where}: '{key}' must be positive, got {data[key]}")
    for x in data.get("x", []):
        if x not in ("queries", "seconds"):
            raise ConfigError(f"{where}: unknown x axis '{x}'; known: queries, seconds")
    if kind not in SCRIPTED and (not tasks or not methods):
        raise ConfigError(f"{where}: a {kind} experiment needs at least one [[tasks]] and one [[methods]]")
    fields = {k: v for k, v in data.items() if k not in ("tasks", "methods")}
    for key in ("checkpoints", "x"):
        if key in fields:
            fields[key] = tuple(fields[key])
    if "settings" in fields:
        fields["settings"] = _run_settings_of(where, fields["settings"])
    exp = Experiment(name=name, tasks=tuple(tasks), methods=tuple(methods), **fields)
    for task in exp.tasks:  # a run refuses N that is not a multiple of b: say so now, not mid-sweep
        for base in exp.methods:
            m = _method_for(task, base)
            b = m.batch_size or (1 if m.method == NONBATCH else exp.batch_size)
            n = m.queries or exp.queries
            if n % b:
                raise ConfigError(
                    f"{where}: method '{m.label}' on task '{task.name}' asks {n} queries in batches of {b}; "
                    "queries must be a multiple of batch_size"
                )
    return exp


def _run_settings_of(where: str, table: dict) -> tuple[tuple[str, Any], ...]:
    """A config's ``settings`` table as ``(name, value)`` pairs, each a known run setting."""
    from .experiment import SETTINGS

    own = {"out", "save", "resume", "quiet", "threads", "logdir", "debug", "yes"}  # the sweep's, not a run's
    for key, value in table.items():
        if key not in SETTINGS or key in own:
            known = ", ".join(k for k in SETTINGS if k not in own)
            raise ConfigError(f"{where} settings: unknown run setting '{key}'; known: {known}")
        if isinstance(value, dict):
            raise ConfigError(f"{where} settings: '{key}' must be a value, not a table")
    return tuple((k, list(v) if isinstance(v, list) else v) for k, v in table.items())


def load_config(name_or_path: str | os.PathLike, *, quick: bool = False) -> Experiment:
    """The experiment ``name`` (from ``experiments/configs/``) or the TOML file at a path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        if str(name_or_path) not in EXPERIMENTS:
            raise ConfigError(f"unknown experiment '{name_or_path}'; known: {', '.join(EXPERIMENTS)}")
        path = config_path(str(name_or_path))
    # a results folder's own config.toml is named after its folder, so its runs land beside it
    stem = path.parent.name if path.stem == "config" and path.parent.name else path.stem
    name = stem.replace("_", "-")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{path}: not a TOML text file (not UTF-8: {err.reason} at byte {err.start})"
        ) from None
    return parse_config(data, name, quick=quick, where=str(path))


# ---- the runs ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """One ``torchpref run``: a (task, method, seed) of an experiment.

    Attributes:
        args: the ``torchpref run`` flags (without ``--out``) that make this run alone.
        path: where its JSON goes, relative to ``--out``.
        settings: the same run as ``(name, value)`` pairs of run settings
            (:func:`torchpref.experiment.run_settings`), which is how it runs here.
    """

    experiment: str
    task: str
    method: str
    seed: int
    args: tuple[str, ...]
    path: str
    settings: tuple[tuple[str, Any], ...] = ()

    @property
    def command(self) -> str:
        """The shell command line that reruns this run alone."""
        return "torchpref run " + shlex.join(self.args)


def _method_for(task: TaskSpec, method: MethodSpec) -> MethodSpec:
    return dataclasses.replace(method, **task.overrides.get(method.label, {}))


def plan_runs(exp: Experiment, seeds: int | None = None) -> list[RunSpec]:
    """Every run of a curves or query-times experiment, seed-major (so early seeds finish first)."""
    seeds = seeds if seeds is not None else exp.seeds
    multi = len(exp.tasks) > 1
    runs = []
    for seed in range(seeds):
        for task in exp.tasks:
            for base in exp.methods:
                m = _method_for(task, base)
                if m.seeds is not None and seed >= m.seeds:
                    continue
                b = m.batch_size or (1 if m.method == NONBATCH else exp.batch_size)
                queries = m.queries or exp.queries
                given: list[tuple[str, Any]] = [("task", task.name)]
                for key in ("dim", "pairs_from", "pool_size"):
                    if getattr(task, key) is not None:
                        given.append(("task_dim" if key == "dim" else key, getattr(task, key)))
                given += [("pool_seed", exp.pool_seed), ("method", m.method)]
                given += [(k, getattr(m, k)) for k in ("objective", "likelihood") if getattr(m, k)]
                given += [("batch_size", b), ("queries", queries), ("samples", exp.samples)]
                given += [("user", exp.user), ("user_beta", float(exp.user_beta))]
                given += [("holdout", task.holdout), ("seed", seed), *exp.settings]
                args = run_flags(given)
                parts = [exp.name, task.label or task.name] if multi else [exp.name]
                path = "/".join([*parts, m.label, f"seed_{seed}.json"])
                runs.append(
                    RunSpec(exp.name, task.label or task.name, m.label, seed, tuple(args), path, tuple(given))
                )
    return runs


def _single_threaded() -> None:
    import torch

    torch.set_num_threads(1)


def run_flags(settings: Iterable[tuple[str, Any]]) -> list[str]:
    """The ``torchpref run`` flags of run settings (``("pool_size", 300)`` -> ``--pool-size 300``).

    ``True`` is the bare flag, ``False`` nothing where that is the default (else the ``--no-``
    flag); a list is comma-separated.
    """
    from .experiment import SETTINGS

    flags = []
    for key, value in settings:
        flag = "--" + key.replace("_", "-")
        if isinstance(value, bool):
            if value or SETTINGS.get(key) is not False:
                flags.append(flag if value else "--no-" + key.replace("_", "-"))
        elif isinstance(value, (list, tuple)):
            flags += [flag, ",".join(str(v) for v in value)]
        else:
            flags += [flag, str(value)]
    return flags


def execute_run(run: RunSpec) -> dict:
    """The run JSON of one run made in this process, with a ``reproduce`` entry.

    It runs through :func:`torchpref.experiment.run_experiment`, as ``torchpref run`` does.

    Raises:
        RuntimeError: the run failed (its error's first line).
    """
    from .experiment import run_experiment

    _single_threaded()
    start = time.perf_counter()
    try:
        _, data = run_experiment({**dict(run.settings), "quiet": True, "threads": 1})
    except Exception as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RuntimeError(f"{run.command} failed: {message}") from None
    data["reproduce"] = {
        "experiment": run.experiment,
        "task": run.task,
        "method": run.method,
        "seed": run.seed,
        "command": run.command,
        "args": list(run.args),
        "wall_seconds": time.perf_counter() - start,
    }
    return data


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` compactly to ``path`` through a temporary file in its folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, separators=(",", ":"))
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would keep the results from others
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def pending_runs(runs: list[RunSpec], out: Path) -> tuple[list[RunSpec], int]:
    """The runs without a finished JSON under ``out``, and how many are finished.

    Raises:
        ConfigError: a JSON there was made by another command line (another config).
    """
    todo, done = [], 0
    for run in runs:
        path = out / run.path
        if path.exists():
            try:
                old = json.loads(path.read_text()).get("reproduce", {}).get("command")
            except (OSError, json.JSONDecodeError):
                old = None  # a damaged file: run again
            if old == run.command:
                done += 1
                continue
            if old is not None:
                raise ConfigError(
                    f"{path} was made by another command ({old}); use another --out or remove it"
                )
        todo.append(run)
    return todo, done


def prebuild_pools(exp: Experiment, workers: int = 1, progress: bool = True) -> None:
    """Build (or load) each task's pool and holdout in the cache before the runs need them."""
    from torchpref.experiment import make_task
    from torchpref.learner import derive_seed
    from torchpref.pool import cached_pool

    for task in exp.tasks:
        t = make_task(task.name, task.dim)
        size = task.pool_size
        if task.pairs_from is None and size is None:
            size = 50_000
        pool, _, _ = cached_pool(
            t, size, exp.pool_seed, pairs_from=task.pairs_from, progress=progress, workers=workers
        )
        if task.holdout:
            hseed = derive_seed(pool.manifest["seed"], "holdout") % (2**31)
            cached_pool(t, task.holdout, hseed, progress=progress, desc="holdout", workers=workers)


def sweep(
    runs: list[RunSpec],
    out: str | os.PathLike,
    *,
    workers: int = 1,
    backend: str = "process",
    address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run every missing run and write its JSON; finished ones are kept (resume).

    ``backend="process"`` runs them here (``workers=1``) or in spawned processes with one torch
    thread each; ``"ray"`` submits them as Ray tasks to a local Ray (``num_cpus=workers``) or
    the cluster at ``address``. The JSON files are written here either way.

    Returns:
        ``{"ran": int, "existing": int, "failed": [(run, message)]}``.
    """
    from tqdm import tqdm

    out = Path(out)
    todo, existing = pending_runs(runs, out)
    failed: list[tuple[RunSpec, str]] = []
    bar = tqdm(total=len(runs), initial=existing, desc="runs", disable=not progress, unit="run")

    def finish(run: RunSpec, result: dict | BaseException) -> None:
        if isinstance(result, BaseException):
            failed.append((run, str(result).splitlines()[0] if str(result) else type(result).__name__))
        else:
            write_json_atomic(out / run.path, result)
        bar.update()

    if not todo:
        pass
    elif backend == "ray":
        _sweep_ray(todo, workers, address, finish)
    elif backend != "process":
        raise ConfigError(f"unknown backend '{backend}'; known: process, ray")
    elif workers > 1 and len(todo) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers, initializer=_single_threaded) as p:
            for run, result in p.imap_unordered(_safe_run, todo):
                finish(run, result)
    else:
        import torch

        threads = torch.get_num_threads()
        try:
            for run in todo:
                finish(*_safe_run(run))
        finally:
            torch.set_num_threads(threads)
    bar.close()
    return {"ran": len(todo) - len(failed), "existing": existing, "failed": failed}


def _safe_run(run: RunSpec) -> tuple[RunSpec, dict | BaseException]:
    try:
        return run, execute_run(run)
    except Exception as err:  # reported after the sweep; the other runs go on
        return run, RuntimeError(str(err))


def _sweep_ray(todo: list[RunSpec], workers: int, address: str | None, finish: Callable) -> None:
    try:
        import ray
    except ImportError:
        from .errors import MissingDependencyError

        raise MissingDependencyError(
            'the ray backend needs Ray; install it with: pip install "torchpref[ray]"'
        ) from None
    started = not ray.is_initialized()
    if started:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(
                num_cpus=max(workers, 1),
                include_dashboard=False,
                _node_ip_address="127.0.0.1",
                log_to_driver=False,
            )
    remote = ray.remote(num_cpus=1)(_safe_run)
    try:
        pending = {remote.remote(run): run for run in todo}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                finish(*ray.get(ref))
    finally:
        if started:
            ray.shutdown()


# ---- reading runs -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Curve:
    """One run's learning curve.

    Attributes:
        label: the line it belongs to (method, objective, options).
        seed: the run's seed.
        queries: ``[batches]`` queries answered after each batch.
        alignment: ``[batches]`` alignment after each batch.
        holdout: ``[batches]`` holdout accuracy (None where not measured).
        seconds: ``[batches]`` cumulative seconds of sampling and selection.
        task: the task's name.
        per_query: seconds per actively chosen query (the user's wait; see :func:`seconds_per_query`).
    """

    label: str
    seed: int
    queries: list[int]
    alignment: list[float | None]
    holdout: list[float | None]
    seconds: list[float]
    task: str = ""
    per_query: float = math.nan


def seconds_per_query(batches: list[dict]) -> float:
    """Seconds the user waits per actively chosen query.

    The posterior after each batch but the last plus the selection of every batch but the random
    first one, over the queries of those batches.
    """
    if len(batches) < 2:
        return math.nan
    waited = sum(b["sample_seconds"] for b in batches[:-1]) + sum(b["select_seconds"] for b in batches[1:])
    asked = batches[-1]["queries"] - batches[0]["queries"]
    return waited / asked if asked else math.nan


def default_label(config: dict) -> str:
    """A run's line label from its config: method and objective."""
    return f"{config.get('method')} ({config.get('objective')})"


def curve_from_run(data: dict, label: str | None = None) -> Curve:
    """The :class:`Curve` of a ``torchpref run --out`` JSON (``label``: default its method)."""
    config, batches = data["config"], data["batches"]
    seconds, total = [], 0.0
    for b in batches:
        total += b["sample_seconds"] + b["select_seconds"]
        seconds.append(total)
    rep = data.get("reproduce") or {}
    return Curve(
        label=label or rep.get("method") or default_label(config),
        seed=int(config.get("seed", 0)),
        queries=[b["queries"] for b in batches],
        alignment=[b["alignment"] for b in batches],
        holdout=[b.get("holdout_accuracy") for b in batches],
        seconds=seconds,
        task=rep.get("task") or config.get("task") or "",
        per_query=seconds_per_query(batches),
    )


def group_labels(runs: list[dict]) -> list[str]:
    """Line labels for runs of any origin: method + objective, with b where it tells them apart."""
    keys = [(r["config"].get("method"), r["config"].get("objective")) for r in runs]
    sizes: dict[tuple, set] = {}
    for k, r in zip(keys, runs):
        sizes.setdefault(k, set()).add(r["config"].get("batch_size"))
    tasks = {r["config"].get("task") for r in runs}
    labels = []
    for k, r in zip(keys, runs):
        # a reproduce run keeps its experiment's name for the method, as in that experiment's figures
        label = (r.get("reproduce") or {}).get("method") or default_label(r["config"])
        if len(sizes[k]) > 1:
            label += f", b = {r['config'].get('batch_size')}"
        if len(tasks) > 1:
            label = f"{r['config'].get('task')}: {label}"
        labels.append(label)
    return labels


def load_curves(out: Path, runs: list[RunSpec]) -> list[Curve]:
    """The curves of the planned ``runs`` finished under ``out``."""
    curves = []
    for run in runs:
        path = out / run.path
        if path.exists():
            curves.append(dataclasses.replace(curve_from_run(json.loads(path.read_text())), task=run.task))
    return curves


# ---- statistics -------------------------------------------------------------------------------


def mean_se(values: Iterable[float | None]) -> tuple[float, float, int]:
    """Mean, standard error of the mean (0 for one value) and count, ignoring None and NaN."""
    v = [float(x) for x in values if x is not None and not math.isnan(x)]
    if not v:
        return math.nan, math.nan, 0
    mean = sum(v) / len(v)
    if len(v) < 2:
        return mean, 0.0, 1
    sd = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1))
    return mean, sd / math.sqrt(len(v)), len(v)


def value_at(curve: Curve, n: int, y: str = "alignment") -> float | None:
    """The curve's ``y`` after ``n`` queries (None if it has no batch ending at ``n``)."""
    if n not in curve.queries:
        return None
    return getattr(curve, y)[curve.queries.index(n)]


def band(curves: list[Curve], x: str = "queries", y: str = "alignment"):
    """Mean line and standard-error band over seeds at each N the curves share.

    Returns:
        ``(xs, means, ses)``: with ``x="seconds"``, ``xs`` is the mean time to reach each N.
    """
    ns = sorted(set.intersection(*(set(c.queries) for c in curves))) if curves else []
    xs, means, ses = [], [], []
    for n in ns:
        vals = [value_at(c, n, y) for c in curves]
        m, se, count = mean_se(vals)
        if count == 0:
            continue
        xs.append(n if x == "queries" else mean_se([c.seconds[c.queries.index(n)] for c in curves])[0])
        means.append(m)
        ses.append(se)
    return xs, means, ses


def wilcoxon_p(diffs: Sequence[float]) -> float:
    """Two-sided Wilcoxon signed-rank p-value of paired differences (scipy).

    1 when every difference is 0, NaN without differences; zero differences are dropped.
    """
    from scipy.stats import wilcoxon

    d = [x for x in diffs if x is not None and not math.isnan(x)]
    if not d:
        return math.nan
    if all(x == 0 for x in d):
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(wilcoxon(d, zero_method="wilcox", alternative="two-sided").pvalue)


def paired_differences(a: list[Curve], b: list[Curve], checkpoints: Sequence[int]) -> list[float]:
    """``a - b`` alignment over the seeds both have and the ``checkpoints`` both reached."""
    by_seed = {c.seed: c for c in b}
    diffs = []
    for ca in a:
        cb = by_seed.get(ca.seed)
        if cb is None:
            continue
        for n in checkpoints:
            va, vb = value_at(ca, n), value_at(cb, n)
            if va is not None and vb is not None:
                diffs.append(va - vb)
    return diffs


def by_label(curves: list[Curve], order: Sequence[str] | None = None) -> dict[str, list[Curve]]:
    """Curves grouped by label, in ``order`` (then first seen)."""
    groups: dict[str, list[Curve]] = {label: [] for label in order or ()}
    for c in curves:
        groups.setdefault(c.label, []).append(c)
    return {k: v for k, v in groups.items() if v}


def ranked_checkpoints(
    groups: dict[str, list[Curve]], checkpoints: Sequence[int]
) -> tuple[list[int], list[str]]:
    """The checkpoints a ranking uses, and the methods it leaves out.

    Checkpoints within the first batch (up to the largest first N of any run) are left out:
    every method's first batch is a random one, so they say little about the methods. A method
    that stops before the first checkpoint after it (the non-batch method's shorter run, say)
    is left out of the ranking rather than cutting it down to the first batch.

    Returns:
        ``(used, left_out)``: the N values, and the labels of the methods not ranked.
    """
    first = max((c.queries[0] for g in groups.values() for c in g if c.queries), default=0)
    later = [n for n in checkpoints if n > first]
    reaches = {label: [n for n in later if all(n in c.queries for c in g)] for label, g in groups.items()}
    used = [n for n in later if all(n in r for r in reaches.values())]
    if used or not later:
        return used or list(checkpoints), []
    ranked = {label for label, r in reaches.items() if r}
    used = [n for n in later if all(n in reaches[label] for label in ranked)]
    return used, [label for label in groups if label not in ranked]


def ordering(groups: dict[str, list[Curve]], checkpoints: Sequence[int]) -> list[tuple[str, float]]:
    """Methods from worst to best by mean alignment over seeds at the ``checkpoints``."""
    scores = {}
    for label, curves in groups.items():
        vals = [value_at(c, n) for c in curves for n in checkpoints]
        scores[label] = mean_se(vals)[0]
    return sorted(scores.items(), key=lambda kv: (math.isnan(kv[1]), kv[1]))


# ---- tables -----------------------------------------------------------------------------------


def _f(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _p(p: float) -> str:
    if math.isnan(p):
        return "n/a"
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def alignment_table(groups: dict[str, list[Curve]], checkpoints: Sequence[int]) -> str:
    """Markdown: alignment mean ± SE at each checkpoint, seeds and seconds per query per method."""
    lines = [
        "| method | seeds | " + " | ".join(f"N = {n}" for n in checkpoints) + " | s/query |",
        "| --- | --- | " + " | ".join("---" for _ in checkpoints) + " | --- |",
    ]
    for label, curves in groups.items():
        cells = []
        for n in checkpoints:
            m, se, count = mean_se(value_at(c, n) for c in curves)
            cells.append(f"{_f(m)} ± {_f(se)}" if count else "-")
        spq = mean_se(c.per_query for c in curves)[0]
        lines.append(f"| {label} | {len(curves)} | " + " | ".join(cells) + f" | {_f(spq, 3)} |")
    return "\n".join(lines)


def wilcoxon_table(groups: dict[str, list[Curve]], checkpoints: Sequence[int]) -> str:
    """Markdown: two-sided Wilcoxon p-values between every pair of methods (paired seeds x N).

    The cell of row A, column B also says which is ahead: ``+`` when A's mean paired difference
    is above 0.
    """
    labels = list(groups)
    lines = ["| | " + " | ".join(labels) + " |", "| --- | " + " | ".join("---" for _ in labels) + " |"]
    for a in labels:
        cells = []
        for b in labels:
            if a == b:
                cells.append("-")
                continue
            d = paired_differences(groups[a], groups[b], checkpoints)
            sign = "" if not d else ("+" if sum(d) > 0 else "−")
            cells.append(f"{_p(wilcoxon_p(d))} {sign}".strip())
        lines.append(f"| **{a}** | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def query_times_table(curves: list[Curve], exp: Experiment, labels: Sequence[str]) -> str:
    """Markdown: seconds per query for each task and method, ours beside the paper's."""
    head = " | ".join(f"{m} (ours / paper)" for m in labels)
    lines = [f"| task | {head} |", "| --- | " + " | ".join("---" for _ in labels) + " |"]
    for task in exp.tasks:
        name = task.label or task.name
        cells = []
        for m in labels:
            ours = mean_se(c.per_query for c in curves if c.task == name and c.label == m)
            paper = exp.paper.get(name, {}).get(m)
            cells.append(f"{_f(ours[0], 3)} / {_f(paper, 1) if paper is not None else '-'}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---- plots ------------------------------------------------------------------------------------


# one colour per method, whatever else is plotted beside it (reproduce's figures and plot's)
METHOD_COLOURS = {
    "random": OKABE_ITO[0],
    "greedy": OKABE_ITO[1],
    "medoids": OKABE_ITO[2],
    "boundary_medoids": OKABE_ITO[3],
    "successive_elimination": OKABE_ITO[5],
    "dpp": OKABE_ITO[6],
    "nonbatch": OKABE_ITO[7],
}


def method_style(label: str, index: int = 0) -> tuple[str, str]:
    """``(colour, line style)`` of a line: the colour of the method its label starts with.

    The same method gets the same colour in every figure, whichever others share it; lines
    scored by information gain are dashed, so a method's two objectives stay apart. Labels
    of no known method take the palette in order (``index``).

    >>> method_style("greedy") == method_style("greedy (volume_removal)")
    True
    >>> method_style("dpp_ig")[1], method_style("dpp (information_gain)")[1], method_style("dpp")[1]
    ('--', '--', '-')
    """
    text = label.split(": ")[-1].strip()
    known = [m for m in METHOD_COLOURS if text.startswith(m)]
    colour = METHOD_COLOURS[max(known, key=len)] if known else OKABE_ITO[index % len(OKABE_ITO)]
    gain = "information_gain" in text or re.search(r"_ig\b", text) is not None
    return colour, "--" if gain else "-"


def plot_curves(
    curves: list[Curve],
    path: str | os.PathLike,
    *,
    x: str = "queries",
    y: str = "alignment",
    title: str | None = None,
    order: Sequence[str] | None = None,
) -> list[Path]:
    """One line per label with its standard-error band over seeds; writes PNG and SVG.

    Args:
        curves: the runs (any labels, any seeds).
        path: the PNG's path; the SVG gets the same stem.
        x: ``queries`` (queries answered) or ``seconds`` (cumulative sampling and selection time).
        y: ``alignment`` or ``holdout``.
        title: the plot's title (None: none).
        order: the labels' order in the legend (None: as first seen).

    Returns:
        The two files written.
    """
    try:
        import matplotlib
    except ImportError:
        from .errors import MissingDependencyError

        raise MissingDependencyError(
            'plots need matplotlib; install it with: pip install "torchpref[viz]"'
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if x not in ("queries", "seconds"):
        raise ValidationError(f"unknown x axis '{x}'; known: queries, seconds")
    if y not in ("alignment", "holdout"):
        raise ValidationError(f"unknown y axis '{y}'; known: alignment, holdout")
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    groups = by_label(curves, order)
    fig, ax = plt.subplots(figsize=(8.4, 4.4))
    for i, (label, group) in enumerate(groups.items()):
        xs, means, ses = band(group, x, y)
        if x == "seconds":  # a log axis: times of 0 (nothing sampled yet) have no place on it
            keep = [j for j, v in enumerate(xs) if v > 0]
            xs, means, ses = [xs[j] for j in keep], [means[j] for j in keep], [ses[j] for j in keep]
        if not xs:
            continue
        colour, style = method_style(label, i)
        lo = [m - s for m, s in zip(means, ses)]
        hi = [m + s for m, s in zip(means, ses)]
        seeds = f"{len(group)} seed{'' if len(group) == 1 else 's'}"
        ax.plot(xs, means, color=colour, linestyle=style, label=f"{label} ({seeds})", lw=1.6)
        ax.fill_between(xs, lo, hi, color=colour, alpha=0.18, linewidth=0)
    if x == "seconds":
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    else:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # N is a count: no 2.5 or 7.5
    ax.set_xlabel(AXIS_LABELS[x])
    ax.set_ylabel(AXIS_LABELS[y])
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    # beside the axes, never over the data; the bands say what they are
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
              title="mean, band: ±1 standard error over seeds", title_fontsize=7)  # fmt: skip
    fig.tight_layout()
    png = Path(path).with_suffix(".png")
    png.parent.mkdir(parents=True, exist_ok=True)
    svg = png.with_suffix(".svg")
    fig.savefig(png, dpi=130, bbox_inches="tight")
    fig.savefig(svg, bbox_inches="tight")
    plt.close(fig)
    return [png, svg]


# ---- reports ----------------------------------------------------------------------------------


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def plot_title(task: TaskSpec, x: str) -> str:
    """A figure's title from what ran: the task, the axis and the pool's size.

    >>> plot_title(TaskSpec(name="lds", pool_size=300), "seconds")
    'lds: alignment against seconds of sampling and selection (K = 300)'
    """
    against = "N" if x == "queries" else "seconds of sampling and selection"
    if task.pairs_from is not None:
        pool = f"all pairs of {task.pairs_from} trajectories"
        pool += f", K = {task.pool_size:,}".replace(",", " ") if task.pool_size is not None else ""
    elif task.pool_size is not None:
        pool = f"K = {task.pool_size:,}".replace(",", " ")
    else:
        pool = ""
    return f"{task.label or task.name}: alignment against {against}" + (f" ({pool})" if pool else "")


def report(exp: Experiment, runs: list[RunSpec], out: str | os.PathLike, command: str) -> Path:
    """Tables (``README.md``) and plots of a curves or query-times experiment under ``out/name``."""
    out = Path(out)
    folder = out / exp.name
    folder.mkdir(parents=True, exist_ok=True)
    curves = load_curves(out, runs)
    order = [m.label for m in exp.methods]
    checkpoints = list(exp.checkpoints) or sorted({n for c in curves for n in c.queries})
    lines = [f"# {exp.title or exp.name}", "", "Made with:", "", "```", command, "```", ""]
    layout = "<task>/<method>" if len(exp.tasks) > 1 else "<method>"
    lines += [
        f"Each run is `{layout}/seed_<s>.json` (the `torchpref run --out` format; its",
        "`reproduce.command` reruns it alone). Under one seed every method sees the same pool,",
        "`w_true`, first batch and user noise. Alignment is mean ± standard error over seeds;",
        "s/query is the sampling and selection time per actively chosen query; `-`: no batch of",
        "that method ends at that N (b does not divide it, or the method stops earlier).",
        "",
    ]
    for task in exp.tasks:
        name = task.label or task.name
        tcurves = [c for c in curves if c.task == name]
        if not tcurves:
            continue
        groups = by_label(tcurves, order)
        prefix = f"{name}_" if len(exp.tasks) > 1 else ""
        lines += [f"## {name}", ""] if len(exp.tasks) > 1 else []
        lines += [alignment_table(groups, checkpoints), ""]
        for x in exp.x:
            stem = folder / f"{prefix}alignment_vs_{x}"
            plot_curves(tcurves, stem.with_suffix(".png"), x=x, title=plot_title(task, x), order=order)
            lines += [f"![{name}: alignment against {x}]({stem.name}.png)", ""]
        if exp.wilcoxon:
            used, left_out = ranked_checkpoints(groups, checkpoints)
            worst_to_best = ordering({k: v for k, v in groups.items() if k not in left_out}, used)
            table = wilcoxon_table(groups, checkpoints)
            _write_text(folder / f"{prefix}wilcoxon.md", table + "\n")
            lines += [
                "Methods from worst to best (mean alignment over seeds and N = "
                f"{', '.join(map(str, used))}, after the first batch): "
                + " < ".join(f"{label} ({score:.4f})" for label, score in worst_to_best)
                + "."
                + (
                    f" Not ranked (their runs stop before N = {used[0]}): {', '.join(left_out)}."
                    if left_out and used
                    else ""
                ),
                "",
                "Two-sided Wilcoxon signed-rank p-values over the paired (seed, N) differences of",
                "row minus column (+: the row is ahead on average):",
                "",
                table,
                "",
            ]
    if exp.kind == "query_times":
        table = query_times_table(curves, exp, order)
        _write_text(folder / "query_times.md", table + "\n")
        lines += [
            "## Seconds per query (Table 1)",
            "",
            "Ours: the mean over seeds of the sampling and selection time per actively chosen query",
            "(on this machine, one thread per run); paper: Table 1 of Biyik & Sadigh (2018), whose",
            "text does not say whether a batch method's figure is per query or per batch of b = "
            f"{exp.batch_size}",
            f"(ours per batch: {exp.batch_size} times ours per query).",
            "",
            table,
            "",
        ]
    md = folder / "README.md"
    _write_text(md, "\n".join(lines))
    return md


def experiment_module(name: str):
    """``experiments/<name>.py`` as the module ``name`` (its functions run the experiment).

    It is imported by name with ``experiments/`` on ``sys.path`` (appended, so it shadows
    nothing), so that the worker processes of its sweep, which start with this process's
    ``sys.path``, can import the functions they are sent.
    """
    import importlib

    folder = ROOT / "experiments"
    path = folder / f"{name}.py"
    if not path.exists():
        what = name.replace("_", "-")
        raise ConfigError(f"the {what} experiment needs {path}, which this installation lacks")
    if str(folder) not in sys.path:
        sys.path.append(str(folder))
    module = importlib.import_module(name)
    if Path(module.__file__).resolve() != path.resolve():
        raise ConfigError(f"another module named {name} ({module.__file__}) hides {path}")
    return module


def run_person_model(
    exp: Experiment, out: str | os.PathLike, *, seeds: int | None, workers: int, report_only: bool
) -> dict[str, Any]:
    """``experiments/person_model.py``'s grid and report with the config's tasks, users and learners."""
    pm = experiment_module("person_model")
    cfg = dict(exp.person_model)
    unknown = sorted(set(cfg) - {"tasks", "users", "learners", "checkpoints", "quick"})
    if unknown:
        raise ConfigError(
            f"person_model: unknown setting '{unknown[0]}'; known: checkpoints, learners, quick, tasks, users"
        )
    folder = Path(out) / exp.name
    args = ["--out", str(folder), "--seeds", str(seeds if seeds is not None else exp.seeds)]
    args += ["--workers", str(workers)]
    for key, known in (("tasks", pm.TASKS), ("users", pm.USERS), ("learners", pm.LEARNERS)):
        values = cfg.get(key, list(known))
        bad = [v for v in values if v not in known]
        if bad:
            raise ConfigError(f"person_model: unknown {key[:-1]} '{bad[0]}'; known: {', '.join(known)}")
        args += [f"--{key}", ",".join(values)]
    if "checkpoints" in cfg:
        args += ["--checkpoints", ",".join(map(str, cfg["checkpoints"]))]
    args += ["--quick"] * bool(cfg.get("quick")) + ["--report"] * report_only

    def finished() -> int:
        return len(list((folder / "runs").glob("*/*/*/seed_*.json")))

    before = finished()
    pm.main(args)
    return {"ran": finished() - before, "existing": before, "failed": [], "report": folder / "table.md"}


def run_same_work(
    exp: Experiment, out: str | os.PathLike, *, seeds: int | None, workers: int, progress: bool, command: str
) -> dict[str, Any]:
    """``experiments/same_work.py``'s sweep and report with the config's settings and variants."""
    sw = experiment_module("same_work")
    cfg = dict(exp.same_work)
    names = cfg.get("settings", list(sw.SETTINGS))
    patch = cfg.get("setting_overrides", {})
    unknown = [s for s in names if s not in sw.SETTINGS]
    if unknown:
        raise ConfigError(f"same_work: unknown setting '{unknown[0]}'; known: {', '.join(sw.SETTINGS)}")
    settings = {s: {**sw.SETTINGS[s], **patch} for s in names}
    variants = cfg.get("variants", list(sw.VARIANTS))
    bad = [v for v in variants if v not in sw.VARIANTS]
    if bad:
        raise ConfigError(f"same_work: unknown variant '{bad[0]}'; known: {', '.join(sw.VARIANTS)}")
    folder = Path(out) / exp.name
    runs_dir = folder / "runs"
    result = sw.sweep(
        settings,
        {v: sw.VARIANTS[v] for v in variants},
        list(range(seeds if seeds is not None else exp.seeds)),
        runs_dir,
        workers=workers,
        progress=progress,
        command=command,
    )
    baseline = cfg.get("baseline", "se")
    sw.write_report(runs_dir, folder, baseline=baseline, command=command, skipped=result["skipped_variants"])
    # the same curves as SVG + PNG through the shared plotting function
    for sname, per in sw.load_runs(runs_dir).items():
        curves = [
            Curve(
                v,
                int(seed),
                r["queries"],
                r["alignment"],
                [None] * len(r["queries"]),
                [0.0] * len(r["queries"]),
            )
            for v, by_seed in per.items()
            for seed, r in by_seed.items()
        ]
        plot_curves(
            curves, folder / f"alignment_vs_queries_{sname}.png", title=f"same work: {sname}", order=variants
        )
    return result


def reproduce(
    name: str,
    *,
    quick: bool = False,
    seeds: int | None = None,
    out: str | os.PathLike = "results",
    workers: int = 1,
    backend: str = "process",
    address: str | None = None,
    progress: bool = True,
    command: str | None = None,
    report_only: bool = False,
) -> dict[str, Any]:
    """Run experiment ``name`` (missing runs only), then write its tables and plots.

    ``report_only`` runs nothing: the report covers the runs already finished.

    Returns:
        ``{"ran", "existing", "failed", "report"}``.
    """
    exp = load_config(name, quick=quick)
    command = command or f"torchpref reproduce {name}" + (" --quick" if quick else "")
    if exp.kind == "person_model":
        return run_person_model(exp, out, seeds=seeds, workers=workers, report_only=report_only)
    if exp.kind == "same_work":
        if report_only:
            sw = experiment_module("same_work")
            folder = Path(out) / exp.name
            baseline = exp.same_work.get("baseline", "se")
            md = sw.write_report(folder / "runs", folder, baseline=baseline, command=command)
            return {"ran": 0, "existing": 0, "failed": [], "report": md}
        if backend != "process":
            print("note: same-work runs through experiments/same_work.py's process pool", file=sys.stderr)
        result = run_same_work(exp, out, seeds=seeds, workers=workers, progress=progress, command=command)
        result["report"] = Path(out) / exp.name / "same_work.md"
        return result
    runs = plan_runs(exp, seeds)
    todo, existing = pending_runs(runs, Path(out))
    if report_only:
        return {"ran": 0, "existing": existing, "failed": [], "report": report(exp, runs, out, command)}
    if todo and not address:
        prebuild_pools(exp, workers=workers, progress=progress)
    result = sweep(runs, out, workers=workers, backend=backend, address=address, progress=progress)
    result["report"] = report(exp, runs, out, command)
    return result
