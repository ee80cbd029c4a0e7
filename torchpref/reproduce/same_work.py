"""The same-work experiment: a paired comparison of learner variants on the same work.

Two LDS settings, b = 10, M = 1000, a noisy softmax user with beta 1:

* S2: d = 4, K = 50 000 independent pairs (pool seed 0), N = 50, 100, 150, 200;
* S3: d = 6, K = 20 000 (pool seed 0), N = 20, 50, 80, 100.

Under seed s every variant sees the same pool, the same ``w_true`` (drawn from
``numpy.random.default_rng(1000 + s)``, normalised), the same random first batch (the learner's
seed is s) and the same stream of user noise (the user's seed is derived from s alone), so the
variants' differences under a seed are paired and tested with the Wilcoxon signed-rank test.

Each run writes ``<out>/<setting>/<variant>/seed_<s>.json`` atomically; a stopped sweep picks up
where it stopped (existing files are kept). :mod:`torchpref.reproduce.same_work_report` writes
the report; ``torchpref reproduce same-work`` and ``python experiments/same_work.py`` run both.

A variant is a learner's recipe: the fields of a :class:`~torchpref.spec.LearnerSpec` beside the
setting's ``batch_size`` and ``samples`` (:func:`variant_spec`), built by
:func:`torchpref.learner.make_learner`. A run's JSON records it as it always has
(:func:`run_config`: the learner's keyword arguments, a DPP of its own bandwidth as
``"Selector('dpp', bandwidth=1.0)"``), so a resumed sweep keeps the runs made before.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

# ---- the work --------------------------------------------------------------------------------

COMMON = {
    "env": "lds",
    "batch_size": 10,
    "samples": 1000,
    "user": "softmax",
    "user_beta": 1.0,
    "pool_seed": 0,
}

SETTINGS: dict[str, dict[str, Any]] = {
    "S2": {**COMMON, "dim": 4, "pool_size": 50_000, "checkpoints": [50, 100, 150, 200]},
    "S3": {**COMMON, "dim": 6, "pool_size": 20_000, "checkpoints": [20, 50, 80, 100]},
}


def quick_settings() -> dict[str, dict[str, Any]]:
    """The settings with tiny pools and M, for a smoke run (same checkpoints)."""
    return {name: {**cfg, "pool_size": 1_000, "samples": 100} for name, cfg in SETTINGS.items()}


IG = {"objective": "information_gain", "likelihood": "softmax"}
# The paper's configuration, named explicitly: the learner's own defaults are information gain
# under softmax, so a variant that left them out would silently be IG.
PAPER = {"objective": "volume_removal", "likelihood": "paper"}
SPHERE = {"prior": "sphere"}
REPEATS = {"allow_repeats": True}

# name -> the variant's LearnerSpec fields (beside the setting's batch_size and samples).
# The DPP's default bandwidth is the median nearest-neighbour distance within its top-200
# shortlist (about 0.3 for S2 and 0.9 for S3 late in a run, where the shortlist's median pairwise
# distance is about 3.4 in both): bandwidth 1 is a fixed, moderately wider kernel, bandwidth 3
# about the shortlist's typical pairwise distance (strong diversity).
VARIANTS: dict[str, dict[str, Any]] = {
    "random": {"method": "random", **PAPER},
    "random_softmax": {"method": "random", "likelihood": "softmax"},
    "random_softmax_sphere": {"method": "random", "likelihood": "softmax", **SPHERE},
    "se": {**PAPER},
    "se_repeats": {**PAPER, **REPEATS},
    "se_sphere": {**PAPER, **SPHERE},
    "se_sphere_repeats": {**PAPER, **SPHERE, **REPEATS},
    "se_softmax_ig": {**IG},
    "se_softmax_ig_sphere": {**IG, **SPHERE},
    "se_softmax_ig_repeats": {**IG, **REPEATS},
    "dpp": {"method": "dpp", **PAPER},
    "dpp_repeats": {"method": "dpp", **PAPER, **REPEATS},
    "dpp_ig": {"method": "dpp", **IG},
    "dpp_ig_repeats": {"method": "dpp", **IG, **REPEATS},
    "dpp_ig_sphere": {"method": "dpp", **IG, **SPHERE},
    "dpp_ig_sphere_repeats": {"method": "dpp", **IG, **SPHERE, **REPEATS},
    "dpp_bw1": {"method": "dpp", "selector_options": {"bandwidth": 1.0}, **PAPER},
    "dpp_bw3": {"method": "dpp", "selector_options": {"bandwidth": 3.0}, **PAPER},
}

# Measured earlier with the peers' code: 10 seeds, the same pools and w_true, not paired with ours.


def variant_spec(setting: dict[str, Any], fields: dict[str, Any]):
    """The :class:`~torchpref.spec.LearnerSpec` of a variant's ``fields`` under ``setting``.

    Raises:
        SpecError: fields that are no learner option, or that break a rule.
    """
    from torchpref.spec import LearnerSpec

    return LearnerSpec.from_dict(
        {"batch_size": setting["batch_size"], "samples": setting["samples"], **fields}
    )


def w_true_for(seed: int, dim: int) -> np.ndarray:
    """``w_true`` of seed s: a normal draw from ``default_rng(1000 + s)``, normalised."""
    w = np.random.default_rng(1000 + seed).normal(size=dim)
    return w / np.linalg.norm(w)


def user_seed(seed: int) -> int:
    """The user's noise seed under seed s (the same for every variant)."""
    from torchpref.learner import derive_seed

    return derive_seed(seed, "user")


