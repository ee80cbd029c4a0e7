"""A study answered at the keyboard (``torchpref study terminal``) and the TerminalUser."""

import functools
import io
import re
import sys
import types
from pathlib import Path

import pytest
import torch

from torchpref import ActiveLearner, envs
from torchpref.errors import StudyError
from torchpref.pool import QueryPool, versions
from torchpref.study import Study, StudyConfig, pool_identity
from torchpref.study.terminal import TERMINAL, run_terminal
from torchpref.users import USERS, TerminalUser

from .conftest import SHORT_SAMPLER  # the terminal tests check the study loop, not the posterior


@pytest.fixture(scope="module")
def pool_dir(tmp_path_factory):
    """A tiny driver pool: 5 trajectories, their 10 pairs."""
    path = tmp_path_factory.mktemp("terminal") / "pool"
    QueryPool.build(envs.make("driver"), path, pairs_from=5, progress=False)
    return path


def make_study(directory, pool_dir, **options):
    """A study built the way ``torchpref study create`` builds it (no clips unless asked)."""
    pool = QueryPool.load(pool_dir)
    settings = dict(queries=4, batch_size=2, samples=50, clips=False, frames=3, sampler_options=SHORT_SAMPLER)
    settings.update(options)
    config = StudyConfig(
        task="driver",
        pool=str(Path(pool_dir).resolve()),
        pool_identity=pool_identity(pool),
        versions=versions(),
        **settings,
    )
    study, _ = Study.create(directory, config, workers=1, progress=False)
    study.store.close()
    return directory


class Keyboard:
    """An ``input_fn`` that types ``lines`` in turn (then EOF) and keeps the prompts."""

    def __init__(self, lines):
        self.lines, self.prompts = list(lines), []

    def __call__(self, prompt):
        self.prompts.append(prompt)
        if not self.lines:
            raise EOFError
        line = self.lines.pop(0)
        if isinstance(line, BaseException):
            raise line
        return line


def expected_outcome(answer: str, left_side: int) -> int:
    if answer == "same":
        return 0
    return 1 if (answer == "left") == (left_side == 0) else -1


def answered(directory):
    study = Study(directory)
    try:
        return [q for q in study.store.queries() if q.answer is not None], study.store.queries()
    finally:
        study.store.close()


def pid_of(text: str) -> str:
    return re.search(r"--participant (\S+)", text).group(1)


# ---- run_terminal -------------------------------------------------------------------------
def test_a_whole_study_answered_at_the_keyboard_stores_every_answer_in_the_pool_orientation(
    tmp_path, pool_dir
):
    directory = make_study(tmp_path / "s", pool_dir, clips=True)
    keys, out = Keyboard(["1", "2", "right", "left"]), io.StringIO()
    assert run_terminal(directory, open_clips=False, input_fn=keys, output=out) == 0
    text = out.getvalue()
    assert "choosing the next queries" in text and "4/4 stored" in text and "done: 4/4" in text
    assert len(keys.prompts) == 4 and "3/same" not in keys.prompts[0]
    done, queries = answered(directory)
    assert len(done) == len(queries) == 4
    typed = ["left", "right", "right", "left"]
    for q, answer in zip(sorted(done, key=lambda q: q.seq), typed):
        assert q.answer == answer and q.outcome == expected_outcome(answer, q.left_side)
    # the clip files shown are the store's clips, left and right as the query's left_side says
    study = Study(directory)
    for q in done:
        a, b = study.trajectories(q.pool_index)
        left, right = (a, b) if q.left_side == 0 else (b, a)
        for side, trajectory in (("left", left), ("right", right)):
            shown = directory / TERMINAL / f"{q.id}_{side}.webm"
            assert str(shown) in text
            clip = study.clip_store().path(study.store.clip_of(trajectory))
            assert shown.read_bytes() == clip.read_bytes()
    # A preferred: +1, B preferred: -1, counted in the summary
    plus = sum(q.outcome == 1 for q in done)
    assert f"A preferred {plus}, B preferred {4 - plus}" in text
    assert {row["participant"] for row in study.answer_rows()} == {pid_of(text)}
    study.store.close()


def test_without_clips_the_features_of_both_sides_are_shown(tmp_path, pool_dir):
    directory = make_study(tmp_path / "s", pool_dir, queries=2)
    out = io.StringIO()
    assert run_terminal(directory, input_fn=Keyboard(["1", "1"]), output=out) == 0
    text = out.getvalue()
    assert "staying_in_lane" in text and "left" in text and "right" in text and "2/2 stored" in text


