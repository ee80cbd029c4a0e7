"""Every flag of ``torchpref run``: its name, type, default and help, and the ``--help`` sections.

A new flag is one ``run.add_argument`` call in :func:`add_flags` and its dest in one section of
:data:`RUN_GROUPS` (the sections also list the flags a ``--resume`` compares with the saved
run's); a new run setting of the library goes into ``torchpref.experiment.SETTINGS`` under
the same name, and what it must fit is checked in :mod:`torchpref.cli.run_checks` (flag
words) or by the learner spec (:mod:`torchpref.spec`). Nothing here imports torch: choices and
defaults come from :mod:`torchpref.cli.names`.
"""

from __future__ import annotations

import argparse

from .common import RUN_DEFAULTS, floats, group_options, registry_choice, task_choice
from .run_pool import REFUSE_BUILD_SECONDS

RUN_GROUPS = {  # run --help's sections: dests in order
    "task and pool": ["task", "task_dim", "pool", "pool_size", "pool_seed", "pairs_from", "holdout", "yes"],
    "the learner": ["method", "objective", "likelihood", "beta", "beta_prior", "weak", "delta", "batch_size",
                    "prefilter", "scoring", "samples", "sampler", "prior", "beta_scoring", "allow_repeats",
                    "synthesis", "sampler_options", "selector_options"],
    "learned features": ["features", "ensemble", "feature_net", "feature_dim", "pretrain",
                         "feature_net_options", "disagreement", "bayesian_head", "train"],
    "queries and the simulated user": [
        "queries", "seed", "user", "user_beta", "user_agreement", "w_true", "true_features",
    ],
    "running and output": ["device", "threads", "logdir", "out", "quiet", "save", "resume"],
}  # fmt: skip
PARSER_DEFAULTS: dict = {}  # dest -> default of every run flag, to tell the flags given beside --resume


def add_flags(run: argparse.ArgumentParser) -> None:
    """Add every option of ``torchpref run`` to its parser ``run``, under the sections of ``RUN_GROUPS``.

    Choices come from the registries and defaults from ``ActiveLearner``'s signature.
    """
    from .names import (
        BETA_SCORING,
        DEFAULT_BETA_PRIOR,
        FEATURE_NETS,
        FEATURES,
        NOISE_MODELS,
        NONBATCH,
        OBJECTIVES,
        PRIORS,
        SAMPLERS,
        SCORING,
        SELECTORS,
        SYNTHESIS,
        TASKS,
        USERS,
        default_batch_size,
        default_objective,
        learner_defaults,
    )

    learner = learner_defaults()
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
        "--beta-scoring",
        default=learner["beta_scoring"],
        type=registry_choice(list(BETA_SCORING), "beta-scoring"),
        help="how the objective scores the samples of an inferred rationality: median (every sampled "
        "direction at the posterior median of beta) or joint (each sample with its own beta; "
        "default %(default)s)",
    )
    add_component_flags(run)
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
        "--true-features",
        default=None,
        metavar="MODULE:FUNCTION",
        help="the simulated user's own features: a function (states, actions, lengths) -> [N, d'] "
        "over the pool's trajectories; --w-true then has d' entries (default: the task's features)",
    )
    run.add_argument(
        "--allow-repeats",
        action=argparse.BooleanOptionalAction,
        default=learner["allow_repeats"],
        help="ask a query again that was answered before, as the paper's code does (default: %(default)s)",
    )
    run.add_argument(
        "--synthesis",
        default="auto",
        type=registry_choice(list(SYNTHESIS), "synthesis"),
        help=f"how --method {NONBATCH} searches for its query: {', '.join(SYNTHESIS)} (auto: autograd where "
        "the task has cheap gradients, else a surrogate fitted to the pool; finite_difference is the "
        "paper's; default %(default)s)",
    )
    run.add_argument(
        "--seed",
        type=int,
        default=0,
        help="the run's seed: the sampler, selector and simulated user's streams",
    )
    run.add_argument(
        "--features",
        choices=FEATURES,
        default="task",
        help="the learner's features: the task's hand-crafted ones, learned from the answers, or "
        "residual (the task's, standardised, plus a small learned part)",
    )
    run.add_argument("--ensemble", type=int, default=3, help="E, learned feature maps (--features learned)")
    run.add_argument("--feature-net", choices=FEATURE_NETS.names(), default="mlp", help="learned feature net")
    run.add_argument(
        "--feature-dim",
        type=int,
        default=None,
        help="d of each learned feature map (default 4; with --features residual: 1, its learned part)",
    )
    run.add_argument(
        "--pretrain", action="store_true", help="self-supervised pre-training of the learned features"
    )
    add_learned_flags(run)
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
    PARSER_DEFAULTS.update({dest: run.get_default(dest) for dests in RUN_GROUPS.values() for dest in dests})


def options_flag(name: str):
    """An argparse ``type`` that reads ``key=value`` pairs (``warmup=100,thin=10``) into a dict.

    >>> options_flag("sampler-options")("warmup=100, thin=10,eps=1e-5")
    {'warmup': 100, 'thin': 10, 'eps': 1e-05}
    """

    def parse(text: str) -> dict:
        from torchpref.spec import SpecError, parse_options

        try:
            return parse_options(text, name)[1]
        except SpecError:
            raise argparse.ArgumentTypeError(
                f"must be key=value pairs separated by commas (each key once), got {text!r}"
            ) from None

    parse.__name__ = name  # argparse names the type in its messages
    return parse


def add_component_flags(parser: argparse.ArgumentParser) -> None:
    """The sampler's and the selector's own options (the learner spec's), default None.

    Parsed like ``--feature-net-options`` (``key=value`` pairs); which keys each takes, and
    which it may not (those the other flags set), are the spec's rule.
    """
    parser.add_argument(
        "--sampler-options",
        default=None,
        type=options_flag("sampler-options"),
        metavar="KEY=VALUE,...",
        help="the sampler's own options, e.g. warmup=100,thin=10 for adaptive_metropolis (default: the "
        "sampler's; not those the learner sets from other flags, such as --prior)",
    )
    parser.add_argument(
        "--selector-options",
        default=None,
        type=options_flag("selector-options"),
        metavar="KEY=VALUE,...",
        help="the --method's own options, e.g. bandwidth=1.0 for dpp (default: the method's; "
        "--prefilter is a flag of its own)",
    )


def add_learned_flags(parser: argparse.ArgumentParser) -> None:
    """The options only learned features have (the learner spec's ``LEARNED_OPTIONS``), default None.

    ``torchpref run`` and ``torchpref study create`` both take them; their rules are the spec's.
    """
    from .names import TRAIN_OPTIONS

    parser.add_argument(
        "--feature-net-options",
        default=None,
        metavar="KEY=VALUE,...",
        help="the learned net's options, e.g. hidden=16,layers=1 (default: the net's; residual: "
        "hidden=16,layers=1)",
    )
    parser.add_argument(
        "--disagreement",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="score by the whole ensemble's information gain, adding how much the members disagree "
        "(default: with information gain under the softmax model)",
    )
    parser.add_argument(
        "--bayesian-head",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="sample each member's head weights from their posterior (default); --no-bayesian-head: "
        "each member's fitted head alone",
    )
    parser.add_argument(
        "--train",
        default=None,
        metavar="[legacy,]KEY=VALUE,...",
        help="how each member is fitted: legacy (the earlier scheme: bootstrap, a held-out fifth, "
        f"early stopping) and/or fields of {', '.join(TRAIN_OPTIONS)}, e.g. epochs=200,lr=0.005",
    )
