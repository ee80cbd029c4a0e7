"""The person-model experiment: a grid of tasks x simulated users x learners x w_true draws.

Every cell compares, paired (same pool, same ``w_true``, same first batch, same user noise):

* ``default``: the learner's default, the rationality inferred with the weights (information
  gain, every sampled direction scored at the posterior median of beta), ``default_joint``: the
  same scoring each sample at its own beta, and ``default_vr``: the default with volume removal;
* ``informed``: told the user's true beta (prior ``sphere``); for the oracle the best of
  ``beta = 10, 30, 100`` (``informed_10`` ...), chosen per cell on the mean at N = 100;
* ``fixed1``: the old default, ``beta = 1`` fixed, prior ``ball``, information gain;
* ``paper``: the paper's configuration (volume removal, its likelihood, ``beta = 1``, ball);
* ``prior_<median>_<sigma>``: the default with another prior on beta (a sensitivity screen).
* ``told_<f>``: told ``f`` times the user's true beta (prior ``sphere``), and ``centred_<sigma>``:
  beta inferred under a prior centred on the true beta (sd ``sigma`` of log beta): what knowing
  beta to a given precision is worth (screens against softmax and weak users, run by name).
* ``default_metric``: the default with the prior median of beta set per direction (the
  sampler's ``beta_metric`` from :func:`torchpref.likelihood.reference_metric`, so that the prior
  expects one agreement with the oracle on every direction; a screen, run by name).

Users: the oracle, softmax users agreeing with the oracle on 95%, 85% and 70% of the pool's
pairs (their beta from :func:`torchpref.users.beta_for_agreement`, so they are alike across
tasks), and a weak user (ties, ``delta = 1``, the 85% user's beta) whose learners use the weak
likelihood (the paper's configuration has no form for ties and is left out there).

``w_true`` is drawn per seed from one of two generators, alternating: uniform on the sphere
(even seeds) and "one feature dominates" (odd seeds: a random axis plus N(0, 0.3^2) noise).

Each run writes ``<out>/runs/<task>/<user>/<learner>/seed_<s>.json`` atomically and a stopped
sweep resumes (finished files are kept); :func:`sweep` runs the grid, and :mod:`.person_model_report`'s
:func:`~.person_model_report.write_report` and :func:`~.person_model_report.plot_report` write
the table and plots. ``experiments/person_model.py`` is its command
line, and ``torchpref reproduce person-model`` runs it from its config::

    python experiments/person_model.py --out docs/results/person_model --seeds 3 --workers 2
    python experiments/person_model.py --out docs/results/person_model --report
    python experiments/person_model.py --quick --out /tmp/pm          # smoke run, seconds
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

# tasks: name -> (envs.make kwargs, pool: ("independent", K) or ("pairs_from", N), max N)
TASKS: dict[str, dict[str, Any]] = {
    "lds4": {"env": "lds", "options": {"dim": 4}, "pool": ("independent", 20_000), "queries": 200},
    "lds6": {"env": "lds", "options": {"dim": 6}, "pool": ("independent", 20_000), "queries": 200},
    "driver": {"env": "driver", "options": {}, "pool": ("independent", 20_000), "queries": 100},
    "mountain_car": {"env": "mountain_car", "options": {}, "pool": ("pairs_from", 200), "queries": 100},
    "lunar_lander": {"env": "lunar_lander", "options": {}, "pool": ("pairs_from", 200), "queries": 100},
    "tosser": {"env": "tosser", "options": {}, "pool": ("pairs_from", 200), "queries": 100},
    "arm": {"env": "arm", "options": {}, "pool": ("pairs_from", 200), "queries": 100},
}
USERS = ("oracle", "agree95", "agree85", "agree70", "weak")
LEARNERS = ("default", "default_joint", "default_vr", "informed", "fixed1", "paper")
SCREENS = ("default_metric",)  # learners run by name only (--learners default_metric)
ORACLE_BETAS = (10.0, 30.0, 100.0)
BATCH, SAMPLES = 10, 1000
QUICK_SAMPLER = "warmup=100,thin=10"  # quick mode: a short warm-up (it checks the grid's plumbing)
CHECKPOINTS = (50, 100, 200)


def user_beta(user: str, w_true, psi) -> float | None:
    """The simulated user's rationality on this pool (None for the oracle)."""
    from torchpref.users import beta_for_agreement

    if user == "oracle":
        return None
    agreement = {"agree95": 0.95, "agree85": 0.85, "agree70": 0.70, "weak": 0.85}[user]
    return beta_for_agreement(w_true, psi, agreement)


