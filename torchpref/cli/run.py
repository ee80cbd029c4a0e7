"""``torchpref run``: learn a reward from a simulated user."""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path

from . import preflight
from .common import (
    RUN_DEFAULTS,
    UsageError,
    floats,
    group_options,
    make_task,
    registry_choice,
    task_choice,
)

NAME = "run"


def _learner_defaults() -> dict:
    """``ActiveLearner``'s keyword defaults, so that the flags restate none of them (no torch)."""
    from .names import learner_defaults

    return learner_defaults()


def add_parser(sub) -> None:
    """Add ``run`` and its options to the ``subparsers`` object ``sub``.

    Choices come from the registries and defaults from ``ActiveLearner``'s signature.
    """
    from .names import (
        DEFAULT_BETA_PRIOR,
        NOISE_MODELS,
        NONBATCH,
        OBJECTIVES,
        PRIORS,
        SAMPLERS,
        SCORING,
        SELECTORS,
        TASKS,
        USERS,
        default_batch_size,
        default_objective,
    )

    learner = _learner_defaults()
    run = sub.add_parser(
        NAME,
        help="learn a reward from a simulated user",
        description="Learn a reward w . phi from a simulated user's answers to pairwise queries, chosen "
        "in batches from a pool of pre-simulated pairs, and print or save (--out) one line per batch.",
        epilog="Letters: K pairs in the pool, N queries answered, b queries per batch, B candidates a "
        "diversity method (medoids, dpp, ...) keeps before choosing its batch, M posterior samples. "
        "two_stage scoring scores the whole pool with a random subset of the M samples, then "
        "rescores a shortlist of the best with all of them.",
    )
    run.add_argument(
        "--task",
        default=None,
        type=task_choice(TASKS.names()),
        help=f"one of {', '.join(TASKS.names())} (default {RUN_DEFAULTS['task']}), "
        "or a module:factory path returning a task (see docs/own_task.md)",
    )
    run.add_argument(
        "--task-dim",
        type=int,
        default=None,
        help=f"feature dimension (tasks of variable dimension; default {RUN_DEFAULTS['task_dim']})",
    )
    run.add_argument(
        "--method",
        default=learner["selector"],
        type=registry_choice([*SELECTORS.names(), NONBATCH], "method"),
        help=f"how a batch is chosen: {', '.join([*SELECTORS.names(), NONBATCH])} (default %(default)s)",
    )
    run.add_argument(
        "--objective",
        default=learner["objective"],
        type=registry_choice(OBJECTIVES.names(), "objective"),
        help=f"how a query is scored: {', '.join(OBJECTIVES.names())} (default {default_objective(None)}; "
        f"{default_objective('paper')} with --likelihood paper)",
    )
    run.add_argument(
        "--likelihood",
        default=None,
        type=registry_choice(NOISE_MODELS.names(), "likelihood"),
        help=f"the model's noise model for sampling and scoring: {', '.join(NOISE_MODELS.names())} "
        "(default: the objective's)",
    )
    run.add_argument(
        "--beta",
        type=float,
        default=learner["beta"],
        help="the model's rationality of the person, fixed to this number (default: inferred with the "
        "weights from the answers; --beta 1 --prior ball is the paper's)",
    )
    run.add_argument(
        "--beta-prior",
        type=floats,
        default=None,
        metavar="MEDIAN,SIGMA",
        help="the prior of an inferred rationality: its median in units of the pool's reference "
        "rationality and the standard deviation of log beta "
        f"(default {','.join(map(str, DEFAULT_BETA_PRIOR))})",
    )
    run.add_argument(
        "--weak",
        action="store_true",
        help='weak preferences: the simulated user may answer "about the same" (0); implies '
        "--likelihood weak with information gain",
    )
    run.add_argument(
        "--delta",
        type=float,
        default=1.0,
        help="the tie threshold of --weak, for the model and the simulated user (default %(default)s)",
    )
    run.add_argument("--queries", type=int, default=100, help="N, queries the simulated user answers in all")
    run.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help=f"b (default {default_batch_size(learner['selector'])}; "
        f"{default_batch_size(NONBATCH)} for {NONBATCH})",
    )
    run.add_argument("--prefilter", type=int, default=None, help="B, candidates for diversity (default 20 b)")
    run.add_argument(
        "--scoring",
        default=learner["scoring"],
        type=registry_choice(list(SCORING), "scoring"),
        help=f"{', '.join(SCORING)} (default %(default)s)",
    )
    run.add_argument("--pool-size", type=int, default=None, help=f"K (default {RUN_DEFAULTS['pool_size']})")
    run.add_argument(
        "--pool-seed", type=int, default=None, help=f"pool seed (default {RUN_DEFAULTS['pool_seed']})"
    )
    run.add_argument(
        "--pool", default=None, help="a saved pool directory (its manifest sets task, size and seed)"
    )
    run.add_argument(
        "--pairs-from",
        type=int,
        default=None,
        metavar="N",
        help="build the pool from all pairs of N simulated trajectories (with --pool-size: a subsample); "
        "far fewer simulations for slow tasks",
    )
    run.add_argument(
        "--samples",
        type=int,
        default=learner["num_samples"],
        help="M posterior samples (default %(default)s)",
    )
    run.add_argument(
        "--sampler",
        default=learner["sampler"],
        type=registry_choice(SAMPLERS.names(), "sampler"),
        help=f"{', '.join(SAMPLERS.names())} (default %(default)s)",
    )
    run.add_argument(
        "--prior",
        default=learner["prior"],
        type=registry_choice(list(PRIORS), "prior"),
        help=f"the sampler's prior over the weights: {', '.join(PRIORS)} (uniform on the unit ball "
        "or on the unit sphere; default: the learner's, recorded in --out)",
    )
    run.add_argument(
        "--user",
        default="softmax",
        type=registry_choice(USERS.names(), "user"),
        help=f"simulated user: {', '.join(USERS.names())} (default %(default)s)",
    )
    run.add_argument(
        "--user-beta", type=float, default=1.0, help="the simulated user's rationality (default %(default)s)"
    )
    run.add_argument(
        "--user-agreement",
        type=float,
        default=None,
        metavar="A",
        help="a softmax user who agrees with the oracle on a share A of the pool's pairs, in (0.5, 1) "
        "(sets its rationality from the pool instead of --user-beta)",
    )
    run.add_argument("--holdout", type=int, default=1000, help="held-out pairs for accuracy (0: off)")
    run.add_argument(
        "--w-true",
        type=floats,
        default=None,
        metavar="W",
        help="true weights, e.g. --w-true=-0.3,0.5,0.2,0.1 (default: uniform on the sphere)",
    )
    run.add_argument(
        "--allow-repeats",
        action=argparse.BooleanOptionalAction,
        default=learner["allow_repeats"],
        help="ask a query again that was answered before, as the paper's code does (default: %(default)s)",
    )
    run.add_argument(
        "--seed",
        type=int,
        default=0,
        help="the run's seed: the sampler, selector and simulated user's streams",
    )
    from .names import FEATURE_NETS

    run.add_argument(
        "--features",
        choices=["task", "learned"],
        default="task",
        help="the learner's features: the task's hand-crafted ones, or learned from the answers",
    )
    run.add_argument("--ensemble", type=int, default=3, help="E, learned feature maps (--features learned)")
    run.add_argument("--feature-net", choices=FEATURE_NETS.names(), default="mlp", help="learned feature net")
    run.add_argument("--feature-dim", type=int, default=4, help="d of each learned feature map")
    run.add_argument(
        "--pretrain", action="store_true", help="self-supervised pre-training of the learned features"
    )
    run.add_argument(
        "--device", default="cpu", help="where the posterior and the scoring compute: cpu, cuda, cuda:N, mps"
    )
    run.add_argument(
        "--threads",
        type=int,
        default=None,
        help="scoring threads, each with one torch intra-op thread (default: every CPU)",
    )
    run.add_argument("--logdir", default=None, help="write TensorBoard events here")
    run.add_argument("--out", default=None, help="write the run as JSON here")
    run.add_argument(
        "--quiet", action="store_true", help="no progress bar; with --out, no per-batch table either"
    )
    run.add_argument(
        "--save",
        default=None,
        metavar="FILE",
        help="write the learner's state (answers, random streams, user) to FILE after every batch",
    )
    run.add_argument(
        "--resume",
        default=None,
        metavar="FILE",
        help="continue the run saved in FILE (a --save file) to the --queries total, with its flags",
    )
    run.add_argument(
        "--yes",
        action="store_true",
        help=f"build a pool estimated at more than {REFUSE_BUILD_SECONDS / 60:.0f} min instead of refusing",
    )
    group_options(run, RUN_GROUPS)
    run.set_defaults(func=execute)
    _PARSER_DEFAULTS.update({a.dest: a.default for a in run._actions if a.dest != "help"})


