"""``torchpref run``: learn a reward from a simulated user.

The subcommand in small rooms, each with one job:

- :mod:`~torchpref.cli.run_flags`: every flag, its default and help, and ``--help``'s sections;
- :mod:`~torchpref.cli.run_checks`: the flags checked before any work, in flag words;
- :mod:`~torchpref.cli.run_pool`: the pool (``--pool DIR`` or the cached one), memory, slow builds;
- :mod:`~torchpref.cli.run_resume`: ``--save`` and ``--resume``;
- :mod:`~torchpref.cli.run_output`: the table, the run JSON and the partial run of an interrupt;
- here: the parser and :func:`execute`, which runs :mod:`torchpref.experiment` with them.
"""

from __future__ import annotations

import json
import sys
import time

from . import preflight, run_pool
from .common import UsageError
from .run_checks import check_arguments, check_pool, check_queries_fit, settings_of, workers
from .run_flags import add_flags
from .run_output import collector, save_result, summary_table, write_interrupted
from .run_resume import load_saved_run, resume_arguments, save_callback

NAME = "run"


def add_parser(sub) -> None:
    """Add ``run`` and its options (:func:`~torchpref.cli.run_flags.add_flags`) to the subparsers ``sub``."""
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
    add_flags(run)
    run.set_defaults(func=execute)


def execute(args) -> int:
    """Run the learning loop ``args`` describe; write JSON (``--out``) or print a table."""
    if args.threads is not None:
        preflight.check_threads(args.threads)
    from .names import default_batch_size

    saved_run = None
    if args.resume:
        args, saved_run = resume_arguments(args)

    batch_size = args.batch_size if args.batch_size is not None else default_batch_size(args.method)
    check_arguments(args, batch_size)

    import torch

    from torchpref import experiment
    from torchpref.callbacks import ProgressCallback, TensorBoardCallback
    from torchpref.learner import NONBATCH
    from torchpref.pool import no_task_message
    from torchpref.users import USERS

    device = preflight.check_device(args.device)
    torch.set_num_threads(1)  # simulation and small ops; scoring runs on `workers` threads
    USERS.get(args.user)

    opened = run_pool.resolve_pool(args, device)
    pool, task, where = opened.pool, opened.task, opened.place
    if batch_size <= len(pool):
        check_queries_fit(args, len(pool), where)
    d = pool.dim
    if task is None and args.method == NONBATCH:
        raise UsageError(no_task_message(pool.manifest, "synthesise queries (--method nonbatch)"))
    if args.w_true is not None and len(args.w_true) != d and not args.true_features:  # else: make_user checks
        owner = f"task '{task.name}'" if task is not None else f"the pool in {args.pool}"
        raise UsageError(f"--w-true has {len(args.w_true)} entries but {owner} has {d} features")
    check_pool(args, task)
    if args.holdout and saved_run is None and task is None:
        print(
            f"note: no holdout accuracy: the pool in {args.pool} has no task to simulate held-out pairs",
            file=sys.stderr,
        )
    settings = settings_of(args)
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
        flags = {k: v for k, v in vars(args).items() if k not in ("command", "func")}
        saver = save_callback(args.save, {"args": experiment.recorded(flags)})  # as the run JSON's config
        callbacks.append(saver)
    collected = collector()  # the batches so far, written if the run is interrupted
    callbacks.append(collected)
    saved = None
    if saved_run is not None:  # the saved learner, built once (not a fresh one first)
        saved = load_saved_run(args, pool, device, task, callbacks, user)

    def holdout_note(task, size, seed, _):
        run_pool.warn_slow_build(task, size, seed, what="the holdout", limit=5.0)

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
        write_interrupted(args, run.previous + collected.records, time.perf_counter() - run.started)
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