def draw_w_true(dim: int, seed: int):
    """``w_true [d]`` for seed ``seed``: uniform on the sphere (even) or one axis dominating (odd)."""
    import numpy as np
    import torch

    rng = np.random.default_rng(1000 + seed)
    w = rng.normal(size=dim)
    if seed % 2:
        w = 0.3 * w
        w[rng.integers(dim)] += 1.0 if rng.random() < 0.5 else -1.0
    return torch.tensor(w / np.linalg.norm(w), dtype=torch.float32)


def learner_options(learner: str, user: str, beta: float | None, reference: float = 1.0) -> dict[str, Any]:
    """The :class:`~torchpref.spec.LearnerSpec` fields of one learner against one user.

    ``reference``: the pool's :func:`~torchpref.likelihood.reference_beta`, the unit of a
    ``centred_<sigma>`` learner's prior median (the true ``beta`` in those units).

    Against the weak user every learner models ties (``weak``, ``delta = 1``) with information
    gain, unless the learner names its own objective; the spec refuses what has no form for
    ties (volume removal, the paper's likelihood).
    """
    weak = {"weak": True, "objective": "information_gain", "delta": 1.0} if user == "weak" else {}
    if learner in ("default", "default_metric"):
        return {**weak}
    if learner.startswith("prior_"):  # prior_<median>_<sigma>: the default with another beta prior
        median, sigma = (float(v) for v in learner.split("_")[1:])
        return {**weak, "beta_prior": (median, sigma)}
    if learner == "default_joint":
        return {**weak, "beta_scoring": "joint"}
    if learner == "default_vr":
        return {**weak, "objective": "volume_removal"}
    if learner.startswith(("told_", "centred_")):
        if beta is None:
            from torchpref.spec import SpecError

            raise SpecError(f"{learner} needs the user's beta; the oracle has none")
        value = float(learner.split("_")[1])
        if learner.startswith("told_"):
            return {**weak, "beta": value * beta, "prior": "sphere"}
        return {**weak, "beta_prior": (beta / reference, value)}
    if learner.startswith("informed"):
        fixed = float(learner.split("_")[1]) if "_" in learner else beta
        return {**weak, "beta": fixed, "prior": "sphere"}
    if learner == "fixed1":
        return {**weak, "beta": 1.0, "prior": "ball"}
    if learner == "paper":
        return {**weak, "objective": "volume_removal", "likelihood": "paper", "beta": 1.0, "prior": "ball"}
    raise ValueError(f"unknown learner {learner!r}")


def learner_spec(learner: str, user: str, beta: float | None, quick: bool = False, reference: float = 1.0):
    """The :class:`~torchpref.spec.LearnerSpec` of one learner against one user, checked.

    Raises:
        SpecError: the learner has no form for the user's answers.
    """
    from torchpref.spec import LearnerSpec

    size = (
        {"batch_size": 10, "samples": 100, "sampler_options": QUICK_SAMPLER}
        if quick
        else {"batch_size": BATCH, "samples": SAMPLES}
    )
    return LearnerSpec(**size, **learner_options(learner, user, beta, reference))


def applies(learner: str, user: str) -> bool:
    """Whether ``learner`` has a form for ``user``'s answers (the spec's rules decide)."""
    from torchpref.spec import SpecError

    needs_beta = learner.startswith(("told_", "centred_"))  # scaled from the user's beta
    try:
        learner_spec(learner, user, None if needs_beta and user == "oracle" else 1.0)
    except SpecError:
        return False
    return True


def metric_sampler(default, sampler_options=None):
    """The sampler of learner ``default`` with the prior median of beta set per direction.

    The same sampler class, noise model and prior of beta, plus ``beta_metric`` from the pool
    (:func:`torchpref.likelihood.reference_metric`); ``sampler_options``: the sampler class's
    own options that ``default`` was given (its spec's ``sampler_options``; None: the defaults).
    """
    from torchpref.likelihood import reference_metric
    from torchpref.posterior import make_sampler

    given = default.sampler
    return make_sampler(
        given.name,
        given.dim,
        likelihood=given.noise,
        prior=given.prior,
        beta_median=given.beta_median,
        beta_sigma=given.beta_sigma,
        beta_metric=reference_metric(default.pool.psi),
        **dict(sampler_options or {}),
    )


def _is_screen(name: str) -> bool:
    """``prior_<median>_<sigma>``, ``told_<f>`` or ``centred_<sigma>`` with positive numbers."""
    parts = name.split("_")
    sizes = {"prior": 3, "told": 2, "centred": 2}
    try:
        return sizes.get(parts[0]) == len(parts) and all(float(v) > 0 for v in parts[1:])
    except ValueError:
        return False


def cells(tasks, users, learners, seeds: int) -> list[tuple[str, str, str, int]]:
    """Every (task, user, learner, seed) the sweep runs, oracle-informed expanded and n/a dropped."""
    out = []
    for task in tasks:
        for user in users:
            for learner in learners:
                if not applies(learner, user):
                    continue  # e.g. volume removal has no form for ties
                names = [learner]
                if learner == "informed" and user == "oracle":
                    names = [f"informed_{b:g}" for b in ORACLE_BETAS]
                out += [(task, user, name, seed) for name in names for seed in range(seeds)]
    return out


