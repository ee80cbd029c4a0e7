"""The ``torchpref`` command line: thin wrappers that parse, build parts from registries and
call the library. Errors print as one line and exit with status 2."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

RUN_DEFAULTS = {"task": "lds", "task_dim": 4, "pool_size": 50_000, "pool_seed": 0}
METHODS = ["random", "greedy", "medoids", "boundary_medoids", "successive_elimination", "dpp", "nonbatch"]


class UsageError(ValueError):
    """A command-line mistake, reported as one line."""


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated list of numbers, got {text!r}"
        ) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchpref", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="learn a reward from a simulated user")
    run.add_argument("--task", default=None, help="task name (default lds)")
    run.add_argument("--task-dim", type=int, default=None, help="feature dimension (LDS only; default 4)")
    run.add_argument("--method", default="successive_elimination", help=f"one of: {', '.join(METHODS)}")
    run.add_argument("--objective", default="volume_removal", help="volume_removal or information_gain")
    run.add_argument("--likelihood", default="paper", help="the model's likelihood: paper or softmax")
    run.add_argument("--beta", type=float, default=1.0, help="the model's rationality")
    run.add_argument("--queries", type=int, default=100)
    run.add_argument("--batch-size", type=int, default=None, help="b (default 10; 1 for nonbatch)")
    run.add_argument("--prefilter", type=int, default=None, help="B, candidates for diversity (default 20 b)")
    run.add_argument("--scoring", default="exact", help="exact or two_stage")
    run.add_argument("--pool-size", type=int, default=None, help="K (default 50000)")
    run.add_argument("--pool-seed", type=int, default=None, help="pool seed (default 0)")
    run.add_argument(
        "--pool", default=None, help="a saved pool directory (its manifest sets task, size and seed)"
    )
    run.add_argument("--samples", type=int, default=1000, help="M posterior samples")
    run.add_argument(
        "--sampler",
        default="adaptive_metropolis",
        help="adaptive_metropolis, adaptive_metropolis_chain or nuts",
    )
    run.add_argument("--user", default="softmax", help="simulated user: softmax or oracle")
    run.add_argument("--user-beta", type=float, default=1.0)
    run.add_argument("--holdout", type=int, default=1000, help="held-out pairs for accuracy (0: off)")
    run.add_argument(
        "--w-true",
        type=_floats,
        default=None,
        metavar="W",
        help="true weights, e.g. --w-true=-0.3,0.5,0.2,0.1 (default: uniform on the sphere)",
    )
    run.add_argument("--allow-repeats", action="store_true", help="allow asking a query again")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--device", default="cpu")
    run.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    run.add_argument("--logdir", default=None, help="write TensorBoard events here")
    run.add_argument("--out", default=None, help="write the run as JSON here")
    run.add_argument("--quiet", action="store_true", help="no progress bar")

    pool = sub.add_parser("pool", help="build a query pool on disk")
    pool.add_argument("--task", required=True)
    pool.add_argument("--task-dim", type=int, default=None)
    pool.add_argument("--size", type=int, default=None, help="K pairs (with --pairs-from: a subsample)")
    pool.add_argument("--seed", type=int, default=0, help="the pool seed")
    pool.add_argument("--out", required=True, help="pool directory")
    pool.add_argument("--workers", type=int, default=1)
    pool.add_argument("--pairs-from", type=int, default=None, help="all pairs of N simulated trajectories")
    pool.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="pairs per chunk (default: 10000 for torch tasks, 500 for simulators)",
    )
    pool.add_argument("--backend", default="process", help="process (local) or ray")

    render = sub.add_parser("render", help="render a query as a side-by-side clip (A | B)")
    render.add_argument("--task", default=None, help="checked against the pool's task")
    render.add_argument("--pool", required=True)
    render.add_argument("--query", type=int, required=True, help="pool index of the query")
    render.add_argument("--out", required=True, help="clip.gif or clip.mp4")
    render.add_argument("--frames", type=int, default=60, help="at most this many frames")

    opt = sub.add_parser("optimize", help="the behaviour that maximises a reward w . phi")
    opt.add_argument("--task", required=True)
    opt.add_argument("--task-dim", type=int, default=None)
    opt.add_argument("--w", type=_floats, required=True, help="reward weights, e.g. --w=0.5,-0.2,...")
    opt.add_argument("--state", type=_floats, default=None, help="initial state (default: the nominal one)")
    opt.add_argument("--pool", default=None, help="a pool whose sides seed black-box search")
    opt.add_argument("--out", default=None, help="render the behaviour to this clip")
    opt.add_argument("--seed", type=int, default=0)
    return parser


def make_task(name: str, task_dim: int | None):
    from torchpref import envs

    envs.TASKS.get(name)
    options = {}
    if task_dim is not None:
        if name not in envs.VARIABLE_DIM:
            raise UsageError(
                f"--task-dim applies only to tasks of variable dimension ({', '.join(envs.VARIABLE_DIM)}); "
                f"'{name}' has a fixed feature dimension"
            )
        options[envs.VARIABLE_DIM[name]] = task_dim
    elif name in envs.VARIABLE_DIM:
        options[envs.VARIABLE_DIM[name]] = RUN_DEFAULTS["task_dim"]
    return envs.make(name, **options)


def _git_rev() -> str | None:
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


def _resolve_pool(args, device):
    """The run's pool: a saved one (``--pool``) or the cached one for task, size and seed."""
    from torchpref.pool import QueryPool, cached_pool

    if args.pool:
        pool = QueryPool.load(args.pool, device=device)
        m = pool.manifest
        given = {"task": args.task, "pool_size": args.pool_size, "pool_seed": args.pool_seed}
        saved = {"task": m["task"], "pool_size": m["size"], "pool_seed": m["seed"]}
        for key, value in given.items():
            if value is not None and value != saved[key]:
                raise UsageError(
                    f"--{key.replace('_', '-')} {value} conflicts with the pool in {args.pool} "
                    f"(built with {saved[key]})"
                )
        if args.task_dim is not None and m["options"].get("dim") != args.task_dim:
            raise UsageError(
                f"--task-dim {args.task_dim} conflicts with the pool in {args.pool} "
                f"(built with {m['options']})"
            )
        return pool, pool.make_task(), f"loaded from {args.pool}", 0.0
    task = make_task(args.task or RUN_DEFAULTS["task"], args.task_dim)
    size = args.pool_size if args.pool_size is not None else RUN_DEFAULTS["pool_size"]
    seed = args.pool_seed if args.pool_seed is not None else RUN_DEFAULTS["pool_seed"]
    start = time.perf_counter()
    pool, directory, was_cached = cached_pool(task, size, seed, device=device, progress=not args.quiet)
    return pool, task, f"{'cached' if was_cached else 'built'} in {directory}", time.perf_counter() - start


