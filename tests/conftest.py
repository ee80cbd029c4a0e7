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
# torch picks its vector kernels by the CPU, and AVX-512's sums differ from AVX2's in the last
# bits (seen: a golden run's values at the 10th digit); the golden files were written with AVX2's
# (tests/golden/cases.py), so every test process runs them, whatever the machine offers.
os.environ.setdefault("ATEN_CPU_CAPABILITY", "avx2")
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


# The default sampler's draw is about 600 steps whatever M (300 of warm-up, 30 per kept sample of
# each chain). A test that checks plumbing (two paths give the same batches, a run resumes
# exactly, a study round ends) rather than the posterior passes this as a learner's
# sampler_options: 200 steps, 100 of them warm-up. Tests of the sampler and the goldens keep
# the defaults.
SHORT_SAMPLER = {"warmup": 100, "thin": 10}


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


def _files_of(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def driver_pool(tmp_path_factory) -> Path:
    """The study tests' small Driver pool (8 trajectories, 28 pairs, seed 0), built once per test
    process: its folder, READ-ONLY for every test (studies and learners load it; a test that
    writes into a pool builds its own). Checked unchanged, file by file, after the session: a
    test that wrote into it fails there (an error in this fixture's teardown)."""
    from torchpref import QueryPool, envs

    directory = tmp_path_factory.mktemp("shared_pool") / "driver"
    QueryPool.build(envs.make("driver"), directory, pairs_from=8, seed=0, progress=False)
    built = _files_of(directory)
    yield directory
    after = _files_of(directory)
    changed = sorted(set(built) ^ set(after) | {name for name in built if after.get(name) != built[name]})
    assert not changed, f"a test changed the shared driver_pool (conftest), which is read-only: {changed}"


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


def fork_server() -> int:
    """The process id of this test process's fork server (torchpref.workers), started if it is
    not running: a fork of this process forks its workers from it (no server of its own)."""
    import multiprocessing.forkserver

    from torchpref.workers import worker_context

    worker_context()  # the server's imports
    multiprocessing.forkserver.ensure_running()
    return multiprocessing.forkserver._forkserver._forkserver_pid


def _process_stats() -> list[tuple[int, list[str]]]:
    """``(pid, fields)`` of every process (Linux /proc): the fields of ``/proc/PID/stat`` after
    its command name, from the state (then ppid, pgrp, session, ...)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            out.append((int(stat.parent.name), stat.read_text().rsplit(")", 1)[1].split()))
        except (OSError, IndexError):
            continue  # ended meanwhile
    return out


def worker_processes(pid: int) -> list[tuple[int, str]]:
    """``(pid, command line)`` of the live worker processes that process ``pid``'s pools run:
    the children of its fork server (torchpref.workers) and any children it spawned (Linux /proc).
    """

    def children(parent: int) -> list[tuple[int, str]]:
        out = []
        for child, fields in _process_stats():
            if int(fields[1]) == parent and fields[0] != "Z":
                with contextlib.suppress(OSError):  # ended meanwhile
                    out.append((child, Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")))
        return [(child, cmd.decode()) for child, cmd in out]

    workers = []
    for child, cmd in children(pid):
        if "multiprocessing.forkserver" in cmd:
            workers += children(child)
        elif "spawn_main" in cmd:
            workers.append((child, cmd))
    return workers


def _command_in_fork(args: list[str], out_fd: int, read_fd: int, err_path: str | None) -> None:
    os.close(read_fd)
    os.dup2(out_fd, 1)
    os.close(out_fd)
    os.dup2(os.open(err_path or os.devnull, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600), 2)
    sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), line_buffering=True)
    sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), line_buffering=True)
    from torchpref.cli import main

    try:
        status = main(args)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    sys.exit(status)


class CommandFork:
    """``torchpref ARGS`` (``torchpref.cli.main``) in a fork of this test process, read like a
    ``subprocess.Popen`` started with ``stdout=PIPE, text=True``.

    For a server a test talks to, stops or SIGKILLs (``torchpref study serve``): the fork has
    imported torch and torchpref already, so each start costs no interpreter start or torch
    import (2 to 3 CPU s). ``stdout`` is a text pipe of what the command prints; its stderr is
    appended to ``stderr`` (a path; default ``/dev/null``); ``workers=False`` for a command that
    starts no worker process (``--rounds thread``), else this process's fork server is started
    first, for the fork to share; ``pid``, ``poll()``, ``wait(timeout)``
    (``subprocess.TimeoutExpired`` after ``timeout``), ``send_signal``, ``terminate``, ``kill``
    and ``returncode`` are a ``Popen``'s (``-N`` after signal N). A test of the installed
    command, of its interpreter's start or of its imports starts a real subprocess instead.
    """

    def __init__(self, args, stderr=None, workers=True):
        if workers:  # the command's worker processes (a study's round process) fork from this one's
            fork_server()
        read_fd, write_fd = os.pipe()
        self.args = ["torchpref", *map(str, args)]
        self._process = forked(_command_in_fork, self.args[1:], write_fd, read_fd, stderr and str(stderr))
        os.close(write_fd)
        self.pid = self._process.pid
        self.stdout = io.TextIOWrapper(io.FileIO(read_fd, "r"))
        self.returncode = None

    def poll(self):
        if self.returncode is None and not self._process.is_alive():
            self.returncode = self._process.exitcode
        return self.returncode

    def wait(self, timeout=None):
        import subprocess

        self._process.join(timeout)
        if self.poll() is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        import signal

        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        import signal

        self.send_signal(signal.SIGKILL)


# ---- a fresh process without a second torch import: run_fresh(code, *args) ------------------
# One process per test process (per xdist worker), the suite's one "zygote": started at the first
# call with this process's environment, it imports torch and nothing else; each call runs in a
# fork of it, with the call's environment (in place of this process's), folder, stdin from
# /dev/null and its output to files. A fork of it has imported no torchpref module, no MuJoCo
# and no TensorBoard: what a new `python -c` has, less torch's import. The docs' examples, the
# quickstart's commands and the README's example run in it too, with a user's environment
# (tests/test_docs_examples.py, tests/test_readme.py).
_FRESH = """
import json, os, sys
import torch
for line in sys.stdin:
    job = json.loads(line)
    pid = os.fork()
    if pid == 0:
        status = 1
        try:
            os.chdir(job["cwd"])
            os.environ.clear()
            os.environ.update(job["env"])
            import tempfile
            tempfile.tempdir = None  # from TMPDIR again
            for fd, name in ((1, "out"), (2, "err")):
                os.dup2(os.open(job[name], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), fd)
            os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
            sys.stdin, sys.argv = open(os.devnull), ["-c", *job["args"]]
            exec(compile(job["code"], "<string>", "exec"), {"__name__": "__main__"})
            status = 0
        except SystemExit as stop:
            if isinstance(stop.code, int) or stop.code is None:
                status = stop.code or 0
            else:
                print(stop.code, file=sys.stderr)
        except BaseException:
            import traceback
            traceback.print_exc()
        finally:
            import atexit
            atexit._run_exitfuncs()  # as at a process's end
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(status)
    _, status, usage = os.wait4(pid, 0)
    print(json.dumps({"status": status, "cpu": usage.ru_utime + usage.ru_stime}), flush=True)
"""
_fresh: list = []  # the forking process, once started
_FORKS_CPU = [0.0]  # CPU seconds of the forks, counted in the test that ran each (TORCHPREF_TEST_TIMES)


def _close_fresh() -> None:
    if _fresh:
        proc = _fresh.pop()
        proc.stdin.close()
        proc.wait()


def run_fresh(code: str, *args: str, env=None, cwd=None, timeout: float = 120):
    """``python -c CODE ARGS`` as a new interpreter runs it, in a fork of a process that has only
    imported torch: a ``subprocess.CompletedProcess`` (text ``stdout`` and ``stderr``).

    For the checks that need a process of their own (import side effects, a user's environment,
    a saved file loaded elsewhere) without paying torch's import (2 to 4 CPU s) again. ``env``
    (default: this process's) and ``cwd`` are the new process's; variables read at torch's
    import (``OMP_NUM_THREADS``) are the suite's. The installed command, exit codes after a
    signal and interpreter shutdown still need ``subprocess``.
    """
    import json
    import select
    import signal
    import subprocess

    if not _fresh:
        atexit.register(_close_fresh)  # once per process started (a timeout kills it)
        _fresh.append(
            subprocess.Popen(
                [sys.executable, "-c", _FRESH],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                start_new_session=True,
            )  # fmt: skip
        )
    proc = _fresh[0]
    with tempfile.TemporaryDirectory(prefix="torchpref-fresh-") as folder:
        out, err = Path(folder) / "out", Path(folder) / "err"
        job = {"code": code, "args": list(args), "env": dict(os.environ if env is None else env),
               "cwd": str(cwd or os.getcwd()), "out": str(out), "err": str(err)}  # fmt: skip
        proc.stdin.write(json.dumps(job) + "\n")
        proc.stdin.flush()
        if not select.select([proc.stdout], [], [], timeout)[0]:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            _fresh.clear()
            raise subprocess.TimeoutExpired(["python", "-c", code], timeout)
        answer = json.loads(proc.stdout.readline())
        _FORKS_CPU[0] += answer["cpu"]
        status = os.waitstatus_to_exitcode(answer["status"])
        command = ["python", "-c", code, *args]
        return subprocess.CompletedProcess(command, status, out.read_text(), err.read_text())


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
# (benchmarks/suite_times.py), wall seconds under three workers on two cores, a group's files
# summed; order within a file is kept. A group (GROUPS below) runs where its first file stands:
# the Ray group (67 s) at test_reproduce.py, the run_fresh group (42 s) at test_docs_examples.py,
# the browser group (32 s) at test_study_page.py. Files not named run after these, by name.
LONGEST_FIRST = (
    "test_reproduce.py",  # the Ray group
    "test_posterior.py",  # 57 s
    "test_docs_examples.py",  # the run_fresh group
    "test_study_page.py",  # the browser group
    "test_features.py",  # 30 s
    "test_optim.py",
    "test_person_model.py",
    "test_pool_ray.py",
    "test_cli_interrupt.py",
    "test_docs_site.py",
    "test_study_report.py",
    "test_envs.py",  # 10 s
    "test_study.py",
    "test_cli.py",
    "test_study_clips.py",
    "test_pool_integrity.py",
    "test_study_terminal.py",
    "test_mountain_car.py",
    "test_doctests.py",
    "test_pool.py",
    "test_study_rounds.py",
    "test_study_server.py",
    "test_workers.py",
    "test_posterior_population.py",  # 6 s
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


# ---- files that share a costly thing run on one worker, one after the other -----------------
# `--dist loadfile` hands each file to one xdist worker; the files of a group below go to one
# worker together (in LONGEST_FIRST's order), so that what they share (one Chromium, one Ray
# head) is started once there and stopped after the group's last test (`group_resource`). The
# files that call run_fresh share its process (2 to 3 CPU s to start, once in each worker).
GROUPS = {
    "test_study_browser.py": "browser", "test_study_page.py": "browser", "test_study_learned.py": "browser",
    "test_reproduce.py": "ray", "test_study_ray.py": "ray",
    **dict.fromkeys(("test_docs_examples.py", "test_readme.py", "test_headless.py", "test_packaging.py",
                     "test_resume.py", "test_callbacks.py", "test_cli_fast.py", "test_tosser.py"), "fresh"),
}  # fmt: skip


@pytest.hookimpl(optionalhook=True)  # a hook of pytest-xdist: no error when it is not loaded
def pytest_xdist_make_scheduler(config, log):
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class GroupedFileScheduling(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            path = nodeid.split("::", 1)[0]
            return GROUPS.get(path.rsplit("/", 1)[-1], path)

    # xdist hands out the files with the most tests first unless told not to (its
    # --no-loadscope-reorder): test_selectors' 272 quick tests before the Ctrl-C test's 14 s,
    # which then ran last while the other workers had finished. Ours go in LONGEST_FIRST's order.
    config.option.loadscopereorder = False
    return GroupedFileScheduling(config, log)


_GROUP_RESOURCES: dict[str, tuple] = {}  # group -> (value, stop)


def group_resource(group: str, start):
    """``start()``'s value, started at the first call in this test process and kept for the
    group's files; ``start`` returns ``(value, stop)`` and ``stop()`` runs after the group's
    last test (once its module fixtures are torn down), or at the session's end."""
    if group not in _GROUP_RESOURCES:
        _GROUP_RESOURCES[group] = start()
    return _GROUP_RESOURCES[group][0]


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item, nextitem):
    for group in list(_GROUP_RESOURCES):
        if nextitem is None or GROUPS.get(nextitem.path.name) != group:
            _GROUP_RESOURCES.pop(group)[1]()


# ---- one Chromium for the browser files: the `browser` fixture ------------------------------
BROWSER_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run", "--disable-quic",
]  # fmt: skip


