"""Experiment configs: the TOML files of ``torchpref reproduce``, read and checked in one place."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ValidationError
from ..spec import NONBATCH

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

CONFIG_DIR = Path(__file__).resolve().parent / "configs"  # the experiments' TOML files, installed too
EXPERIMENTS = ("lds", "tasks", "batch-size", "query-times", "same-work", "person-model")
KINDS = ("curves", "query_times", "same_work", "person_model")
SCRIPTED = ("same_work", "person_model")  # kinds with their own harness (not a grid of runs)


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
        synthesis: how the non-batch method searches for its query (``torchpref run
            --synthesis``; None: the run's default, ``auto``).
    """

    label: str
    method: str
    objective: str | None = None
    likelihood: str | None = None
    batch_size: int | None = None
    queries: int | None = None
    seeds: int | None = None
    synthesis: str | None = None


# MethodSpec fields that are run settings of the method's runs, given when set
METHOD_OPTIONS = ("objective", "likelihood", "synthesis")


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
    "synthesis": (str,),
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
    for task in exp.tasks:  # what a run would refuse, said now, not mid-sweep
        for base in exp.methods:
            m = method_for(task, base)
            b = m.batch_size or (1 if m.method == NONBATCH else exp.batch_size)
            _check_learner(f"{where}: method '{m.label}' on task '{task.name}'", exp, m, b)
            n = m.queries or exp.queries
            if n % b:
                raise ConfigError(
                    f"{where}: method '{m.label}' on task '{task.name}' asks {n} queries in batches of {b}; "
                    "queries must be a multiple of batch_size"
                )
    return exp


def _check_learner(where: str, exp: Experiment, method: MethodSpec, batch_size: int) -> None:
    """The learner a method's runs make, checked by its spec (:class:`~torchpref.spec.LearnerSpec`)."""
    from ..spec import LearnerSpec, SpecError

    settings = {
        **dict(exp.settings),
        "method": method.method,
        "batch_size": batch_size,
        "samples": exp.samples,
    }
    settings.update({k: getattr(method, k) for k in METHOD_OPTIONS if getattr(method, k)})
    try:
        LearnerSpec.from_settings(settings)
    except SpecError as err:  # in the config's words: its keys as written in TOML
        raise ConfigError(f"{where}: {err.worded(_toml_words, lambda key: repr(key))}") from None


def _toml_words(name: str, value: Any) -> str:
    """An option as a config writes it: ``objective = "volume_removal"`` (the key alone for None)."""
    if value is None:
        return f"'{name}'"
    return f"{name} = {json.dumps(value)}"


def _run_settings_of(where: str, table: dict) -> tuple[tuple[str, Any], ...]:
    """A config's ``settings`` table as ``(name, value)`` pairs, each a known run setting."""
    from ..experiment import SETTINGS

    own = {"out", "save", "resume", "quiet", "threads", "logdir", "debug", "yes"}  # the sweep's, not a run's
    for key, value in table.items():
        if key not in SETTINGS or key in own:
            known = ", ".join(k for k in SETTINGS if k not in own)
            raise ConfigError(f"{where} settings: unknown run setting '{key}'; known: {known}")
        if isinstance(value, dict):
            raise ConfigError(f"{where} settings: '{key}' must be a value, not a table")
    return tuple((k, list(v) if isinstance(v, list) else v) for k, v in table.items())


def method_for(task: TaskSpec, method: MethodSpec) -> MethodSpec:
    """``method`` with the overrides ``task`` gives it (e.g. fewer non-batch queries)."""
    return dataclasses.replace(method, **task.overrides.get(method.label, {}))


def load_config(name_or_path: str | os.PathLike, *, quick: bool = False) -> Experiment:
    """The experiment ``name`` (from ``torchpref/reproduce/configs/``) or the TOML file at a path."""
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
