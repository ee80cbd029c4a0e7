"""The runs of a curves experiment: planned, run through :mod:`torchpref.experiment`, swept."""

from __future__ import annotations

import json
import os
import shlex
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .config import METHOD_OPTIONS, NONBATCH, ConfigError, Experiment, method_for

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


def plan_runs(exp: Experiment, seeds: int | None = None) -> list[RunSpec]:
    """Every run of a curves or query-times experiment, seed-major (so early seeds finish first)."""
    seeds = seeds if seeds is not None else exp.seeds
    multi = len(exp.tasks) > 1
    runs = []
    for seed in range(seeds):
        for task in exp.tasks:
            for base in exp.methods:
                m = method_for(task, base)
                if m.seeds is not None and seed >= m.seeds:
                    continue
                b = m.batch_size or (1 if m.method == NONBATCH else exp.batch_size)
                queries = m.queries or exp.queries
                given: list[tuple[str, Any]] = [("task", task.name)]
                for key in ("dim", "pairs_from", "pool_size"):
                    if getattr(task, key) is not None:
                        given.append(("task_dim" if key == "dim" else key, getattr(task, key)))
                given += [("pool_seed", exp.pool_seed), ("method", m.method)]
                given += [(k, getattr(m, k)) for k in METHOD_OPTIONS if getattr(m, k)]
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
    from ..experiment import SETTINGS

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
    from ..experiment import run_experiment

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

    ``backend="process"`` runs them here (``workers=1``) or in worker processes with one torch
    thread each; ``"ray"`` submits them as Ray tasks to a local Ray (``num_cpus=workers``) or
    the cluster at ``address``. The JSON files are written here either way.

    Returns:
        ``{"ran": int, "existing": int, "failed": [(run, message)]}``.
    """
    from tqdm import tqdm

    from ..workers import cluster_address, run_processes, run_ray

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

    if backend not in ("process", "ray"):
        raise ConfigError(f"unknown backend '{backend}'; known: process, ray")
    calls = [(run,) for run in todo]
    if not todo:
        pass
    elif backend == "ray":  # on a cluster every run is submitted at once; its CPUs set the pace
        in_flight = len(todo) if cluster_address(address) else workers
        run_ray(_safe_run, calls, in_flight, lambda _, r: finish(*r), address=address, shutdown=True)
    elif workers > 1 and len(todo) > 1:
        run_processes(_safe_run, calls, workers, lambda _, r: finish(*r))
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