RUN_GROUPS = {  # run --help's sections: dests in order
    "task and pool": ["task", "task_dim", "pool", "pool_size", "pool_seed", "pairs_from", "holdout", "yes"],
    "the learner": ["method", "objective", "likelihood", "beta", "beta_prior", "weak", "delta", "batch_size",
                    "prefilter", "scoring", "samples", "sampler", "prior", "allow_repeats"],
    "learned features": ["features", "ensemble", "feature_net", "feature_dim", "pretrain"],
    "queries and the simulated user": ["queries", "seed", "user", "user_beta", "user_agreement", "w_true"],
    "running and output": ["device", "threads", "logdir", "out", "quiet", "save", "resume"],
}  # fmt: skip
_PARSER_DEFAULTS: dict = {}  # the run flags' defaults, to tell the flags given beside --resume
# flags that a resumed run takes from its own command line; the rest come from the saved run
RESUME_OWN = ("queries", "out", "save", "resume", "quiet", "logdir", "threads", "device")


def _resume_arguments(args):
    """``args`` with the saved run's flags (``--resume FILE``); a conflicting flag is an error.

    Returns:
        ``(args, meta)``: the merged flags and the saved file's JSON.
    """
    from torchpref.errors import TorchprefError
    from torchpref.learner import read_learner

    try:
        meta, _ = read_learner(args.resume)  # either learner's file, by the format it carries
    except (TorchprefError, OSError) as err:
        raise UsageError(f"--resume {args.resume}: {err}") from None
    saved = dict(meta.get("extra", {}).get("args") or {})
    if not saved:
        raise UsageError(f"--resume {args.resume}: not saved by torchpref run --save (no run flags in it)")
    merged = argparse.Namespace(**vars(args))
    for key, value in saved.items():
        if key in RESUME_OWN:
            continue
        given = getattr(args, key, None)
        if key in _PARSER_DEFAULTS and given != _PARSER_DEFAULTS[key] and given != value:
            flag = "--" + key.replace("_", "-")
            raise UsageError(
                f"{flag} {given} conflicts with the run saved in {args.resume} ({flag} {value}); "
                f"leave {flag} out to resume it"
            )
        setattr(merged, key, value)
    if args.queries == _PARSER_DEFAULTS.get("queries"):
        merged.queries = saved.get("queries", args.queries)
    answered = sum(len(r["answers"]) for r in meta.get("records", []))
    if answered > merged.queries:
        raise UsageError(
            f"--queries {merged.queries} is fewer than the {answered} queries the run in {args.resume} "
            "has answered; raise --queries"
        )
    return merged, meta


