"""One error family: deliberate refusals are ``TorchprefError``s (and the built-in they replace),
worded in parameter names; the CLI prints them as one line with exit status 2, and a bug keeps
its traceback (``--debug``) or is named as an internal error with exit status 1."""

import sys
import warnings

import numpy as np
import pytest
import torch

from torchpref import envs, errors
from torchpref.checks import check_integer
from torchpref.cli import UsageError, main
from torchpref.envs.lds import LDS
from torchpref.errors import (
    MissingDependencyError,
    NotAnIntegerError,
    PoolError,
    PoolNotFoundError,
    RegistryError,
    TaskOptionError,
    TorchprefError,
    TorchprefTypeError,
    TorchprefWarning,
    UnknownNameError,
    UnsupportedError,
    UnsupportedOperationError,
    ValidationError,
)
from torchpref.registry import Registry

SMALL = ["--pool-size", "300", "--queries", "10", "--samples", "100", "--holdout", "0", "--quiet"]


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))


def one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err.strip()


# ---- the family --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cls,builtins",
    [
        (ValidationError, (ValueError,)),
        (TorchprefTypeError, (TypeError,)),
        (NotAnIntegerError, (TypeError, ValueError)),
        (UnsupportedError, (ValueError,)),
        (UnsupportedOperationError, (ValueError, NotImplementedError)),
        (TaskOptionError, (ValueError, TypeError)),
        (RegistryError, (ValueError,)),
        (UnknownNameError, (ValueError,)),
        (MissingDependencyError, (ImportError,)),
        (PoolError, (ValueError,)),
        (PoolNotFoundError, (ValueError, FileNotFoundError)),
        (UsageError, (ValueError,)),
    ],
)
def test_each_error_is_a_torchpref_error_and_its_builtin(cls, builtins):
    assert issubclass(cls, TorchprefError)
    for builtin in builtins:
        assert issubclass(cls, builtin)
        with pytest.raises(builtin):
            raise cls("x")


def test_the_warning_is_a_user_warning():
    assert issubclass(TorchprefWarning, UserWarning) and not issubclass(TorchprefWarning, TorchprefError)
    assert set(errors.__all__) >= {"TorchprefError", "TorchprefWarning", "UnsupportedError"}


def test_a_prefilter_larger_than_the_pool_warns_with_the_family_warning():
    from torchpref.selectors.base import resolve_prefilter

    with pytest.warns(TorchprefWarning, match="prefilter B=200 is larger than the pool"):
        resolve_prefilter(200, 10, 70)


# ---- library refusals are TorchprefErrors ------------------------------------------------------
def test_unknown_registry_names_are_unknown_name_errors():
    reg = Registry("widget")
    reg.add("a", 1)
    with pytest.raises(UnknownNameError, match="unknown widget 'b'; known: a"):
        reg.get("b")
    with pytest.raises(RegistryError, match="widget 'a' is registered twice"):
        reg.add("a", 2)
    with pytest.raises(UnknownNameError, match="unknown task 'lunar_volcano'"):
        envs.make("lunar_volcano")


def test_checks_raise_the_family():
    from torchpref.checks import as_unit, check_answers, check_ids, check_matrix

    with pytest.raises(TorchprefTypeError):
        check_matrix([[1.0]], "psi")
    with pytest.raises(ValidationError, match="psi must be 2-D"):
        check_matrix(torch.zeros(3), "psi")
    with pytest.raises(TorchprefTypeError, match="ids must be integer query ids"):
        check_ids([1.5])
    with pytest.raises(ValidationError, match="answers must be in"):
        check_answers(torch.tensor([2]), 1)
    with pytest.raises(ValidationError, match="w is all zeros"):
        as_unit(torch.zeros(3))


