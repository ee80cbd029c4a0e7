"""``torchpref optimize``: the behaviour that maximises a reward ``w . phi``."""

from __future__ import annotations

from .common import UsageError, floats, make_task

NAME = "optimize"


def add_parser(sub) -> None:
    """Add ``optimize`` and its options to the ``subparsers`` object ``sub``."""
    p = sub.add_parser(NAME, help="the behaviour that maximises a reward w . phi")
    p.add_argument("--task", required=True, help="task name or module:factory path")
    p.add_argument("--task-dim", type=int, default=None, help="feature dimension (lds; default 4)")
    p.add_argument("--w", type=floats, required=True, help="reward weights, e.g. --w=0.5,-0.2,...")
    p.add_argument("--state", type=floats, default=None, help="initial state (default: the nominal one)")
    p.add_argument("--pool", default=None, help="a pool whose sides seed black-box search")
    p.add_argument("--out", default=None, help="render the behaviour to this clip")
    p.add_argument("--seed", type=int, default=0, help="seed of the search's random starts")
    p.set_defaults(func=execute)


def execute(args) -> int:
    """Optimise the behaviour for ``--w`` and print its reward, features and inputs."""
    import torch

    from torchpref.behaviour import optimal_behaviour
    from torchpref.envs.mujoco_util import ensure_gl_backend

    if args.out:
        ensure_gl_backend()  # headless MuJoCo for any task, also one imported from a module:factory path
    from torchpref.pool import QueryPool

    task = make_task(args.task, args.task_dim)
    if args.pool:
        from torchpref.pool import no_task_message, read_manifest

        manifest = read_manifest(args.pool)
        if manifest.get("task") is None:
            raise UsageError(
                f"--pool {args.pool}: "
                + no_task_message(manifest, "seed the search for a behaviour of a task")
            )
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