def chromium_path() -> str | None:
    """Debian's ``chromium`` (``.ci/run`` installs it; never ``playwright install``), or None."""
    return "/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else shutil.which("chromium")


def _start_chromium():
    sync_api = pytest.importorskip("playwright.sync_api", reason="the browser tests need playwright")
    playwright = sync_api.sync_playwright().start()
    try:
        launched = playwright.chromium.launch(
            executable_path=chromium_path(), headless=True, args=BROWSER_ARGS, timeout=30_000
        )
    except BaseException:
        playwright.stop()
        raise

    def stop():
        try:
            launched.close()
        finally:
            playwright.stop()

    return launched, stop


@pytest.fixture
def browser():
    """A headless Chromium (Playwright's ``Browser``) that the browser files share: started at the
    first test that asks for it, closed after the last test of the "browser" group (``GROUPS``).

    Each test opens its own pages with ``browser.new_page()`` (each a fresh context: no cookies
    or storage from another test).
    """
    return group_resource("browser", _start_chromium)


# ---- one Ray head for the Ray files: the `ray_head` fixture ---------------------------------
def free_port() -> int:
    """A TCP port on 127.0.0.1 that the system reports free."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session_members(sid: int) -> list[int]:
    """The processes in session ``sid`` (the head's own session: what it started)."""
    return [pid for pid, fields in _process_stats() if int(fields[3]) == sid]


def _start_ray_head():
    import signal
    import subprocess
    import time

    exe = Path(sys.executable).with_name("ray")  # the ray extra installs the command beside python
    assert exe.exists(), f"no {exe}: install the ray extra"
    temp = tempfile.mkdtemp(prefix="tpray", dir="/tmp")  # short: Ray's socket paths have a limit
    port = free_port()
    ports = {p: free_port() for p in ("ray-client-server", "dashboard", "dashboard-agent-listen")}
    log = os.path.join(temp, "start.log")
    with open(log, "w") as out:  # the head keeps its own copy of the file
        head = subprocess.Popen(
            [str(exe), "start", "--head", "--block", "--node-ip-address=127.0.0.1", f"--port={port}",
             "--num-cpus=1", "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}",
             "--object-store-memory=100000000", *(f"--{p}-port={n}" for p, n in ports.items()),
             "--no-monitor", "--include-log-monitor=false"],  # no autoscaler, no log copies: 2 CPU s less
            env=dict(os.environ, RAY_USAGE_STATS_ENABLED="0"),  # with the first user's TORCHPREF_CACHE
            stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip

    def stop():
        head.send_signal(signal.SIGTERM)  # --block: it stops what it started
        try:
            head.wait(30)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait()
        for pid in _session_members(head.pid):  # anything left of that cluster
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp, ignore_errors=True)

    deadline = time.monotonic() + 60
    while not os.path.exists(os.path.join(temp, "ray_current_cluster")):
        if head.poll() is not None or time.monotonic() > deadline:
            said = Path(log).read_text()[-3000:]  # before stop() removes the folder
            stop()
            pytest.fail("ray start --head did not come up:\n" + said)
        time.sleep(0.2)
    return (f"127.0.0.1:{port}", head, Path(temp)), stop


@pytest.fixture
def ray_head():
    """A Ray head (``ray start --head`` on 127.0.0.1, one CPU, in its own session and temp dir)
    that the Ray files share: ``(address, its ray start --block process, its temp dir)``.

    Started at the first test that asks for it with that test's environment (its
    ``TORCHPREF_CACHE``: the cluster's workers read pools from there) and stopped after the
    last test of the "ray" group (``GROUPS``) by signalling its session only (``ray stop``
    would stop every Ray of this user). Tests join it with ``address=`` and leave it running.
    """
    return group_resource("ray", _start_ray_head)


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
        forks = _FORKS_CPU[0] + _fork_server_cpu()
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime + forks

    wall, start, machine = time.perf_counter(), cpu(), _machine_cpu()
    yield
    wall, start, machine = time.perf_counter() - wall, cpu() - start, _machine_cpu() - machine
    entry = _TIMES.setdefault(item.path.name, [0, 0.0, 0.0, {}])
    entry[0] += 1
    entry[1] += wall
    entry[2] += start
    entry[3][item.nodeid] = [round(wall, 3), round(start, 3), round(machine, 2)]


_SERVER_CPU: dict[int, float] = {}  # fork server pid -> its CPU seconds and its ended workers'


def _fork_server_cpu() -> float:
    """CPU seconds of this process's fork servers so far, their ended workers' included (the
    pools' workers fork from one, torchpref.workers: their CPU is not this process's children's)."""
    server = getattr(sys.modules.get("multiprocessing.forkserver"), "_forkserver", None)  # no import
    pid = getattr(server, "_forkserver_pid", None)
    if pid is not None:
        try:  # utime, stime, cutime, cstime (/proc/PID/stat fields 14 to 17)
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            _SERVER_CPU[pid] = sum(map(int, fields[11:15])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError):
            pass
    return sum(_SERVER_CPU.values())


def _machine_cpu() -> float:
    """Busy CPU seconds of the whole machine so far (/proc/stat; 0 where there is none): in a
    run on one process it shows what a test's counted CPU misses (daemons such as a Ray head's,
    a browser, servers it does not wait for)."""
    try:
        with open("/proc/stat") as stat:
            user, nice, system, _idle, _iowait, irq, softirq = map(int, stat.readline().split()[1:8])
    except (OSError, ValueError):
        return 0.0
    return (user + nice + system + irq + softirq) / os.sysconf("SC_CLK_TCK")


def pytest_sessionfinish(session):
    folder = os.environ.get("TORCHPREF_TEST_TIMES")
    if folder and _TIMES:
        import json
        import resource

        if _fresh:  # run_fresh's forking process: its own CPU (its forks are counted in their tests)
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            _close_fresh()
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime - _FORKS_CPU[0]
            _TIMES["(run_fresh's process)"] = [0, 0.0, cpu, {}]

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
