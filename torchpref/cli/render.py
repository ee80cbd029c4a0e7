"""``torchpref render``: a pool query as a side-by-side clip (A | B)."""

from __future__ import annotations

from .common import UsageError

NAME = "render"


def add_parser(sub) -> None:
    """Add ``render`` and its options to the ``subparsers`` object ``sub``."""
    p = sub.add_parser(NAME, help="render a query as a side-by-side clip (A | B)")
    p.add_argument("--task", default=None, help="checked against the pool's task")
    p.add_argument("--pool", required=True)
    p.add_argument("--query", type=int, required=True, help="pool index of the query")
    p.add_argument("--out", required=True, help="clip.gif or clip.mp4")
    p.add_argument("--frames", type=int, default=60, help="at most this many frames")
    p.set_defaults(func=execute)


def execute(args) -> int:
    """Render query ``--query`` of ``--pool`` to ``--out``."""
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
