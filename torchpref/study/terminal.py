"""A study answered at one keyboard: ``torchpref study terminal DIR [--participant ID]``.

One person answers a participant's queries in a terminal, as in the paper's own prompt. The
answers go through the same database path as the browser's (:meth:`Store.record_answer`, one
committed transaction each, idempotent), and the next batch is computed in this process by
:meth:`Scheduler.advance` (the server's worker does the same off its request path). Stopping
(``q``, end of input, Ctrl-C) keeps every stored answer; resuming with ``--participant ID``
shows the same pending query again.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

from ..errors import StudyError
from .store import AnswerConflict, Query
from .study import Study, feature_names

TERMINAL = "terminal"  # DIR/terminal/: the clip copies shown at this keyboard

_LEFT = ("1", "left")
_RIGHT = ("2", "right")
_SAME = ("3", "same")
_REPLAY = ("r", "replay")
_QUIT = ("q", "quit", "exit")


class _Stop(Exception):
    """The person asked to stop (``q``, end of input, Ctrl-C)."""


def viewer() -> list[str] | None:
    """The command that opens a file in the desktop's viewer (``xdg-open``, ``open``), or None."""
    for name in ("xdg-open", "open"):
        path = shutil.which(name)
        if path:
            return [path]
    return None


def _launch(command: list[str]) -> None:
    """Start ``command`` detached from this terminal, never waiting for it."""
    subprocess.Popen(
        command,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def open_files(paths: list[Path]) -> bool:
    """Open ``paths`` in the desktop's viewer without waiting; False when none could be started."""
    command = viewer()
    if command is None and not hasattr(os, "startfile"):
        return False
    opened = False
    for path in paths:
        try:
            if command is None:
                os.startfile(str(path))  # type: ignore[attr-defined]  # Windows
            else:
                _launch([*command, str(path)])
            opened = True
        except OSError:
            continue
    return opened


class _Session:
    """One participant answering at the keyboard."""

    def __init__(self, study: Study, pid: str, directory: str, open_clips: bool, input_fn, output: TextIO):
        self.study, self.pid, self.directory = study, pid, directory
        self.open_clips, self.input_fn, self.output = open_clips, input_fn, output
        self.store, self.config = study.store, study.config
        self.total = self.config.total

    def say(self, text: str = "") -> None:
        print(text, file=self.output, flush=True)

    def resume_hint(self) -> str:
        return f"torchpref study terminal {self.directory} --participant {self.pid}"

    # ---- the loop ------------------------------------------------------------------------
    def run(self) -> int:
        from .scheduler import Scheduler

        scheduler = Scheduler(self.study)
        while True:
            self.check_participant()
            query = self.store.current_query(self.pid)
            if query is not None:
                self.ask(query)
                continue
            answered, asked = self.store.counts(self.pid)
            if answered >= self.total or asked >= self.total:
                self.summary()
                return 0
            self.say("choosing the next queries...")
            if (
                not scheduler.advance(self.pid)
                and self.store.current_query(self.pid, mark_shown=False) is None
            ):
                self.check_participant()
                raise StudyError(
                    f"no next query could be chosen for {self.pid} ({answered}/{self.total} answered)"
                )

    def check_participant(self) -> None:
        participant = self.store.participant(self.pid)
        if participant is None:
            raise StudyError(f"no participant {self.pid!r} in {self.directory} (see torchpref study status)")
        if participant.revoked:
            raise StudyError(
                f"participant {self.pid} was revoked; their answers are kept but no more are taken"
            )

    def prompt(self) -> str:
        same = ", 3/same" if self.config.weak else ""
        replay = ", r replay (reopen)" if self.config.clips else ", r replay (show again)"
        return f"Which is better? [1/left, 2/right{same}{replay}, q quit] "

    def read(self, prompt: str) -> str:
        try:
            return self.input_fn(prompt)
        except (EOFError, KeyboardInterrupt):
            raise _Stop from None

    def ask(self, query: Query) -> None:
        answered, _ = self.store.counts(self.pid)
        self.say()
        self.say(f"query {query.seq + 1} of {self.total} ({answered} answered)")
        self.show(query, reopen=self.open_clips)
        while True:
            text = self.read(self.prompt()).strip().lower()
            if text in _QUIT:
                raise _Stop
            if text in _REPLAY:
                self.show(query, reopen=self.open_clips)
                continue
            if text in _LEFT:
                answer = "left"
            elif text in _RIGHT:
                answer = "right"
            elif text in _SAME and self.config.weak:
                answer = "same"
            elif text in _SAME:
                self.say("this study takes no 'about the same' answer: type 1 (left) or 2 (right)")
                continue
            else:
                choices = "1 (left), 2 (right)" + (", 3 (about the same)" if self.config.weak else "")
                self.say(f"please type {choices}, r to see them again or q to stop (got {text!r})")
                continue
            break
        try:
            stored = self.store.record_answer(self.pid, query.id, answer)
            self.say(f"{stored.answered}/{self.total} stored")
        except AnswerConflict as err:  # answered elsewhere meanwhile (a browser): that answer stands
            self.say(f"not stored: {err}")

    # ---- showing a query -----------------------------------------------------------------
    def show(self, query: Query, reopen: bool) -> None:
        paths = self.clip_files(query) if self.config.clips else None
        if paths is None:
            self.print_features(query)
            return
        self.say(f"left:  {paths[0]}")
        self.say(f"right: {paths[1]}")
        if reopen and not open_files(list(paths)):
            self.say("(no viewer found: open the two files above yourself)")

    def clip_files(self, query: Query) -> tuple[Path, Path] | None:
        """Copies of the query's clips as ``DIR/terminal/<query>_left.webm`` and ``_right.webm``."""
        from .clips import ClipNotFoundError

        sides = self.study.trajectories(query.pool_index)  # (A, B)
        if query.left_side == 1:
            sides = sides[::-1]
        clips = self.study.clip_store()
        folder = self.study.directory / TERMINAL
        out = []
        for trajectory, name in zip(sides, ("left", "right")):
            clip = self.store.clip_of(trajectory)
            try:
                source = clips.path(clip) if clip is not None else None
            except ClipNotFoundError:
                source = None
            if source is None:
                self.say(f"(the clip of trajectory {trajectory} is missing; showing the features instead)")
                return None
            folder.mkdir(parents=True, exist_ok=True)
            target = folder / f"{query.id}_{name}{source.suffix}"
            if not target.is_file():
                shutil.copyfile(source, target)
            out.append(target)
        return out[0], out[1]

    def print_features(self, query: Query) -> None:
        pool = self.study.pool
        names = feature_names(self.config, pool)
        a, b = pool.features[query.pool_index].tolist()
        left, right = (a, b) if query.left_side == 0 else (b, a)
        width = max(len(n) for n in names)
        self.say(f"  {'feature':<{width}}  {'left':>10}  {'right':>10}")
        for name, x, y in zip(names, left, right):
            self.say(f"  {name:<{width}}  {x:>10.4g}  {y:>10.4g}")

    def summary(self) -> None:
        outcomes = [q.outcome for q in self.store.queries(self.pid) if q.answer is not None]
        counts = {v: outcomes.count(v) for v in (1, -1, 0)}
        same = f", {counts[0]} about the same" if self.config.weak else ""
        self.say(
            f"done: {len(outcomes)}/{self.total} answered by {self.pid} "
            f"(A preferred {counts[1]}, B preferred {counts[-1]}{same}); thank you"
        )
        self.say(f"export the answers with: torchpref study export {self.directory} --out answers.csv")


def run_terminal(
    directory: str | Path,
    participant: str | None = None,
    open_clips: bool = True,
    input_fn: Callable[[str], str] = input,
    output: TextIO | None = None,
) -> int:
    """Answer a study's queries at this keyboard, one participant at a time.

    With no ``participant`` a new one is added (its id is printed, to resume with
    ``--participant ID``). Each query shows both clips (copied to ``DIR/terminal/``, opened
    in the desktop's viewer when ``open_clips`` and one exists) or, in a study without clips,
    both sides' features, and asks ``1``/left, ``2``/right (``3``/same in a weak study),
    ``r`` to show them again or ``q`` to stop. Each answer is committed before the next is
    asked; the next batch is chosen here when one is due.

    Args:
        directory: the study folder.
        participant: the id of a participant to continue (default: a new one).
        open_clips: open the clips with ``xdg-open``/``open`` (never waited for).
        input_fn: reads one line after a prompt (``input``; raises ``EOFError`` at the end).
        output: where the prompts and progress go (default ``sys.stdout``).

    Returns:
        0 when the participant is done or stopped (``q``, end of input, Ctrl-C); the stored
        answers are kept either way.

    Raises:
        StudyError: no study in ``directory``, an unknown or revoked participant.
    """
    output = sys.stdout if output is None else output
    study = Study(directory)
    shown = str(directory)
    try:
        if participant is None:
            participant = study.add_participant(name="terminal")["participant"]
            created = True
        else:
            created = False
        session = _Session(study, participant, shown, open_clips, input_fn, output)
        session.check_participant()
        if created:
            session.say(f"new participant {participant}; to resume later: {session.resume_hint()}")
        try:
            return session.run()
        except (_Stop, KeyboardInterrupt):
            answered, _ = study.store.counts(participant)
            session.say()
            session.say(f"stopped ({answered}/{session.total} stored); resume with: {session.resume_hint()}")
            return 0
    finally:
        study.store.close()


__all__ = ["TERMINAL", "open_files", "run_terminal", "viewer"]