def _save_callback(path: str, extra: dict):
    """A callback that saves the learner, its ``user`` and ``records`` to ``path`` after every batch."""
    from torchpref.callbacks import Callback

    class SaveState(Callback):
        user, records = None, []

        def on_start(self, learner) -> None:
            self.learner = learner

        def on_batch(self, record) -> None:
            self.records.append(record)
            self.learner.save(path, user=self.user, records=self.records, extra=extra)

    return SaveState()


def _load_saved_run(args, pool, device, task, callbacks, user):
    """The learner, user and records saved in ``--resume FILE``, over ``pool``."""
    from torchpref.errors import TorchprefError
    from torchpref.learner import load_checkpoint

    if args.features == "learned":
        from torchpref.learner.neural import NeuralActiveLearner

        try:
            learner, saved_user, records = NeuralActiveLearner.resume(
                args.resume, pool, task, device=device, workers=workers(args), callbacks=callbacks,
                holdout=_learned_holdout(args, pool, task),
            )  # fmt: skip
        except TorchprefError as err:
            raise UsageError(f"--resume {args.resume}: {err}") from None
        return learner, saved_user if saved_user is not None else user, records
    try:
        saved = load_checkpoint(
            args.resume, pool, device=device, task=task, workers=workers(args), callbacks=callbacks
        )
    except TorchprefError as err:
        raise UsageError(f"--resume {args.resume}: {err}") from None
    return saved.learner, saved.user if saved.user is not None else user, list(saved.records)


