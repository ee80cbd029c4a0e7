"""``torchpref study``: run a preference study with people, in a browser or a terminal."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .common import UsageError, group_options, registry_choice, reworded

NAME = "study"


CREATE_GROUPS = {  # study create --help's sections: dests in order
    "task and pool": ["task", "pool"],
    "the learner": ["method", "queries", "batch_size", "weak", "delta", "seed", "objective", "likelihood",
                    "beta", "samples", "prefilter", "population", "sampler", "prior", "workers", "features",
                    "ensemble", "feature_net", "feature_dim", "pretrain", "feature_net_options",
                    "disagreement", "bayesian_head", "train", "sampler_options", "selector_options"],
    "what participants see": ["repeats", "frames", "fps", "no_clips", "public_url", "instructions"],
    "output": ["quiet", "debug"],
}  # fmt: skip


def add_parser(sub) -> None:
    """Add ``study`` and its subcommands to the ``subparsers`` object ``sub``."""
    from .names import FEATURE_NETS, FEATURES, NOISE_MODELS, NONBATCH, OBJECTIVES, PRIORS, SAMPLERS, SELECTORS
    from .names import learner_defaults as _learner_defaults
    from .run_flags import add_component_flags, add_learned_flags

    learner = _learner_defaults()
    study = sub.add_parser(NAME, help="run a preference study with people (browser or terminal)")
    commands = study.add_subparsers(
        dest="study_command",
        required=True,
        parser_class=type(study),
        metavar="COMMAND",
        help="create, add-participant, serve, status, revoke, export, report or terminal",
    )

    create = commands.add_parser(
        "create",
        help="make a study folder from a pool: config, clips, database",
        description="Make a study folder from a pool: its configuration, a clip of every trajectory and "
        "the answer database. Participants then get links (add-participant) and answer in a browser (serve).",
        epilog="Letters: N queries per participant, b queries per batch, B candidates a diversity method "
        "keeps before choosing its batch, M posterior samples.",
    )
    create.add_argument("dir", help="the study folder to create")
    create.add_argument("--task", required=True, help="the pool's task (checked against the pool)")
    create.add_argument("--pool", required=True, help="a pool folder (best built with --pairs-from N)")
    create.add_argument(
        "--method",
        default=learner["selector"],
        type=registry_choice([*SELECTORS.names(), NONBATCH], "method"),
        help=f"batch method: {', '.join(SELECTORS.names())} (default %(default)s)",
    )
    create.add_argument(
        "--queries", type=int, default=20, help="N, queries per participant (default %(default)s)"
    )
    create.add_argument("--batch-size", type=int, default=5, help="b (default %(default)s)")
    create.add_argument(
        "--weak",
        action="store_true",
        help='allow "about the same" answers (the tie noise model with information gain)',
    )
    create.add_argument("--delta", type=float, default=1.0, help="the tie model's threshold (with --weak)")
    create.add_argument(
        "--features",
        choices=FEATURES,
        default="task",
        help="learn over the pool's features (task, the default), learned ones (an ensemble of nets) "
        "or residual ones (the task's, standardised, plus a small learned part)",
    )
    create.add_argument("--ensemble", type=int, default=3, help="E, learned feature maps (default 3)")
    create.add_argument("--feature-net", choices=FEATURE_NETS.names(), default="mlp", help="the learned net")
    create.add_argument(
        "--feature-dim", type=int, default=None, help="d of each learned feature map (default: the kind's)"
    )
    create.add_argument(
        "--pretrain", action="store_true", help="self-supervised pre-training of the learned features"
    )
    add_learned_flags(create)
    add_component_flags(create)
    create.add_argument("--seed", type=int, default=0, help="participant n learns with seed + n - 1")
    create.add_argument(
        "--objective", default=None, type=registry_choice(OBJECTIVES.names(), "objective"),
        help=f"{', '.join(OBJECTIVES.names())} (default: the learner's)",
    )  # fmt: skip
    create.add_argument(
        "--likelihood", default=None, type=registry_choice(NOISE_MODELS.names(), "likelihood"),
        help=f"{', '.join(NOISE_MODELS.names())} (default: the objective's)",
    )  # fmt: skip
    create.add_argument(
        "--beta",
        type=float,
        default=learner["beta"],
        help="fix the participants' rationality to this number (default: inferred per participant)",
    )
    create.add_argument("--samples", type=int, default=learner["num_samples"], help="M posterior samples")
    create.add_argument(
        "--prefilter", type=int, default=None, help="B, candidates a diversity method keeps (default 20 b)"
    )
    create.add_argument(
        "--population", default=None,
        help="how much a round computes per participant: exact, or e.g. samples=200,candidates=2000 "
        "(default: the study default, torchpref.study.config.POPULATION)",
    )  # fmt: skip
    create.add_argument(
        "--sampler", default=learner["sampler"], type=registry_choice(SAMPLERS.names(), "sampler"),
        help=f"{', '.join(SAMPLERS.names())} (default %(default)s)",
    )  # fmt: skip
    create.add_argument(
        "--prior", default=None, type=registry_choice(list(PRIORS), "prior"),
        help=f"the sampler's prior: {', '.join(PRIORS)} (default: the learner's)",
    )  # fmt: skip
    create.add_argument(
        "--repeats",
        type=int,
        default=0,
        help="queries asked again with sides swapped, to measure consistency (one per batch after the first)",
    )
    create.add_argument("--frames", type=int, default=60, help="at most this many frames per clip")
    create.add_argument("--fps", type=int, default=15, help="clip frame rate")
    create.add_argument(
        "--no-clips",
        action="store_true",
        help="no video (the page then has nothing to show; for simulations)",
    )
    create.add_argument("--public-url", default="http://127.0.0.1:8000", help="the base of participant links")
    create.add_argument(
        "--instructions",
        default=None,
        metavar="FILE",
        help="a Markdown file shown to participants before the first query and behind the page's help "
        "button: what to judge, and consent text (default: a short text for the task)",
    )
    create.add_argument(
        "--workers", type=int, default=None, help="clip-rendering processes (default: every CPU)"
    )
    create.add_argument("--quiet", action="store_true", help="no progress bar")
    group_options(create, CREATE_GROUPS)
    create.set_defaults(func=execute_create)

    add = commands.add_parser("add-participant", help="a new participant: prints {participant, token, url}")
    add.add_argument("dir", help="the study folder")
    add.add_argument("--name", default=None, help="a label for you (participants never see it)")
    add.add_argument("--public-url", default=None, help="the base of the link (default: the study's)")
    add.set_defaults(func=execute_add)

    serve = commands.add_parser("serve", help="serve the study to participants' browsers")
    serve.add_argument("dir", help="the study folder (made by study create)")
    serve.add_argument(
        "--host", default="127.0.0.1", help="the address to bind (default %(default)s: this machine only)"
    )
    serve.add_argument(
        "--port",
        type=int,
        default=None,
        help="the port to listen on; 0 picks a free one (default: the port of the study's participant "
        "links, set by study create --public-url; 8000 where that URL is not this machine's)",
    )
    serve.add_argument("--device", default="cpu", help="where the learners compute")
    serve.add_argument(
        "--rounds", choices=("process", "thread"), default="process",
        help="where the next batches are computed: a worker process beside the server (default), or a "
        "thread of the server's own process",
    )  # fmt: skip
    serve.add_argument(
        "--ray-address", default=None, metavar="ADDR",
        help="draw the posteriors and score the pool as Ray tasks on the cluster at ADDR (host:port of "
        "its head); its nodes must see the pool at the same path",
    )  # fmt: skip
    serve.set_defaults(func=execute_serve)

    status = commands.add_parser("status", help="each participant's progress, as JSON")
    status.add_argument("dir", help="the study folder (made by study create)")
    status.add_argument(
        "--check", action="store_true",
        help="also run SQLite's full integrity check and read every answer back (exit 1 on damage)",
    )  # fmt: skip
    status.set_defaults(func=execute_status)

    revoke = commands.add_parser("revoke", help="revoke a participant's link (their answers are kept)")
    revoke.add_argument("dir", help="the study folder (made by study create)")
    revoke.add_argument("participant", help="the id add-participant printed")
    revoke.set_defaults(func=execute_revoke)

    export = commands.add_parser("export", help="every answer as JSON or CSV")
    export.add_argument("dir", help="the study folder (made by study create)")
    export.add_argument("--out", required=True, help="answers.json or answers.csv")
    export.set_defaults(func=execute_export)

    report = commands.add_parser("report", help="figures and a Markdown page of what the answers say")
    report.add_argument("dir", help="the study folder (made by study create)")
    report.add_argument("--out", required=True, help="the folder to write report.md and its figures to")
    report.add_argument(
        "--truth", default=None, help="a JSON file {participant id or name: [w...]} of known true weights"
    )
    report.add_argument(
        "--behaviour", default="pool", choices=["pool", "optimize"],
        help="pool: the best pool trajectory under w_hat; optimize: optimised controls (default %(default)s)",
    )  # fmt: skip
    report.add_argument("--frames", type=int, default=60, help="at most this many frames per behaviour clip")
    report.set_defaults(func=execute_report)

    terminal = commands.add_parser("terminal", help="answer a study's queries at this keyboard")
    terminal.add_argument("dir", help="the study folder (made by study create)")
    terminal.add_argument("--participant", default=None, help="a participant id (default: a new one)")
    terminal.add_argument(
        "--no-open", action="store_true", help="print the clips' paths; do not open a viewer"
    )
    terminal.set_defaults(func=execute_terminal)


def _open(directory: str, readonly: bool = False):
    from torchpref.study import Study

    return Study(directory, readonly=readonly)


def execute_create(args) -> int:
    """Create the study folder ``args.dir`` and print its admin token."""
    from torchpref.pool import QueryPool
    from torchpref.spec import SpecError
    from torchpref.study import Study
    from torchpref.study.instructions import FILENAME

    instructions = _read_instructions(args.instructions)
    pool = QueryPool.load(args.pool)
    if pool.task_name != args.task:
        raise UsageError(
            f"--task {args.task} conflicts with the pool in {args.pool} (task '{pool.task_name}')"
        )
    from .names import LEARNED_OPTIONS

    learned = {name: getattr(args, name) for name in ("ensemble", "feature_net", "feature_dim", "pretrain")}
    learned.update({name: getattr(args, name) for name in LEARNED_OPTIONS})  # as the spec names them
    try:
        config = study_config(args, pool, learned)
    except SpecError as err:
        raise reworded(err, args) from None
    study, admin = Study.create(args.dir, config, workers=args.workers, progress=not args.quiet)
    if instructions is not None:
        (study.directory / FILENAME).write_text(instructions, encoding="utf-8")
    print(json.dumps({"study": str(study.directory), "admin_token": admin}))
    return 0


def study_config(args, pool, learned: dict):
    """The :class:`~torchpref.study.StudyConfig` of ``study create``'s flags over ``pool``."""
    from torchpref.pool import versions
    from torchpref.study import StudyConfig, pool_identity

    return StudyConfig(
        task=args.task,
        pool=str(Path(args.pool).resolve()),
        pool_identity=pool_identity(pool),
        method=args.method,
        queries=args.queries,
        batch_size=args.batch_size,
        seed=args.seed,
        weak=args.weak,
        delta=args.delta,
        objective=args.objective,
        likelihood=args.likelihood,
        beta=args.beta,
        samples=args.samples,
        prefilter=args.prefilter,
        sampler=args.sampler,
        prior=args.prior,
        features=args.features,
        sampler_options=args.sampler_options,
        selector_options=args.selector_options,
        **learned,
        clips=not args.no_clips,
        repeats=args.repeats,
        frames=args.frames,
        fps=args.fps,
        public_url=args.public_url,
        versions=versions(),
        **({} if args.population is None else {"population": args.population}),
    )


