"""Help and argument errors: every option explained, defaults shown, hints for the usual slips."""

import argparse

import pytest

from torchpref.cli import _subcommands, build_parser, main


def _every_argument():
    for parser in _subcommands(build_parser()):
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            yield parser.prog, action


def test_every_option_and_argument_has_help_text():
    missing = [f"{prog} {a.option_strings or a.dest}" for prog, a in _every_argument() if not a.help]
    assert not missing, missing


def test_every_option_with_a_default_shows_it():
    silent = [
        f"{prog} {a.option_strings}"
        for prog, a in _every_argument()
        if a.option_strings
        and not any(a.default is v for v in (None, False, True, argparse.SUPPRESS))
        and "default" not in (a.help or "")
    ]
    assert not silent, silent


def test_run_help_has_a_description_and_explains_the_letters(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert "Learn a reward w . phi from a simulated user's answers" in out
    assert "K pairs in the pool" in out and "M posterior samples" in out and "two_stage" in out


def test_study_create_shows_its_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["study", "create", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for text in ("seed + n - 1 (default 0)", "clip frame rate (default 15)", "(default 60)"):
        assert text in out


@pytest.mark.parametrize(
    "args, hint",
    [
        (["run", "--queris", "20"], "did you mean --queries?"),
        (["study", "create", "d", "--task", "lds", "--pool", "p", "--frmes", "3"], "did you mean --frames?"),
        (["run", "--w-true", "-0.3,0.5,0.2,0.1"], "needs the = form: --w-true=-0.3,..."),
    ],
)
def test_slips_get_a_hint_in_one_line(args, hint, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and hint in err[0], err


def test_debug_after_a_nested_subcommand_is_accepted(tmp_path, capsys):
    assert main(["study", "status", str(tmp_path / "none"), "--debug"]) == 2
    err = capsys.readouterr().err
    assert "unrecognized arguments" not in err and "no study at" in err


def test_a_missing_pool_is_named_once(tmp_path, capsys):
    assert main(["run", "--pool", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: --pool {tmp_path / 'nope'}: no pool there (no such directory)"


def test_study_status_prints_the_last_answer_as_a_time():
    from torchpref.cli.study import _readable

    status = {"participants": [{"last_answer_at": 86400.5}, {"last_answer_at": None}]}
    rows = _readable(status)["participants"]
    assert rows[0] == {"last_answer_at": 86400.5, "last_answer": "1970-01-02 00:00:00 UTC"}
    assert rows[1]["last_answer"] is None


def test_run_help_groups_its_options(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    sections = [line[:-1] for line in out.splitlines() if line.endswith(":") and not line.startswith(" ")]
    expected = ["task and pool", "the learner", "learned features", "queries and the simulated user"]
    assert sections[-5:] == [*expected, "running and output"]
    general = out.split("\noptions:\n")[1].split("\n\n")[0]
    assert "--help" in general and "--queries" not in general  # every run option is in a section


def test_study_create_help_groups_its_options(capsys):
    with pytest.raises(SystemExit):
        main(["study", "create", "--help"])
    out = capsys.readouterr().out
    sections = [line[:-1] for line in out.splitlines() if line.endswith(":") and not line.startswith(" ")]
    assert sections[-4:] == ["task and pool", "the learner", "what participants see", "output"]
    general = out.split("\noptions:\n")[1].split("\n\n")[0]
    assert "--help" in general and "--beta" not in general and "--fps" not in general