_POOLS: dict[tuple, Any] = {}


def pool_for(task: str, quick: bool):
    """The task and its pool (cached per process and on disk)."""
    from torchpref import envs
    from torchpref.pool import QueryPool, cached_pool

    key = (task, quick)
    if key not in _POOLS:
        spec = TASKS[task]
        made = envs.make(spec["env"], **spec["options"])
        kind, size = spec["pool"]
        if quick:
            pool = QueryPool.sample(made, 300, seed=0)
        elif kind == "independent":
            pool = cached_pool(made, size, 0, progress=False)[0]
        else:
            pool = cached_pool(made, None, 0, pairs_from=size, progress=False)[0]
        _POOLS[key] = (made, pool)
    return _POOLS[key]


def run_one(job: tuple[str, str, str, int, str, bool]) -> str:
    """Run one (task, user, learner, seed) and write its JSON; returns the path."""
    import torch

    from torchpref import ActiveLearner, SimulatedUser
    from torchpref.learner import derive_seed
    from torchpref.likelihood import reference_beta

    from .runs import write_json_atomic

    task, user, learner, seed, out, quick = job
    path = Path(out) / "runs" / task / user / learner / f"seed_{seed}.json"
    if path.exists():
        return str(path)
    torch.set_num_threads(1)
    made, pool = pool_for(task, quick)
    w_true = draw_w_true(pool.dim, seed)
    beta = user_beta(user, w_true, pool.psi)
    kind = {"oracle": "oracle", "weak": "weak"}.get(user, "softmax")
    simulated = SimulatedUser(
        w_true,
        kind=kind,
        beta=1.0 if beta is None else beta,
        seed=derive_seed(seed, "user"),
        delta=1.0 if kind == "weak" else None,
    )
    queries = 20 if quick else TASKS[task]["queries"]
    reference = reference_beta(pool.psi) if learner.startswith("centred_") else 1.0
    options = learner_options(learner, user, beta, reference)
    spec = learner_spec(learner, user, beta, quick, reference)
    kwargs = dict(spec.learner_kwargs(), w_true=simulated.w_true, seed=seed)
    active = ActiveLearner(pool, **kwargs, task=made)
    if learner == "default_metric":  # the same learner, its sampler given the per-direction prior
        own = kwargs.pop("sampler_options", None)  # the sampler built here carries them
        active = ActiveLearner(pool, **{**kwargs, "sampler": metric_sampler(active, own)}, task=made)
    start = time.perf_counter()
    records = active.run(simulated, queries)
    result = {
        "task": task,
        "user": user,
        "learner": learner,
        "seed": seed,
        "user_beta": beta,
        "w_true": w_true.tolist(),
        "options": options,
        "seconds": time.perf_counter() - start,
        "queries": [r.queries for r in records],
        "alignment": [r.alignment for r in records],
        "beta_mean": [r.beta_mean for r in records],
        "beta_interval": [r.beta_interval for r in records],
        "acceptance": [r.diagnostics.get("acceptance_rate") for r in records],
        "ess_beta": [r.diagnostics.get("ess_beta") for r in records],
    }
    write_json_atomic(path, result)  # a stopped sweep never leaves half a file
    return str(path)


def unknown_name(tasks, users, learners) -> str | None:
    """What is wrong with these names of tasks, users and learners (None: all known)."""
    kinds = zip((tasks, users, learners), (TASKS, USERS, LEARNERS + SCREENS), ("task", "user", "learner"))
    for values, known, what in kinds:
        unknown = [v for v in values if v not in known and not (what == "learner" and _is_screen(v))]
        if unknown:
            return f"unknown {what} {unknown[0]!r}; known: {', '.join(known)}"
    return None


def sweep(tasks, users, learners, seeds: int, out, *, quick: bool = False, workers: int = 1) -> int:
    """Run every missing cell of the grid (finished runs are kept); returns how many it planned.

    Each run's path is printed as it finishes (``[k/n] PATH``); ``workers > 1`` runs them in
    worker processes (:func:`torchpref.workers.run_processes`).
    """
    jobs = [(*cell, str(out), quick) for cell in cells(tasks, users, learners, seeds)]
    start = time.perf_counter()
    done = 0

    def finish(_, path: str) -> None:
        nonlocal done
        done += 1
        print(f"[{done}/{len(jobs)}] {path}", flush=True)

    if workers > 1:
        from ..workers import run_processes

        run_processes(run_one, [(job,) for job in jobs], workers, finish)
    else:
        for k, job in enumerate(jobs):
            finish(k, run_one(job))
    print(f"{len(jobs)} runs in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return len(jobs)