def jsonable(value: Any) -> Any:
    """A JSON-able description of a setting's or a variant's value."""
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return repr(value)


def recorded_learner(fields: dict[str, Any]) -> dict[str, Any]:
    """A variant's fields as its runs record them: the ``ActiveLearner`` keyword arguments.

    ``method`` is ``selector``, and with ``selector_options`` the selector with its options as
    ``"Selector('dpp', bandwidth=1.0)"``, the form of the runs made before the spec.
    """
    out = {}
    for key, value in fields.items():
        if key == "method":
            options = fields.get("selector_options") or {}
            written = "".join(f", {k}={v!r}" for k, v in options.items())
            out["selector"] = f"Selector({value!r}{written})" if options else value
        elif key != "selector_options":
            out[key] = jsonable(value)
    return out


def run_config(setting: dict[str, Any], fields: dict[str, Any]) -> dict[str, Any]:
    """What a run's result depends on (kept in its JSON, compared when a sweep resumes)."""
    return {"setting": jsonable(setting), "learner": recorded_learner(fields)}


def result_path(out: str | os.PathLike, setting: str, variant: str, seed: int) -> Path:
    """Where the run (setting, variant, seed) keeps its JSON."""
    return Path(out) / setting / variant / f"seed_{seed}.json"


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


_POOLS: dict[tuple, Any] = {}  # per-process cache of loaded pools


def load_pool(setting: dict[str, Any], progress: bool = False):
    """The setting's pool, from torchpref's pool cache (built there the first time)."""
    from torchpref import envs
    from torchpref.pool import cached_pool

    key = (setting["env"], setting["dim"], setting["pool_size"], setting["pool_seed"])
    if key not in _POOLS:
        task = envs.make(setting["env"], dim=setting["dim"])
        _POOLS[key] = cached_pool(task, setting["pool_size"], setting["pool_seed"], progress=progress)[0]
    return _POOLS[key]


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    """Run one (setting, variant, seed) and write its JSON; returns the result."""
    import torch

    from torchpref import SimulatedUser
    from torchpref.learner import make_learner

    setting, seed = job["setting"], job["seed"]
    pool = load_pool(setting)
    w_true = torch.tensor(w_true_for(seed, setting["dim"]), dtype=torch.float32)
    user = SimulatedUser(w_true, kind=setting["user"], beta=setting["user_beta"], seed=user_seed(seed))
    spec = variant_spec(setting, job["fields"])
    learner = make_learner(spec, pool, seed=seed, w_true=w_true, workers=1)
    start = time.perf_counter()
    records = learner.run(user, max(setting["checkpoints"]))
    seconds = time.perf_counter() - start
    queries = [r.queries for r in records]
    indices = [i for r in records for i in r.indices]
    seen: set[int] = set()
    repeats = 0
    for i in indices:
        repeats += i in seen
        seen.add(i)
    last = records[-1].diagnostics
    result = {
        "setting": job["setting_name"],
        "variant": job["variant"],
        "seed": seed,
        "config": run_config(setting, job["fields"]),
        "checkpoints": {str(n): records[queries.index(n)].alignment for n in setting["checkpoints"]},
        "queries": queries,
        "alignment": [r.alignment for r in records],
        "ess": last.get("ess", math.nan),
        "r_hat": last.get("r_hat", math.nan),
        "diagnostics": last,
        "asked": len(indices),
        "repeats": repeats,
        "indices": indices,
        "seconds": seconds,
        "sample_seconds": sum(r.sample_seconds for r in records),
        "select_seconds": sum(r.select_seconds for r in records),
        "command": job.get("command"),
    }
    write_json_atomic(Path(job["path"]), result)
    return result