def cmd_run(args) -> int:
    import torch

    from torchpref.callbacks import ProgressCallback, TensorBoardCallback
    from torchpref.learner import ActiveLearner, derive_seed
    from torchpref.pool import cached_pool, versions
    from torchpref.users import SimulatedUser, random_w_true

    if args.threads < 1:
        raise UsageError(f"--threads must be positive, got {args.threads}")
    torch.set_num_threads(args.threads)
    if args.method not in METHODS:
        raise UsageError(f"unknown method '{args.method}'; known: {', '.join(sorted(METHODS))}")
    batch_size = args.batch_size if args.batch_size is not None else (1 if args.method == "nonbatch" else 10)
    for name in ("queries", "samples"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name} must be positive, got {getattr(args, name)}")
    if batch_size < 1:
        raise UsageError(f"--batch-size must be positive, got {batch_size}")
    if args.queries % batch_size:
        raise UsageError(f"--queries {args.queries} is not a multiple of --batch-size {batch_size}")
    if args.holdout < 0:
        raise UsageError(f"--holdout must be 0 or positive, got {args.holdout}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"--device {args.device} asked for, but CUDA is not available here")
    from torchpref.users import USERS

    USERS.get(args.user)

    pool, task, where, pool_seconds = _resolve_pool(args, args.device)
    d = pool.dim
    if args.w_true is not None:
        if len(args.w_true) != d:
            raise UsageError(
                f"--w-true has {len(args.w_true)} entries but task '{task.name}' has {d} features"
            )
        w_true = torch.tensor(args.w_true, dtype=torch.float32)
    else:
        w_true = random_w_true(d, args.seed)
    user = SimulatedUser(w_true, kind=args.user, beta=args.user_beta, seed=derive_seed(args.seed, "user"))
    holdout = None
    if args.holdout and w_true is not None:
        # independent pairs, not in the pool, from their own seed (cached: simulators are slow)
        hseed = derive_seed(pool.manifest["seed"], "holdout") % (2**31)
        holdout = cached_pool(task, args.holdout, hseed, progress=not args.quiet)[0].psi
    callbacks = []
    if not args.quiet:
        callbacks.append(ProgressCallback(args.queries, desc=f"{args.method}"))
    if args.logdir:
        callbacks.append(TensorBoardCallback(args.logdir, list(task.feature_names)))
    learner = ActiveLearner(
        pool,
        method=args.method,
        objective=args.objective,
        likelihood=args.likelihood,
        beta=args.beta,
        batch_size=batch_size,
        prefilter=args.prefilter,
        num_samples=args.samples,
        sampler=args.sampler,
        scoring=args.scoring,
        allow_repeats=args.allow_repeats,
        w_true=user.w_true,
        holdout=holdout,
        callbacks=callbacks,
        seed=args.seed,
        device=args.device,
        task=task,
    )
    start = time.perf_counter()
    records = learner.run(user, args.queries)
    seconds = time.perf_counter() - start
    config = {k: v for k, v in vars(args).items() if k not in ("command",)}
    config.update(
        task=task.name,
        task_options=task.options,
        batch_size=batch_size,
        pool_size=len(pool),
        pool_seed=pool.manifest["seed"],
        pool_dir=where,
        versions=versions(),
        threads=torch.get_num_threads(),
        git=_git_rev(),
    )
    result = {
        "config": config,
        "w_true": user.w_true.tolist(),
        "pool_seconds": pool_seconds,
        "run_seconds": seconds,
        "batches": [r.to_json() for r in records],
    }
    print(f"pool: {len(pool)} pairs of task '{task.name}', {where}", file=sys.stderr)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))
        print(f"wrote {args.out}")
    else:
        print(summary_table(records))
    print(
        f"{args.method}: {records[-1].queries} queries in {seconds:.1f} s"
        + (f", final alignment {records[-1].alignment:.3f}" if records[-1].alignment is not None else "")
    )
    return 0