def test_quitting_then_resuming_shows_the_same_pending_query_and_finishes(tmp_path, pool_dir):
    directory = make_study(tmp_path / "s", pool_dir, queries=6, clips=True)
    out = io.StringIO()
    assert run_terminal(directory, open_clips=False, input_fn=Keyboard(["1", "2", "2", "q"]), output=out) == 0
    text = out.getvalue()
    assert "stopped (3/6 stored); resume with: torchpref study terminal" in text
    pid = pid_of(text.splitlines()[-1])
    done, queries = answered(directory)
    assert len(done) == 3 and len(queries) == 4  # the second batch is handed out, one answered
    pending = next(q for q in sorted(queries, key=lambda q: q.seq) if q.answer is None)
    assert f"{pending.id}_left.webm" in text.split("3/6 stored\n")[1]

    again = io.StringIO()
    keys = Keyboard(["1", "2", "1"])
    assert run_terminal(directory, participant=pid, open_clips=False, input_fn=keys, output=again) == 0
    resumed = again.getvalue()
    first = resumed.split("Which is better?")[0] if "Which is better?" in resumed else resumed
    assert "query 4 of 6" in first and f"{pending.id}_left.webm" in first
    assert "new participant" not in resumed and "done: 6/6" in resumed
    done, queries = answered(directory)
    assert len(done) == len(queries) == 6 and {q.participant for q in done} == {pid}


@pytest.mark.parametrize("stop", [EOFError(), KeyboardInterrupt()])
def test_end_of_input_and_ctrl_c_stop_cleanly_keeping_the_answers(tmp_path, pool_dir, stop):
    directory = make_study(tmp_path / "s", pool_dir)
    out = io.StringIO()
    assert run_terminal(directory, input_fn=Keyboard(["2", stop]), output=out) == 0
    assert "stopped (1/4 stored); resume with:" in out.getvalue()
    assert len(answered(directory)[0]) == 1


def test_invalid_input_asks_again_with_a_hint(tmp_path, pool_dir):
    directory = make_study(tmp_path / "s", pool_dir, queries=2)
    out = io.StringIO()
    keys = Keyboard(["", "maybe", "3", "1", "r", "2"])
    assert run_terminal(directory, input_fn=keys, output=out) == 0
    text = out.getvalue()
    assert "please type 1 (left), 2 (right)" in text and "got 'maybe'" in text
    assert "takes no 'about the same' answer" in text
    assert len(keys.prompts) == 6 and "2/2 stored" in text
    assert text.count("staying_in_lane") == 3  # r showed the second query again
    assert [q.answer for q in sorted(answered(directory)[0], key=lambda q: q.seq)] == ["left", "right"]


def test_a_weak_study_takes_same_as_a_tie(tmp_path, pool_dir):
    directory = make_study(tmp_path / "s", pool_dir, queries=2, weak=True)
    keys = Keyboard(["3", "same"])
    out = io.StringIO()
    assert run_terminal(directory, input_fn=keys, output=out) == 0
    assert "3/same" in keys.prompts[0] and "1 about the same" not in out.getvalue()
    done, _ = answered(directory)
    assert [(q.answer, q.outcome) for q in done] == [("same", 0), ("same", 0)]
    assert "2 about the same" in out.getvalue()


def test_an_unknown_or_revoked_participant_is_refused(tmp_path, pool_dir):
    directory = make_study(tmp_path / "s", pool_dir)
    with pytest.raises(StudyError, match="no participant 'p9-nobody'"):
        run_terminal(directory, participant="p9-nobody", input_fn=Keyboard([]), output=io.StringIO())
    study = Study(directory)
    pid = study.add_participant()["participant"]
    study.store.revoke(pid)
    with pytest.raises(StudyError, match="revoked"):
        run_terminal(directory, participant=pid, input_fn=Keyboard([]), output=io.StringIO())
    assert study.store.counts(pid) == (0, 0)


def test_a_finished_participant_gets_the_summary_again(tmp_path, pool_dir):
    directory = make_study(tmp_path / "s", pool_dir, queries=2)
    out = io.StringIO()
    run_terminal(directory, input_fn=Keyboard(["1", "1"]), output=out)
    again = io.StringIO()
    keys = Keyboard([])
    assert run_terminal(directory, participant=pid_of(out.getvalue()), input_fn=keys, output=again) == 0
    assert keys.prompts == [] and "done: 2/2" in again.getvalue()


def test_clips_are_opened_with_a_viewer_without_waiting_and_its_absence_is_said(
    tmp_path, pool_dir, monkeypatch
):
    from torchpref.study import terminal

    directory = make_study(tmp_path / "s", pool_dir, queries=2, clips=True)
    opened = []

    monkeypatch.setattr(terminal, "viewer", lambda: ["viewer"])
    monkeypatch.setattr(terminal, "_launch", opened.append)
    run_terminal(directory, input_fn=Keyboard(["1", "r", "1"]), output=io.StringIO())
    assert len(opened) == 6  # 2 queries, and one replay: two files each
    assert all(cmd[0] == "viewer" and cmd[1].endswith(".webm") for cmd in opened)

    monkeypatch.setattr(terminal, "viewer", lambda: None)
    monkeypatch.delattr(terminal.os, "startfile", raising=False)
    out = io.StringIO()
    run_terminal(make_study(tmp_path / "t", pool_dir, queries=2, clips=True), input_fn=Keyboard(["1", "1"]),
                 output=out)  # fmt: skip
    assert "no viewer found" in out.getvalue() and "2/2 stored" in out.getvalue()


