"""``torchpref run``'s checks of its flags, in flag words, before any work (most before torch loads).

Counts, seeds, weights, output places and memory are checked here; the rules of the learner's
configuration are the learner spec's, reworded in flags.
"""

from __future__ import annotations

import math

from . import preflight
from .common import RUN_DEFAULTS, UsageError


def check_arguments(args, batch_size: int) -> None:
    """Checks that need neither torch nor the task: counts, seeds, weights, output places."""
    from torchpref.experiment import pool_size_of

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
    check_person_model(args)
    if args.objective == "information_gain" and args.likelihood == "paper":
        raise UsageError(
            "--objective information_gain needs the softmax likelihood (the paper's one does not "
            "sum to 1 over the answers); use --likelihood softmax or leave --likelihood out"
        )
    check_weak(args)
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


def check_weak(args) -> None:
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


def check_learned(args, task) -> None:
    """``--features learned`` against the other flags and the pool."""
    from .names import NONBATCH

    if args.method == NONBATCH:
        raise UsageError("--features learned chooses from the pool; --method nonbatch is not supported")
    if task is None:
        raise UsageError("--features learned re-simulates trajectories; give a pool built from a task")
    for flag, value in (("--ensemble", args.ensemble), ("--feature-dim", args.feature_dim)):
        if value < 1:
            raise UsageError(f"{flag} must be at least 1, got {value}")


def check_person_model(args) -> None:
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


def workers(args) -> int:
    """Scoring threads: ``--threads``, or every CPU this process may use."""
    return args.threads if args.threads is not None else preflight.cpu_count()


def settings_of(args) -> dict:
    """The library's settings of a run (:func:`torchpref.experiment.run_settings`) from the flags."""
    from torchpref.experiment import run_settings

    return run_settings(**{k: v for k, v in vars(args).items() if k not in ("command", "func")})