def summary_table(records) -> str:
    rows = ["queries  alignment  holdout  sample_s  select_s"]
    for r in records:
        align = f"{r.alignment:9.3f}" if r.alignment is not None else "        -"
        hold = f"{r.holdout_accuracy:7.3f}" if r.holdout_accuracy is not None else "      -"
        rows.append(f"{r.queries:7d}  {align}  {hold}  {r.sample_seconds:8.3f}  {r.select_seconds:8.3f}")
    return "\n".join(rows)


def cmd_pool(args) -> int:
    from torchpref.pool import QueryPool

    task = make_task(args.task, args.task_dim)
    if args.size is None and args.pairs_from is None:
        raise UsageError("give --size (independent pairs) or --pairs-from (all pairs of N trajectories)")
    start = time.perf_counter()
    pool = QueryPool.build(
        task,
        args.out,
        args.size,
        args.seed,
        pairs_from=args.pairs_from,
        chunk_size=args.chunk_size,
        workers=args.workers,
        backend=args.backend,
        progress=True,
    )
    seconds = time.perf_counter() - start
    print(
        json.dumps(
            {
                "pool": args.out,
                "task": task.name,
                "pairs": len(pool),
                "seconds": round(seconds, 3),
                "kind": pool.manifest["kind"],
                "workers": args.workers,
                "backend": args.backend,
            }
        )
    )
    return 0


def cmd_render(args) -> int:
    from torchpref.envs.render import side_by_side, write_clip
    from torchpref.pool import QueryPool

    pool = QueryPool.load(args.pool)
    if args.task is not None and args.task != pool.task_name:
        raise UsageError(
            f"--task {args.task} conflicts with the pool in {args.pool} (task '{pool.task_name}')"
        )
    if not 0 <= args.query < len(pool):
        raise UsageError(f"--query {args.query} is outside the pool (0 to {len(pool) - 1})")
    task = pool.make_task()
    a, b = pool.inputs[args.query].double()
    frames = side_by_side(task.render(a, max_frames=args.frames), task.render(b, max_frames=args.frames))
    write_clip(frames, args.out)
    print(f"wrote {args.out} ({len(frames)} frames)")
    return 0


def cmd_optimize(args) -> int:
    import torch

    from torchpref.optim import optimal_behaviour
    from torchpref.pool import QueryPool

    task = make_task(args.task, args.task_dim)
    pool = QueryPool.load(args.pool, spec=task.spec()) if args.pool else None
    state = None if args.state is None else torch.tensor(args.state, dtype=torch.float64)
    result = optimal_behaviour(
        task,
        torch.tensor(args.w, dtype=torch.float64),
        state=state,
        pool=pool,
        generator=torch.Generator().manual_seed(args.seed),
    )
    feats = ", ".join(f"{n}={v:.4f}" for n, v in zip(task.feature_names, result.features.tolist()))
    print(f"reward {result.reward:.4f} ({result.method}, {result.seconds:.2f} s)\nfeatures: {feats}")
    print("inputs: " + ",".join(f"{v:.4f}" for v in result.inputs.tolist()))
    if args.out:
        from torchpref.envs.render import write_clip

        frames = task.render(result.inputs.double())
        write_clip(frames, args.out)
        print(f"wrote {args.out} ({len(frames)} frames)")
    return 0


COMMANDS = {"run": cmd_run, "pool": cmd_pool, "render": cmd_render, "optimize": cmd_optimize}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (ValueError, TypeError, FileNotFoundError, ImportError, NotImplementedError) as err:
        message = str(err).splitlines()[0] if str(err) else type(err).__name__
        print(f"error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