def _read_instructions(path: str | None) -> str | None:
    """The text of ``--instructions FILE`` (None without it), refused in one line if unreadable."""
    if path is None:
        return None
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UsageError(f"--instructions {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise UsageError(f"--instructions {path} cannot be read as UTF-8 text ({err})") from None
    if not text.strip():
        raise UsageError(f"--instructions {path} is empty")
    return text


def execute_add(args) -> int:
    """Add a participant and print one JSON line."""
    print(json.dumps(_open(args.dir).add_participant(args.name, args.public_url)))
    return 0


def link_port(public_url: str) -> int:
    """The port ``serve`` listens on by default: the one participant links point at.

    That is the public URL's port where the URL names this machine, else 8000 (a proxy in front).

    >>> link_port("http://127.0.0.1:8123"), link_port("https://study.invalid")
    (8123, 8000)
    """
    from urllib.parse import urlsplit

    parts = urlsplit(public_url)
    if parts.hostname in ("127.0.0.1", "localhost", "::1") and parts.port is not None:
        return parts.port
    return 8000


def execute_serve(args) -> int:
    """Serve until interrupted, by default on the port the participant links point at."""
    from torchpref.study.server import serve

    port = args.port if args.port is not None else link_port(_open(args.dir).config.public_url)
    serve(args.dir, host=args.host, port=port, device=args.device, rounds=args.rounds,
          ray_address=args.ray_address)  # fmt: skip
    return 0


def execute_status(args) -> int:
    """Print the study's status as JSON (with ``--check``, the full check's verdict too)."""
    study = _open(args.dir, readonly=True)
    if args.check:
        verdict = study.check()
        print(
            json.dumps({**(_readable(study.status()) if verdict["ok"] else {}), "check": verdict}, indent=1)
        )
        for problem in verdict["problems"]:
            print(f"error: {problem}", file=sys.stderr)
        return 0 if verdict["ok"] else 1
    print(json.dumps(_readable(study.status()), indent=1))
    return 0


def _readable(status: dict) -> dict:
    """``status`` with each participant's ``last_answer`` as a UTC time beside ``last_answer_at``."""
    import time

    for row in status.get("participants", []):
        at = row.get("last_answer_at")
        row["last_answer"] = None if at is None else time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(at))
    return status