def test_check_integer_is_the_one_integer_check():
    assert check_integer(np.int64(3), "k") == 3 and type(check_integer(np.int64(3), "k")) is int
    assert check_integer(0, "seed", low=0) == 0
    for bad in (True, 2.5, "3", None):
        with pytest.raises(NotAnIntegerError, match="k must be a positive integer, got "):
            check_integer(bad, "k")
    with pytest.raises(ValidationError, match=r"k must be a positive integer, got 0"):
        check_integer(0, "k")
    with pytest.raises(ValidationError, match=r"seed must be a non-negative integer, got -1"):
        check_integer(-1, "seed", low=0)
    with pytest.raises(ValidationError, match=r"k must be an integer in \[1, 5\], got 7"):
        check_integer(7, "k", high=5)
    with pytest.raises(ValidationError, match=r"n must be an integer >= 2, got 1"):
        check_integer(1, "n", low=2)
    # a float where an integer belongs is caught both ways (callers of the old checks used ValueError)
    with pytest.raises(ValueError):
        check_integer(1.5, "k")
    with pytest.raises(TypeError):
        check_integer(1.5, "k")


def test_the_old_hand_written_integer_checks_keep_their_meaning():
    from torchpref.envs.render import frame_indices
    from torchpref.selectors.base import check_prefilter
    from torchpref.selectors.clustering import kmedoids

    with pytest.raises(ValidationError, match="lds dim must be a positive integer, got 0"):
        LDS(0)
    with pytest.raises(NotAnIntegerError, match="lds dim must be a positive integer, got bool True"):
        LDS(True)
    with pytest.raises(ValueError, match="max_frames must be a positive integer"):
        frame_indices(10, 2.0)
    with pytest.raises(ValueError, match="prefilter B .* must be a positive integer"):
        check_prefilter(2.5, 1)
    with pytest.raises(ValueError, match=r"number of clusters k must be an integer in \[1, 3\], got 4"):
        kmedoids(torch.zeros(3, 3), 4)
    with pytest.raises(ValueError, match="max_iter must be a non-negative integer"):
        kmedoids(torch.zeros(3, 3), 2, max_iter=-1)


def test_library_messages_name_parameters_not_flags(tmp_path):
    from torchpref.learner import ActiveLearner
    from torchpref.pool import QueryPool

    pool = QueryPool.sample(envs.make("lds", dim=3), 60, seed=0)
    learner = ActiveLearner(pool, selector="random", batch_size=5, num_samples=50)
    with pytest.raises(ValidationError, match="num_queries 12 is not a multiple of batch_size 5") as info:
        learner.run(None, 12)
    assert "--" not in str(info.value)
    with pytest.raises(UnsupportedError, match="nonbatch method asks one query at a time"):
        ActiveLearner(pool, selector="nonbatch", batch_size=5)
    with pytest.raises(PoolError, match="lower size or raise pairs_from") as info:
        QueryPool.build(envs.make("lds", dim=3), tmp_path / "p", size=50, pairs_from=5)
    assert "--" not in str(info.value)


# ---- task options ------------------------------------------------------------------------------
def test_a_bad_task_option_is_a_task_option_error_naming_it():
    with pytest.raises(TaskOptionError, match="bad options for task 'lds': .*'bogus'.*its options: dim"):
        envs.make("lds", bogus=1)
    with pytest.raises(ValueError, match="bad options for task 'driver'"):  # as before
        envs.make("driver", dim=3)


def test_a_bad_task_option_value_is_the_tasks_own_error():
    with pytest.raises(ValidationError, match="lds dim must be a positive integer, got 0") as info:
        envs.make("lds", dim=0)
    assert "bad options" not in str(info.value)


def _helper_deep_inside_the_task(dim):
    return len(dim)  # the bug: TypeError: object of type 'int' has no len()


@pytest.fixture
def buggy_lds(monkeypatch):
    """The LDS with a bug in its constructor: a TypeError raised two calls deep."""
    real = LDS.__init__

    def init(self, dim: int = 4):
        _helper_deep_inside_the_task(dim)
        real(self, dim)

    monkeypatch.setattr(LDS, "__init__", init)


def test_a_type_error_inside_a_task_is_not_called_bad_options(buggy_lds):
    with pytest.raises(TypeError, match="has no len") as info:
        envs.make("lds", dim=3)
    assert not isinstance(info.value, TorchprefError)
    assert info.traceback[-1].name == "_helper_deep_inside_the_task"


