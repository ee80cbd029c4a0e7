"""``torchpref run --save FILE`` and ``--resume FILE``: a run's learner file, and continuing from one.

A saved file carries the run's flags (``extra.args``); a resumed run takes them, except the
flags of :data:`RESUME_OWN`, and a flag given beside ``--resume`` that disagrees is an error.
"""

from __future__ import annotations

import argparse

from torchpref.experiment import RECORDED_WHEN_GIVEN

from .common import UsageError, flag, flag_words
from .run_checks import workers
from .run_flags import PARSER_DEFAULTS

# flags that a resumed run takes from its own command line; the rest come from the saved run
RESUME_OWN = ("queries", "out", "save", "resume", "quiet", "logdir", "threads", "device")


def resume_arguments(args):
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
    for key, default in RECORDED_WHEN_GIVEN.items():  # recorded only when given (experiment.recorded)
        saved.setdefault(key, default)
    merged = argparse.Namespace(**vars(args))
    for key, value in saved.items():
        if key in RESUME_OWN:
            continue
        given = getattr(args, key, None)
        if key in PARSER_DEFAULTS and given != PARSER_DEFAULTS[key] and given != value:
            word, name = flag_words(args), flag(key)
            was = word(key, value) if value is not None else f"no {name}"
            raise UsageError(
                f"{word(key, given)} conflicts with the run saved in {args.resume} ({was}); "
                f"leave {name} out to resume it"
            )
        setattr(merged, key, value)
    if args.queries == PARSER_DEFAULTS.get("queries"):
        merged.queries = saved.get("queries", args.queries)
    answered = sum(len(r["answers"]) for r in meta.get("records", []))
    if answered > merged.queries:
        raise UsageError(
            f"--queries {merged.queries} is fewer than the {answered} queries the run in {args.resume} "
            "has answered; raise --queries"
        )
    return merged, meta


def save_callback(path: str, extra: dict):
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


def load_saved_run(args, pool, device, task, callbacks, user):
    """The learner, user and records saved in ``--resume FILE``, over ``pool``.

    The file's format picks the learner (:func:`torchpref.learner.load_learner`); learned
    features' held-out pairs are simulated again (a task-features file carries its own).
    """
    from torchpref.errors import TorchprefError
    from torchpref.experiment import learned_holdout
    from torchpref.learner import load_learner

    run = dict(device=device, task=task, workers=workers(args), callbacks=callbacks)
    if args.features != "task":  # the saved run's recipe
        run["holdout"] = learned_holdout(vars(args), pool, task)
    try:
        learner, saved_user, records = load_learner(args.resume, pool, **run)
    except TorchprefError as err:
        raise UsageError(f"--resume {args.resume}: {err}") from None
    return learner, saved_user if saved_user is not None else user, list(records)