def _check_arguments(args, batch_size: int) -> None:
    """Checks that need neither torch nor the task: counts, seeds, weights, output places."""
    for name in ("queries", "samples"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name} must be positive, got {getattr(args, name)}")
    if batch_size < 1:
        raise UsageError(f"--batch-size must be positive, got {batch_size}")
    if args.queries % batch_size:
        raise UsageError(f"--queries {args.queries} is not a multiple of --batch-size {batch_size}")
    if args.holdout < 0:
        raise UsageError(f"--holdout must be 0 or positive, got {args.holdout}")
    preflight.check_int(args.task_dim, "--task-dim")
    preflight.check_int(args.prefilter, "--prefilter")
    preflight.check_int(getattr(args, "pairs_from", None), "--pairs-from")
    if getattr(args, "pairs_from", None) is not None:
        if args.pool is not None:
            raise UsageError("--pairs-from builds a pool; it does not apply to --pool DIR (a saved pool)")
        if args.pairs_from < 2:
            raise UsageError(f"--pairs-from needs at least 2 trajectories, got {args.pairs_from}")
    why = " for 64-bit random generators"
    preflight.check_int(args.seed, "--seed", low=0, high=preflight.SEED_LIMIT, why=why)
    preflight.check_int(args.pool_seed, "--pool-seed", low=0, high=preflight.SEED_LIMIT, why=why)
    preflight.check_float32(args.w_true, "--w-true")
    if args.beta is not None:
        preflight.check_positive_float(args.beta, "--beta")
    preflight.check_positive_float(args.user_beta, "--user-beta")
    _check_person_model(args)
    if args.objective == "information_gain" and args.likelihood == "paper":
        raise UsageError(
            "--objective information_gain needs the softmax likelihood (the paper's one does not "
            "sum to 1 over the answers); use --likelihood softmax or leave --likelihood out"
        )
    _check_weak(args)
    if args.pool is None:
        size = _pool_size(args)
        if size >= batch_size:
            _check_queries_fit(args, size, f"--pool-size {size}")
        # lower bounds (no task yet: at least one feature), so absurd sizes fail before torch loads
        d, default = args.task_dim or 1, RUN_DEFAULTS["task_dim"]
        needs_at = lambda z, d: _needs(args, size, z, d)  # noqa: E731
        preflight.check_memory_by_dims(needs_at, (0, d), (0, default), args.task_dim, "this run", floor=True)
    if args.out:
        preflight.check_writable(args.out, "--out")
    if args.save:
        preflight.check_writable(args.save, "--save")
    if args.logdir:
        preflight.check_writable(args.logdir, "--logdir", directory=True)


def _check_weak(args) -> None:
    """``--weak`` and ``--delta`` against the other flags; sets the likelihood ``--weak`` implies."""
    from .names import NONBATCH

    weak = getattr(args, "weak", False)
    delta = getattr(args, "delta", 1.0)
    preflight.check_positive_float(delta, "--delta")
    if weak:
        if args.likelihood not in (None, "weak"):
            raise UsageError(
                f"--weak answers need the weak likelihood, not --likelihood {args.likelihood}; "
                "leave --likelihood out"
            )
        if args.objective == "volume_removal":
            raise UsageError(
                "--weak does not work with --objective volume_removal (it has no form for tie answers); "
                "use --objective information_gain or leave --objective out"
            )
        if args.method == NONBATCH:
            raise UsageError(f"--weak does not work with --method {NONBATCH}; choose a batch method")
        if args.user not in ("softmax", "weak"):
            raise UsageError(f"--weak simulates a weak-preference user; leave --user {args.user} out")
        args.likelihood, args.user = "weak", "weak"
    elif args.user == "weak":
        raise UsageError("--user weak answers 'about the same' (0), which needs --weak; add --weak")
    elif args.likelihood == "weak" and args.objective == "volume_removal":
        raise UsageError(
            "--likelihood weak does not work with --objective volume_removal (it has no form for tie "
            "answers); use --objective information_gain or leave --objective out"
        )
    if delta != 1.0 and args.likelihood != "weak":
        raise UsageError("--delta is the tie threshold of --weak; add --weak (or --likelihood weak)")


