"""``torchpref render``: a pool query as a side-by-side clip (A | B)."""

from __future__ import annotations

from .common import UsageError

NAME = "render"


def add_parser(sub) -> None:
    """Add ``render`` and its options to the ``subparsers`` object ``sub``."""
    p = sub.add_parser(NAME, help="render a query as a side-by-side clip (A | B)")
    p.add_argument(
        "--task",
        default=None,
        help="checked against the pool's task; required for a module:factory task (it is imported)",
    )
    p.add_argument("--pool", required=True, help="the pool folder whose query to render")
    p.add_argument("--query", type=int, required=True, help="pool index of the query")
    p.add_argument("--out", required=True, help="clip.gif or clip.mp4")
    p.add_argument("--frames", type=int, default=60, help="at most this many frames")
    p.set_defaults(func=execute)


def _pool_task(args, pool):
    """The pool's task: by its registry name, or imported from the ``--task`` path the user gave."""
    import json

    from torchpref import envs

    from .common import make_task

    if not envs.is_import_path(pool.task_name):
        return pool.make_task()
    if args.task is None:
        raise UsageError(
            f"the pool in {args.pool} was built for the task '{pool.task_name}', imported from code; "
            f"pass --task {pool.task_name} to render it (a pool's manifest never makes torchpref import code)"
        )
    task = make_task(args.task, None)
    if json.loads(json.dumps(task.spec())) != pool.spec:
        raise UsageError(
            f"--task {args.task} now gives a different task than the one the pool in {args.pool} was "
            "built for (its options, features or features_version changed); rebuild the pool"
        )
    return task


def execute(args) -> int:
    """Render query ``--query`` of ``--pool`` to ``--out``."""
    from torchpref.envs.mujoco_util import ensure_gl_backend

    ensure_gl_backend()  # headless MuJoCo for any task, also one imported from a module:factory path
    from torchpref.envs.render import side_by_side, write_clip
    from torchpref.pool import QueryPool

    pool = QueryPool.load(args.pool)
    if not pool.has_task:
        from torchpref.pool import no_task_message

        raise UsageError(no_task_message(pool.manifest, "render a query (render needs a task to replay it)"))
    if args.task is not None and args.task != pool.task_name:
        raise UsageError(
            f"--task {args.task} conflicts with the pool in {args.pool} (task '{pool.task_name}')"
        )
    if not 0 <= args.query < len(pool):
        raise UsageError(f"--query {args.query} is outside the pool (0 to {len(pool) - 1})")
    task = _pool_task(args, pool)
    a, b = pool.inputs[args.query].double()
    frames = side_by_side(task.render(a, max_frames=args.frames), task.render(b, max_frames=args.frames))
    write_clip(frames, args.out)
    print(f"wrote {args.out} ({len(frames)} frames)")
    return 0
