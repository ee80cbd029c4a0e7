"""Shared test set-up: one torch thread, headless rendering, small fixtures.

``make test`` runs the suite on every core (pytest-xdist, ``-n auto``): each worker is its own
process with this set-up, its own temporary folders (``tmp_path``) and its own pool cache, so
tests never share a cache folder or a lock with another worker.
"""

import atexit
import contextlib
import importlib.util
import io
import os
import shlex
import shutil
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# One pool cache per test process (per xdist worker), removed at exit: the suite never writes to
# the user's ~/.cache/torchpref, and two workers never build into one cache folder.
_CACHE = tempfile.mkdtemp(prefix="torchpref-test-cache-")
os.environ["TORCHPREF_CACHE"] = _CACHE
atexit.register(shutil.rmtree, _CACHE, True)

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


def unit_rows(M: int, d: int, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(M, d, generator=g, dtype=dtype)
    return w / w.norm(dim=1, keepdim=True)


def random_pool(K: int = 500, d: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``psi [K, d]`` and objective-like ``values [K]`` for selector tests."""
    g = torch.Generator().manual_seed(seed)
    psi = torch.rand(K, d, generator=g) * 2 - 1
    values = torch.rand(K, generator=g)
    return psi, values


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(0)


ROOT = Path(__file__).resolve().parents[1]


def installed_command() -> str:
    """The ``torchpref`` console script that pip installed beside this Python (its path).

    The tests of "the installed command" run it, not ``python -m torchpref.cli``: a broken entry
    point in ``pyproject.toml`` fails them.
    """
    path = Path(sys.executable).with_name("torchpref")
    assert path.is_file(), f"no console script {path}: install the package (pip install -e .)"
    return str(path)


def run_cli(*args: str) -> str:
    """``torchpref ARGS`` in this process, without a new interpreter: its stdout.

    Fails the test, with both outputs, unless the command returns 0. For building pools and
    studies and for checking what a command prints; a test of the installed command itself,
    of an exit status after a signal or of a fresh process's environment starts a subprocess.
    """
    from torchpref.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(list(args))
    assert status == 0, f"torchpref {shlex.join(args)} returned {status}:\n{out.getvalue()}\n{err.getvalue()}"
    return out.getvalue()


def forked(target, *args):
    """``target(*args)`` started in a fork of this test process: a ``multiprocessing.Process``.

    No new interpreter, so no second import of torch (2 to 4 CPU seconds each): for the tests of
    several processes at once or of a process that is killed, where a fresh interpreter is not
    what they check. Its ``exitcode`` reads as a ``Popen``'s ``returncode``: 0 when ``target``
    returns, the code of a ``SystemExit``, 1 after another exception (its traceback on stderr),
    ``-N`` after signal N. Join it (or kill it) before the test ends.
    """
    import multiprocessing

    process = multiprocessing.get_context("fork").Process(target=target, args=args)
    process.start()
    return process


@contextlib.contextmanager
def script_module(relative_path: str, name: str):
    """A script of the repository (``benchmarks/...``, ``experiments/...``) imported as ``name``.

    It is registered in ``sys.modules`` while in use (dataclasses look their module up there).
    """
    spec = importlib.util.spec_from_file_location(name, ROOT / relative_path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(name, None)


# The files that take longest run first, so that the xdist workers finish together (a long file
# started last would leave one core idle while it runs). Measured with TORCHPREF_TEST_TIMES
# (benchmarks/suite_times.py), wall seconds under two workers; order within a file is kept.
LONGEST_FIRST = (
    "test_posterior.py",
    "test_reproduce.py",
    "test_docs_examples.py",
    "test_features.py",
    "test_person_model.py",
    "test_pool_integrity.py",
    "test_resume.py",
    "test_pool.py",
    "test_cli_interrupt.py",
    "test_study.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


# ---- per-file times: TORCHPREF_TEST_TIMES=FOLDER --------------------------------------------
# With TORCHPREF_TEST_TIMES set, each test process (each xdist worker) writes one JSON file to
# that folder: per test file, its tests, wall seconds and CPU seconds (this process's and the
# children's it waited for: the subprocesses and servers a test starts). CPU time hardly changes
# when other jobs share the machine, wall time does. `benchmarks/suite_times.py` prints the table.
# Each test's own pair (wall, CPU) is kept too: `suite_times.py --tests N` lists the costliest.
_TIMES: dict[str, list] = {}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not os.environ.get("TORCHPREF_TEST_TIMES"):
        yield
        return
    import resource
    import time

    def cpu() -> float:
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    wall, start = time.perf_counter(), cpu()
    yield
    wall, start = time.perf_counter() - wall, cpu() - start
    entry = _TIMES.setdefault(item.path.name, [0, 0.0, 0.0, {}])
    entry[0] += 1
    entry[1] += wall
    entry[2] += start
    entry[3][item.nodeid] = [round(wall, 3), round(start, 3)]


def pytest_sessionfinish(session):
    folder = os.environ.get("TORCHPREF_TEST_TIMES")
    if folder and _TIMES:
        import json

        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        Path(folder).mkdir(parents=True, exist_ok=True)
        files = {
            name: {"tests": n, "wall_s": w, "cpu_s": c, "per_test": each}
            for name, (n, w, c, each) in _TIMES.items()
        }
        (Path(folder) / f"{worker}-{os.getpid()}.json").write_text(json.dumps(files, indent=1))


# ---- under CI, a skip is a failure unless it is for the missing GPU ------------------------
# A broken install must not turn into skips and a green run: with CI set (``.ci/run`` sets it),
# every skip whose reason is not "needs a CUDA GPU" fails its test (or its file, for a skip at
# import time), naming the reason.
ALLOWED_SKIP = "needs a CUDA GPU"


def _skip_reason(report) -> str:
    longrepr = report.longrepr
    return longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)


def _fail_a_skip_under_ci(report) -> None:
    if not os.environ.get("CI") or not report.skipped or hasattr(report, "wasxfail"):
        return
    reason = _skip_reason(report)
    if ALLOWED_SKIP not in reason:
        report.outcome = "failed"
        report.longrepr = f"skipped under CI ({ALLOWED_SKIP!r} is the only skip allowed there): {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_a_skip_under_ci(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_a_skip_under_ci(outcome.get_result())