def _check_queries_fit(args, size: int, pool: str) -> None:
    """Without repeats, a run asks each pool query at most once (the holdout is separate)."""
    from .names import NONBATCH

    if args.allow_repeats or args.method == NONBATCH or args.queries <= size:
        return
    raise UsageError(
        f"--queries {args.queries} is more than the {size} queries the pool holds ({pool}); "
        "lower --queries, build a bigger pool, or pass --allow-repeats"
    )


def _needs(args, size: int, input_dim: int, feature_dim: int, pool_flag: tuple[str, str] | None = None):
    """Memory the run's parts need: ``flag -> (value, bytes)``."""
    flag, value = pool_flag or ("--pool-size", str(size))
    needs = {flag: (value, preflight.pool_bytes(input_dim, feature_dim, size))}
    if args.holdout:
        needs["--holdout"] = (str(args.holdout), preflight.pool_bytes(input_dim, feature_dim, args.holdout))
    samples = preflight.samples_bytes(args.samples, feature_dim, workers(args))
    needs["--samples"] = (str(args.samples), samples)
    return needs


def _check_task_memory(args, task, size: int, pool_flag: tuple[str, str] | None = None) -> None:
    """The memory check with the task's real dimensions; names --task-dim where it is the cause."""
    z, d = task.input_dim, task.feature_dim
    default = RUN_DEFAULTS["task_dim"]
    preflight.check_memory_by_dims(
        lambda z, d: _needs(args, size, z, d, pool_flag),
        (z, d),
        (max(z - (d - default), 0), default),
        args.task_dim,
        "this run",
    )


def _saved_pool_task(args):
    """The task a saved pool (``--pool DIR``) was built for, from its manifest.

    The flags given with ``--pool`` are checked against the manifest.
    """
    from torchpref import envs
    from torchpref.errors import PoolNotFoundError
    from torchpref.pool import read_manifest

    try:
        m = read_manifest(args.pool)
    except PoolNotFoundError as err:
        why = re.search(r"\(([^()]*)\)$", str(err))  # "no pool in DIR (no such directory)": the reason
        raise UsageError(f"--pool {args.pool}: no pool there ({why.group(1) if why else err})") from None
    name, options = m["task"], dict(m.get("options") or {})
    given = {"task": args.task, "pool_size": args.pool_size, "pool_seed": args.pool_seed}
    saved = {"task": name, "pool_size": m.get("size"), "pool_seed": m.get("seed")}
    for key, value in given.items():
        if value is not None and value != saved[key]:
            raise UsageError(
                f"--{key.replace('_', '-')} {value} conflicts with the pool in {args.pool} "
                f"(built with {saved[key]})"
            )
    if name is None:  # features computed elsewhere: no task
        if args.task_dim is not None:
            raise UsageError(f"--task-dim does not apply to the pool in {args.pool} (it has no task)")
        return None, int(m.get("size") or 0)
    if args.task_dim is not None and options.get("dim") != args.task_dim:
        raise UsageError(
            f"--task-dim {args.task_dim} conflicts with the pool in {args.pool} (built with {options})"
        )
    if envs.is_import_path(name):  # the manifest names code: import it only when the user does
        if args.task is None:
            raise UsageError(
                f"the pool in {args.pool} was built for the task '{name}', imported from code; "
                f"pass --task {name} to load it (a pool's manifest never makes torchpref import code)"
            )
        task = make_task(name, args.task_dim)
    else:
        task = envs.make(name, **options)
    size = m.get("size")
    if size is None and m.get("pairs_from"):
        size = m["pairs_from"] * (m["pairs_from"] - 1) // 2
    return task, int(size or 0)


def _resolve_pool(args, device):
    """The run's pool, as an :class:`~torchpref.experiment.OpenedPool`.

    A saved one (``--pool``) or the cached one for task, size and seed, after the memory check and
    the slow-build note.
    """
    from torchpref.experiment import OpenedPool, open_pool
    from torchpref.pool import QueryPool

    if args.pool:
        task, size = _saved_pool_task(args)
        if task is not None:
            _check_task_memory(args, task, size, ("--pool", args.pool))
        pool = QueryPool.load(args.pool, spec=None if task is None else task.spec(), device=device)
        return OpenedPool(pool, task, "loaded", Path(args.pool), 0.0)

    def before_build(task, size, seed, pairs_from):
        _check_task_memory(args, task, _pool_size(args))
        refuse = None if getattr(args, "yes", True) else REFUSE_BUILD_SECONDS
        warn_slow_build(task, size, seed, pairs_from=pairs_from, what="the pool", faster=True, refuse=refuse)

    task = make_task(args.task if args.task is not None else RUN_DEFAULTS["task"], args.task_dim)
    return open_pool(
        _settings(args), task=task, device=device, progress=not args.quiet, before_build=before_build
    )


