"""``torchpref run``'s checks of its flags, in flag words, before any work (most before torch loads).

Counts, seeds, weights, output places, the simulated user and memory are checked here. The
learner's options are checked by its spec (:class:`torchpref.spec.LearnerSpec`, where each
rule is stated), whose errors :func:`learner_spec` rewords in flags.
"""

from __future__ import annotations

from . import preflight
from .common import RUN_DEFAULTS, UsageError, reworded


def learner_spec(args):
    """The run's :class:`~torchpref.spec.LearnerSpec` from its flags; a rule it breaks, in flags.

    Raises:
        UsageError: the spec's error, worded in flags (``--objective`` for ``objective=``).
    """
    from torchpref.experiment import learner_spec as spec_of
    from torchpref.spec import SpecError

    try:
        return spec_of(vars(args))
    except SpecError as err:
        raise reworded(err, args) from None


def check_arguments(args, batch_size: int) -> None:
    """Checks that need neither torch nor the task: counts, seeds, weights, output places."""
    from torchpref.experiment import pool_size_of

    if args.queries < 1:
        raise UsageError(f"--queries must be positive, got {args.queries}")
    learner_spec(args)  # every rule of the learner's options (--batch-size positive among them)
    if args.queries % batch_size:
        raise UsageError(f"--queries {args.queries} is not a multiple of --batch-size {batch_size}")
    if args.holdout < 0:
        raise UsageError(f"--holdout must be 0 or positive, got {args.holdout}")
    preflight.check_int(args.task_dim, "--task-dim")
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
    preflight.check_positive_float(args.user_beta, "--user-beta")
    check_user(args)
    if args.pool is None:
        size = pool_size_of(vars(args))
        if size >= batch_size:
            check_queries_fit(args, size, f"--pool-size {size}")
        # lower bounds (no task yet: at least one feature), so absurd sizes fail before torch loads
        d, default = args.task_dim or 1, RUN_DEFAULTS["task_dim"]
        needs_at = lambda z, d: needs(args, size, z, d)  # noqa: E731
        preflight.check_memory_by_dims(needs_at, (0, d), (0, default), args.task_dim, "this run", floor=True)
    if args.out:
        preflight.check_writable(args.out, "--out")
    if args.save:
        preflight.check_writable(args.save, "--save")
    if args.logdir:
        preflight.check_writable(args.logdir, "--logdir", directory=True)


def check_user(args) -> None:
    """The simulated user against the learner's flags; ``--weak`` makes it a weak user.

    ``--weak`` asks for tie answers from both sides: the learner's likelihood (its spec's rules)
    and a user who gives them.
    """
    if args.weak:
        if args.user not in ("softmax", "weak"):
            raise UsageError(f"--weak simulates a weak-preference user; leave --user {args.user} out")
        args.likelihood, args.user = "weak", "weak"
    elif args.user == "weak":
        raise UsageError("--user weak answers 'about the same' (0), which needs --weak; add --weak")
    if args.user_agreement is not None:
        if not 0.5 < args.user_agreement < 1:
            raise UsageError(f"--user-agreement must be in (0.5, 1), got {args.user_agreement}")
        if args.user != "softmax":
            raise UsageError(
                f"--user-agreement sets a softmax user's rationality, not a {args.user!r} user's"
            )


def check_queries_fit(args, size: int, pool: str) -> None:
    """Without repeats, a run asks each pool query at most once (the holdout is separate)."""
    from .names import NONBATCH

    if args.allow_repeats or args.method == NONBATCH or args.queries <= size:
        return
    raise UsageError(
        f"--queries {args.queries} is more than the {size} queries the pool holds ({pool}); "
        "lower --queries, build a bigger pool, or pass --allow-repeats"
    )


def needs(args, size: int, input_dim: int, feature_dim: int, pool_flag: tuple[str, str] | None = None):
    """Memory the run's parts need: ``flag -> (value, bytes)``."""
    flag, value = pool_flag or ("--pool-size", str(size))
    needs = {flag: (value, preflight.pool_bytes(input_dim, feature_dim, size))}
    if args.holdout:
        needs["--holdout"] = (str(args.holdout), preflight.pool_bytes(input_dim, feature_dim, args.holdout))
    samples = preflight.samples_bytes(args.samples, feature_dim, workers(args))
    needs["--samples"] = (str(args.samples), samples)
    return needs


def check_task_memory(args, task, size: int, pool_flag: tuple[str, str] | None = None) -> None:
    """The memory check with the task's real dimensions; names --task-dim where it is the cause."""
    z, d = task.input_dim, task.feature_dim
    default = RUN_DEFAULTS["task_dim"]
    preflight.check_memory_by_dims(
        lambda z, d: needs(args, size, z, d, pool_flag),
        (z, d),
        (max(z - (d - default), 0), default),
        args.task_dim,
        "this run",
    )


def check_pool(args, task) -> None:
    """The learner's spec against the pool (learned features need a task), in flags."""
    from torchpref.spec import SpecError

    try:
        learner_spec(args).check_pool(task is not None)
    except SpecError as err:
        raise reworded(err, args) from None


def workers(args) -> int:
    """Scoring threads: ``--threads``, or every CPU this process may use."""
    return args.threads if args.threads is not None else preflight.cpu_count()


def settings_of(args) -> dict:
    """The library's settings of a run (:func:`torchpref.experiment.run_settings`) from the flags."""
    from torchpref.experiment import run_settings

    return run_settings(**{k: v for k, v in vars(args).items() if k not in ("command", "func")})