def _safe_run(job: dict[str, Any]) -> tuple[dict[str, Any], str | None]:
    try:
        run_one(job)
        return job, None
    except Exception:
        return job, traceback.format_exc()


def plan(
    settings: dict[str, dict],
    variants: dict[str, dict],
    seeds: list[int],
    out: str | os.PathLike,
    command: str | None = None,
) -> tuple[list[dict], int]:
    """The runs still to do, and how many are done already.

    Raises:
        SystemExit: a JSON already there was made under another configuration.
    """
    todo, done = [], 0
    for sname, setting in settings.items():
        for vname, fields in variants.items():
            for seed in seeds:
                path = result_path(out, sname, vname, seed)
                if path.exists():
                    old = json.loads(path.read_text()).get("config")
                    if old != run_config(setting, fields):
                        raise SystemExit(
                            f"{path} was made under another configuration; use another --out or remove it"
                        )
                    done += 1
                    continue
                todo.append(
                    {
                        "setting_name": sname,
                        "setting": setting,
                        "variant": vname,
                        "fields": fields,
                        "seed": seed,
                        "path": str(path),
                        "command": command,
                    }
                )
    return todo, done


def sweep(
    settings: dict[str, dict],
    variants: dict[str, dict],
    seeds: list[int],
    out: str | os.PathLike,
    workers: int = 2,
    progress: bool = True,
    command: str | None = None,
) -> dict[str, Any]:
    """Run every missing (setting, variant, seed); existing JSON files are kept.

    ``workers > 1`` runs them in worker processes (one torch thread each); 1 runs them here.

    Returns:
        ``{"ran": int, "existing": int, "failed": [(job, traceback)]}``.

    Raises:
        SpecError: a variant that is no learner spec under a setting (before any run).
    """
    import torch
    from tqdm import tqdm

    for setting in settings.values():
        for fields in variants.values():
            variant_spec(setting, fields)  # every recipe checked before the first run
    todo, existing = plan(settings, variants, seeds, out, command)
    for setting in settings.values():  # build or load each pool once, before the workers need it
        load_pool(setting, progress=progress)
    failed = []
    bar = tqdm(total=len(todo), desc="runs", disable=not progress, initial=0)
    if workers > 1 and len(todo) > 1:
        from ..workers import run_processes

        def finish(_, outcome) -> None:
            job, err = outcome
            if err:
                failed.append((job, err))
            bar.update()

        run_processes(_safe_run, [(job,) for job in todo], workers, finish)
    else:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            for job in todo:
                job, err = _safe_run(job)
                if err:
                    failed.append((job, err))
                bar.update()
        finally:
            torch.set_num_threads(threads)
    bar.close()
    for job, err in failed:
        print(f"FAILED {job['setting_name']}/{job['variant']}/seed_{job['seed']}:\n{err}", file=sys.stderr)
    return {"ran": len(todo) - len(failed), "existing": existing, "failed": failed}


def parse_seeds(text: str) -> list[int]:
    """``"10"``: seeds 0..9; ``"3-7"``: 3..7 inclusive; ``"0,4,9"``: those seeds."""
    text = text.strip()
    if "," in text:
        return sorted({int(s) for s in text.split(",") if s.strip()})
    if "-" in text:
        lo, hi = text.split("-", 1)
        return list(range(int(lo), int(hi) + 1))
    return list(range(int(text)))