def _pool_size(args) -> int:
    """The pool's K: ``--pool-size``, all pairs of ``--pairs-from N``, or the default."""
    if args.pool_size is not None:
        return args.pool_size
    n = getattr(args, "pairs_from", None)
    return n * (n - 1) // 2 if n is not None else RUN_DEFAULTS["pool_size"]


SLOW_BUILD_SECONDS = 30.0  # a build estimated longer than this is announced with the faster routes
REFUSE_BUILD_SECONDS = 600.0  # and one longer than this is refused unless --yes
NONBATCH_STARTS = 1000  # the default pool of --method nonbatch on a simulator: starts for its search


def warn_slow_build(
    task, size, seed, *, pairs_from=None, what="the pool", faster=False, limit=None, refuse=None
) -> float | None:
    """Print to stderr how long building a pool will take, if it is not cached and takes long.

    The time is the simulation, extrapolated from a few simulated trajectories, plus writing and
    hashing the chunks (``preflight.build_seconds``).

    Args:
        task: the task.
        size: K pairs (with ``pairs_from``: a subsample, or None for all pairs).
        seed: the pool seed.
        pairs_from: N trajectories whose pairs make the pool.
        what: the pool's name in the message.
        faster: name the faster routes (``torchpref pool`` ahead, ``--pairs-from``).
        limit: seconds above which the build is announced (default ``SLOW_BUILD_SECONDS``).
        refuse: seconds above which the build is refused (``None``: never).

    Returns:
        The estimate in seconds, or None when the pool is cached.

    Raises:
        UsageError: the estimate is above ``refuse``; the message names ``--yes`` and the faster
            routes.
    """
    from torchpref.pool import cache_entry

    directory, complete = cache_entry(task, size, seed, pairs_from=pairs_from)
    if complete:
        return None
    seconds = preflight.build_seconds(task, size, pairs_from=pairs_from, seed=seed)
    if seconds <= (SLOW_BUILD_SECONDS if limit is None else limit):
        return seconds
    count = f"all pairs of {pairs_from} trajectories" if pairs_from is not None else f"{size} pairs"
    about, took = f"{what} ({count} of task '{task.name}')", _duration(seconds)
    routes = ""
    if faster:
        dim = f" --task-dim {task.feature_dim}" if task.name in _variable_dim() else ""
        if pairs_from is not None:
            sizes = f" --pairs-from {pairs_from}" + (f" --size {size}" if size is not None else "")
            other = ""
        else:
            n = max(2, int((2 * size) ** 0.5) + 1)  # N (N - 1) / 2 >= K
            sizes = f" --size {size}"
            other = (
                f", or pass --pairs-from {n} (all pairs of {n} trajectories: {n} simulations, not {2 * size})"
            )
        routes = (
            f"faster: build it ahead with `torchpref pool --task {task.name}{dim}{sizes} --out DIR "
            f"--workers N` and pass --pool DIR{other}"
        )
    if refuse is not None and seconds > refuse:
        raise UsageError(
            f"building {about} would take about {took}; pass --yes to build it anyway"
            + (f", or {routes}" if routes else "")
        )
    note = f"note: building {about} will take about {took}, once"
    note += f"; {routes}" if routes else f" (cached in {directory}); --holdout 0 skips it"
    print(note, file=sys.stderr)
    return seconds