def execute_revoke(args) -> int:
    """Revoke a participant's token."""
    if not _open(args.dir).store.revoke(args.participant):
        raise UsageError(f"no participant {args.participant!r} in {args.dir} (see torchpref study status)")
    print(f"revoked {args.participant}")
    return 0


def execute_export(args) -> int:
    """Write every answer to ``--out``."""
    n = _open(args.dir, readonly=True).export(args.out)
    print(f"wrote {n} answers to {args.out}")
    return 0


def execute_terminal(args) -> int:
    """Answer the study's queries at this keyboard."""
    from torchpref.study.terminal import run_terminal

    return run_terminal(args.dir, participant=args.participant, open_clips=not args.no_open)


def execute_report(args) -> int:
    """Write the study's report to ``--out`` and print the path of its ``report.md``."""
    from torchpref.study.report import write_report

    truth = None
    if args.truth is not None:
        try:
            truth = json.loads(Path(args.truth).read_text())
        except FileNotFoundError:
            raise UsageError(f"--truth {args.truth}: no such file") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise UsageError(f"--truth {args.truth} is not JSON ({err})") from None
        if not isinstance(truth, dict):
            raise UsageError(f"--truth {args.truth} must hold an object {{participant id or name: [w...]}}")
    if args.frames < 1:
        raise UsageError(f"--frames must be at least 1, got {args.frames}")
    study = _open(args.dir, readonly=True)
    path = write_report(study, args.out, truth, behaviour=args.behaviour, max_frames=args.frames)
    print(path)
    return 0