def _cli(args, stdin: str, monkeypatch, capsys):
    """``torchpref ARGS`` in this process, reading ``stdin``: its status, stdout and stderr."""
    from torchpref.cli import main

    capsys.readouterr()
    monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))  # input() reads it as a pipe's lines
    status = main(args)
    out, err = capsys.readouterr()
    return types.SimpleNamespace(returncode=status, stdout=out, stderr=err)


def test_the_cli_terminal_command_answers_from_stdin_and_resumes(tmp_path, pool_dir, monkeypatch, capsys):
    directory = make_study(tmp_path / "s", pool_dir, clips=True)
    cli = functools.partial(_cli, monkeypatch=monkeypatch, capsys=capsys)
    first = cli(["study", "terminal", str(directory), "--no-open"], "1\nnope\n2\n")
    assert first.returncode == 0, first.stderr
    assert (
        "2/4 stored" in first.stdout
        and "please type" in first.stdout
        and "stopped (2/4 stored)" in first.stdout
    )
    pid = pid_of(first.stdout.splitlines()[-1])
    rest = cli(["study", "terminal", str(directory), "--no-open", "--participant", pid], "2\n1\n")
    assert rest.returncode == 0, rest.stderr
    assert "4/4 stored" in rest.stdout and "done: 4/4" in rest.stdout
    done, _ = answered(directory)
    assert len(done) == 4
    bad = cli(["study", "terminal", str(directory), "--participant", "nobody"], "")
    assert bad.returncode == 2 and bad.stderr.strip() == (
        f"error: no participant 'nobody' in {directory} (see torchpref study status)"
    )


# ---- TerminalUser -------------------------------------------------------------------------
def test_terminal_user_returns_the_typed_answers_as_an_int64_tensor():
    keys, out = Keyboard(["2", "what", "left", "1"]), io.StringIO()
    user = TerminalUser(input_fn=keys, output=out)
    answers = user.answer(torch.tensor([[0.5, 1.0], [-0.2, 3.0], [1.0, 1.0]]))
    assert answers.dtype == torch.int64 and answers.tolist() == [-1, 1, 1]
    text = out.getvalue()
    assert "please type 1 or 2" in text and "psi" in text and len(keys.prompts) == 4
    with pytest.raises(KeyboardInterrupt):
        TerminalUser(input_fn=Keyboard(["q"]), output=io.StringIO()).answer(torch.zeros(1, 2))
    with pytest.raises(EOFError):
        TerminalUser(input_fn=Keyboard([]), output=io.StringIO()).answer(torch.zeros(1, 2))


def test_a_weak_terminal_user_answers_zero_for_same():
    user = TerminalUser(weak=True, input_fn=Keyboard(["3", "same", "2"]), output=io.StringIO())
    assert user.answer(torch.zeros(3, 2)).tolist() == [0, 0, -1]
    plain = io.StringIO()
    strict = TerminalUser(input_fn=Keyboard(["3", "1"]), output=plain)
    assert strict.answer(torch.zeros(1, 2)).tolist() == [1] and "not '3'" in plain.getvalue()


def test_terminal_user_runs_a_learner_showing_the_pool_features(pool_dir):
    pool = QueryPool.load(pool_dir)
    keys, out = Keyboard(["1", "2", "2", "1"]), io.StringIO()
    learner = ActiveLearner(pool, batch_size=2, num_samples=50)
    records = learner.run(TerminalUser(pool=pool, input_fn=keys, output=out), 4)
    assert [r.answers for r in records] == [[1, -1], [-1, 1]] and learner.num_answered == 4
    assert "feature 0:" in out.getvalue() and "query 4 (2 of 2 in this batch)" in out.getvalue()


def test_terminal_user_renders_both_sides_of_a_pool_query_to_a_clip(tmp_path, pool_dir):
    pool = QueryPool.load(pool_dir)
    out = io.StringIO()
    user = TerminalUser(
        envs.make("driver"),
        pool,
        folder=tmp_path / "clips",
        max_frames=2,
        input_fn=Keyboard(["1"]),
        output=out,
    )
    assert user.answer(pool.psi[3:4]).tolist() == [1]
    clip = tmp_path / "clips" / "query1.gif"
    assert clip.is_file() and str(clip) in out.getvalue()
    with pytest.raises(ValueError, match="pool="):
        TerminalUser(envs.make("driver"))


def test_terminal_user_is_not_a_cli_simulated_user():
    # --user NAME builds SimulatedUser(kind=NAME): a keyboard user is not one of them
    assert "terminal" not in USERS.names()