def _variable_dim():
    from torchpref import envs

    return envs.VARIABLE_DIM


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` (creating its folder): the one place a run's JSON is written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def save_result(out: str, text: str) -> Path | None:
    """Write the run to ``out``; if that fails, to the first fallback place that works.

    Returns:
        None when ``out`` was written, else the fallback path (the run is printed on stdout if
        even the fallbacks fail, so it is never lost).
    """
    try:
        write_text(out, text)
        return None
    except OSError as err:
        reason = err.strerror or str(err) or type(err).__name__
    for place in preflight.fallback_path():
        try:
            write_text(place, text)
        except OSError:
            continue
        print(f"error: could not write --out {out} ({reason}); the run is saved in {place}", file=sys.stderr)
        return place
    print(
        f"error: could not write --out {out} ({reason}) nor a fallback file; the run follows", file=sys.stderr
    )
    print(text)
    return Path("-")


def workers(args) -> int:
    """Scoring threads: ``--threads``, or every CPU this process may use."""
    return args.threads if args.threads is not None else preflight.cpu_count()


def execute(args) -> int:
    """Run the learning loop ``args`` describe; write JSON (``--out``) or print a table."""
    if args.threads is not None:
        preflight.check_threads(args.threads)
    from .names import default_batch_size

    saved_run = None
    if args.resume:
        args, saved_run = _resume_arguments(args)

    batch_size = args.batch_size if args.batch_size is not None else default_batch_size(args.method)
    _check_arguments(args, batch_size)

    import torch

    from torchpref import experiment
    from torchpref.callbacks import ProgressCallback, TensorBoardCallback
    from torchpref.learner import NONBATCH
    from torchpref.pool import no_task_message
    from torchpref.users import USERS

    device = preflight.check_device(args.device)
    torch.set_num_threads(1)  # simulation and small ops; scoring runs on `workers` threads
    USERS.get(args.user)

    opened = _resolve_pool(args, device)
    pool, task, where = opened.pool, opened.task, opened.place
    if batch_size <= len(pool):
        _check_queries_fit(args, len(pool), where)
    d = pool.dim
    if task is None and args.method == NONBATCH:
        raise UsageError(no_task_message(pool.manifest, "synthesise queries (--method nonbatch)"))
    if args.w_true is not None and len(args.w_true) != d:
        owner = f"task '{task.name}'" if task is not None else f"the pool in {args.pool}"
        raise UsageError(f"--w-true has {len(args.w_true)} entries but {owner} has {d} features")
    if args.features == "learned":
        _check_learned(args, task)
    if args.holdout and saved_run is None and task is None:
        print(
            f"note: no holdout accuracy: the pool in {args.pool} has no task to simulate held-out pairs",
            file=sys.stderr,
        )
    settings = _settings(args)
    user = experiment.make_user(settings, pool)
    if args.user_agreement is not None:  # the rationality that agrees this often over this pool
        args.user_beta = settings["user_beta"] = user.beta
    callbacks = []
    if not args.quiet:
        callbacks.append(ProgressCallback(args.queries, desc=f"{args.method}"))
    if args.logdir:
        callbacks.append(
            TensorBoardCallback(args.logdir, list(task.feature_names if task else pool.spec["feature_names"]))
        )
    if args.save:
        saver = _save_callback(
            args.save, {"args": {k: v for k, v in vars(args).items() if k not in ("command", "func")}}
        )
        callbacks.append(saver)
    collected = _collector()  # the batches so far, written if the run is interrupted
    callbacks.append(collected)
    saved = None
    if saved_run is not None:  # the saved learner, built once (not a fresh one first)
        saved = _load_saved_run(args, pool, device, task, callbacks, user)

    def holdout_note(task, size, seed, _):
        warn_slow_build(task, size, seed, what="the holdout", limit=5.0)

    run = experiment.set_up(
        settings,
        opened,
        callbacks=callbacks,
        device=device,
        workers=workers(args),
        progress=not args.quiet,
        saved=saved,
        user=user,
        before_build=holdout_note,
    )
    if args.save:
        saver.user, saver.records = run.user, list(run.previous)
    try:
        records = run.run()
    except KeyboardInterrupt:  # Ctrl-C: keep the batches done so far, then exit with 130
        _write_interrupted(args, run.previous + collected.records, time.perf_counter() - run.started)
        raise
    seconds = run.seconds
    result = run.result(records)
    what = f"task '{task.name}'" if task is not None else pool.manifest.get("source")
    print(f"pool: {len(pool)} pairs of {what}, {where}", file=sys.stderr)
    status = 0
    if not (args.out and args.quiet):  # without --out the table is the result
        print(summary_table(records))
    if args.out:
        if save_result(args.out, json.dumps(result, indent=1)) is None:
            print(f"wrote {args.out}")
        else:
            status = 2
    print(
        f"{args.method}: {records[-1].queries} queries in {seconds:.1f} s"
        + (f", final alignment {records[-1].alignment:.3f}" if records[-1].alignment is not None else "")
    )
    return status


def _settings(args) -> dict:
    """The library's settings of a run (:func:`torchpref.experiment.run_settings`) from the flags."""
    from torchpref.experiment import run_settings

    return run_settings(**{k: v for k, v in vars(args).items() if k not in ("command", "func")})


def _collector():
    """A callback that keeps every batch record, for the partial run of an interrupted ``run``."""
    from torchpref.callbacks import Callback

    class Collect(Callback):
        def __init__(self):
            self.records = []

        def on_batch(self, record) -> None:
            self.records.append(record)

    return Collect()


def _write_interrupted(args, records, seconds: float) -> None:
    """Write the batches done before Ctrl-C as a run JSON (``--out``, else a fallback file)."""
    config = {k: v for k, v in vars(args).items() if k not in ("command", "func")}
    result = {"config": config, "interrupted": True, "run_seconds": seconds,
              "batches": [r.to_json() for r in records]}  # fmt: skip
    done = f"{records[-1].queries} queries" if records else "no batch"
    resume = f"; continue it with --resume {args.save}" if args.save and records else ""
    text = json.dumps(result, indent=1)
    if args.out:
        place = save_result(args.out, text)
        where = args.out if place is None else place
    else:
        where = next((f for f in preflight.fallback_path() if _try_write(f, text)), None)
    if where is None:
        print(f"interrupted after {done}; the partial run could not be written", file=sys.stderr)
    else:
        print(f"interrupted after {done}; the partial run is in {where}{resume}", file=sys.stderr)


def _try_write(path: Path, text: str) -> bool:
    try:
        write_text(path, text)
    except OSError:
        return False
    return True


def _check_learned(args, task) -> None:
    """``--features learned`` against the other flags and the pool."""
    from .names import NONBATCH

    if args.method == NONBATCH:
        raise UsageError("--features learned chooses from the pool; --method nonbatch is not supported")
    if task is None:
        raise UsageError("--features learned re-simulates trajectories; give a pool built from a task")
    for flag, value in (("--ensemble", args.ensemble), ("--feature-dim", args.feature_dim)):
        if value < 1:
            raise UsageError(f"{flag} must be at least 1, got {value}")


def _learned_holdout(args, pool, task):
    """``--holdout`` independent pairs of trajectories for a learned-features run (or None)."""
    from torchpref.experiment import learned_holdout

    return learned_holdout(vars(args), pool, task)


def summary_table(records) -> str:
    """One line per batch: queries, alignment, holdout accuracy, timings (and inferred beta)."""
    inferred = any(r.beta_mean is not None for r in records)
    rows = ["queries  alignment  holdout  sample_s  select_s" + "  beta (90% interval)" * inferred]
    for r in records:
        align = f"{r.alignment:9.3f}" if r.alignment is not None else "        -"
        hold = f"{r.holdout_accuracy:7.3f}" if r.holdout_accuracy is not None else "      -"
        row = f"{r.queries:7d}  {align}  {hold}  {r.sample_seconds:8.3f}  {r.select_seconds:8.3f}"
        if inferred and r.beta_mean is not None:
            low, high = r.beta_interval
            row += f"  {r.beta_mean:.3g} ({low:.3g} to {high:.3g})"
        rows.append(row)
    return "\n".join(rows)


def _check_person_model(args) -> None:
    """``--beta``, ``--beta-prior``, ``--prior`` and ``--user-agreement`` fit together."""
    if args.beta_prior is not None:
        if len(args.beta_prior) != 2 or not all(math.isfinite(v) and v > 0 for v in args.beta_prior):
            raise UsageError(
                "--beta-prior takes two positive numbers MEDIAN,SIGMA, got "
                + ",".join(map(str, args.beta_prior))
            )
        if args.beta is not None:
            raise UsageError(
                "--beta-prior is the prior of an inferred rationality; it does not go with --beta"
            )
    if args.beta is None and args.prior in ("ball", "sphere") and args.beta_prior is not None:
        raise UsageError(f"--prior {args.prior} fixes the rationality; --beta-prior needs it inferred")
    if args.beta is not None and args.prior == "scaled":
        raise UsageError("--prior scaled infers the rationality; leave --beta out")
    if args.user_agreement is not None:
        if not 0.5 < args.user_agreement < 1:
            raise UsageError(f"--user-agreement must be in (0.5, 1), got {args.user_agreement}")
        if args.user != "softmax":
            raise UsageError(
                f"--user-agreement sets a softmax user's rationality, not a {args.user!r} user's"
            )