def test_a_bug_inside_a_task_is_an_internal_error_in_one_line(buggy_lds, capsys):
    assert main(["run", *SMALL]) == 1
    err = one_line(capsys)
    assert err.startswith("error: internal error: TypeError: object of type 'int' has no len() (in ")
    assert "tests/test_errors.py:" in err and "bad options" not in err
    assert err.endswith("; rerun with --debug for the traceback, and please report it")


@pytest.mark.parametrize("where", ["before", "after"])
def test_a_bug_inside_a_task_propagates_with_debug(where, buggy_lds):
    argv = ["--debug", "run", *SMALL] if where == "before" else ["run", *SMALL, "--debug"]
    with pytest.raises(TypeError, match="has no len") as info:
        main(argv)
    assert info.traceback[-1].name == "_helper_deep_inside_the_task"


def test_a_bad_task_option_through_the_cli_is_one_line(capsys):
    assert main(["run", "--task", "driver", "--task-dim", "3", *SMALL]) == 2
    assert "--task-dim applies only to tasks of variable dimension" in one_line(capsys)


# ---- the CLI's statuses ------------------------------------------------------------------------
def test_argument_errors_are_one_line_with_status_2(capsys):
    assert main(["run", "--queries", "many"]) == 2
    assert one_line(capsys) == (
        "error: argument --queries: invalid int value: 'many' (see torchpref run --help)"
    )
    assert main([]) == 2
    assert "the following arguments are required: command" in one_line(capsys)
    assert main(["fly"]) == 2
    assert "invalid choice: 'fly'" in one_line(capsys)


def test_help_still_exits_zero(capsys):
    with pytest.raises(SystemExit) as info:
        main(["run", "--help"])
    assert info.value.code == 0 and "--debug" in capsys.readouterr().out


def test_a_deliberate_error_with_debug_shows_its_traceback_and_keeps_status_2(capsys):
    assert main(["--debug", "run", "--quiet", "--queries", "15"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.endswith("error: --queries 15 is not a multiple of --batch-size 10\n")


def test_a_missing_user_file_is_one_line(tmp_path, capsys):
    assert main(["render", "--pool", str(tmp_path / "nothing"), "--query", "0", "--out", "x.gif"]) == 2
    one_line(capsys)


def test_a_plain_import_error_is_a_bug_not_a_usage_error(monkeypatch, capsys):
    from torchpref.cli import run

    def broken(args):
        import torchpref_no_such_module  # noqa: F401

    monkeypatch.setattr(run, "execute", broken)
    assert main(["run", *SMALL]) == 1
    err = one_line(capsys)
    assert err.startswith("error: internal error: ModuleNotFoundError: No module named")


def test_interrupt_is_status_130(monkeypatch, capsys):
    from torchpref.cli import run

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(run, "execute", interrupted)
    assert main(["run", *SMALL]) == 130
    assert one_line(capsys) == "error: interrupted"


# ---- missing optional extras -------------------------------------------------------------------
def test_a_missing_extra_is_a_missing_dependency_error_with_the_install_hint(monkeypatch):
    from torchpref.envs import mountain_car

    monkeypatch.setitem(sys.modules, "gymnasium", None)  # makes `import gymnasium` fail
    with pytest.raises(MissingDependencyError, match=r'install it with: pip install "torchpref\[envs\]"'):
        mountain_car._gymnasium()
    with pytest.raises(ImportError):  # still an ImportError for callers that catch that
        mountain_car._gymnasium()


def test_a_missing_extra_through_the_cli_is_one_line_with_status_2(tmp_path, monkeypatch, capsys):
    pool_dir = tmp_path / "driver"
    assert main(["pool", "--task", "driver", "--size", "4", "--out", str(pool_dir)]) == 0
    capsys.readouterr()
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        status = main(["render", "--pool", str(pool_dir), "--query", "0", "--out", str(tmp_path / "q.mp4")])
    assert status == 2
    assert 'install it with: pip install "torchpref[video]"' in one_line(capsys)
