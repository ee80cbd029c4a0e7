"""The docs' examples run as a user runs them, and print what the docs say.

(The README's example runs in ``tests/test_readme.py``, in the same way: a fresh process with a
user's environment, its printed line checked, and its queries compared with ``torchpref run``'s.)

A ```` ```python ```` block counts as an example when it starts with an import; the other blocks
are signatures (``fn(psi: Tensor [K, d], ...) -> ...``) and are only listed. Each page's examples
run in a process of their own, in a fresh folder, with a user's environment: the project's
``python`` first on PATH (as after ``source .venv/bin/activate``), a fresh HOME, and none of the
suite's variables (no MUJOCO_GL, SDL_VIDEODRIVER or TORCHPREF_CACHE); only OMP_NUM_THREADS=1 is
kept, the suite's one torch thread. That process is a fork of one started with that environment
that has imported torch and nothing else (torch's import, 1.5 CPU seconds, once instead of once a
page; no torchpref module, no MuJoCo: a page's own imports still choose MuJoCo's headless
backend). Each example runs in a namespace of its own. Where the page
says "It prints `...`" after an example, the last line the example printed must be that line, its
numbers within ``PRINT_TOL``.

The quickstart's ```` ```bash ```` blocks of ``torchpref`` commands run too, one after the other
in a fresh folder with a user's environment (its install block, ``make`` and ``pip``, does not):
the last command of a block with the installed ``torchpref`` command, the others with the same
arguments in forks of that process (the console script is the same for every command).
"""

import importlib
import json
import os
import re
import select
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import installed_command

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted((ROOT / "docs").glob("*.md"))  # the README's example: tests/test_readme.py
NEEDS = {"tasks_mujoco.md": "mujoco"}  # the envs extra: imported here, so a missing one fails
QUICKSTART = ROOT / "docs" / "quickstart.md"
COMMAND_SECONDS = 240  # per command of the quickstart (each takes a few seconds)
PAGE_SECONDS = 600  # all the examples of one page
PRINT_TOL = 0.005  # a documented figure of 3 decimals: the printed one within half a hundredth
NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def blocks():
    for path in FILES:
        text = path.read_text()
        for i, m in enumerate(re.finditer(r"```python\n(.*?)```", text, re.S)):
            code = m.group(1)
            if code.lstrip().startswith(("import ", "from ")):
                documented = re.match(r"\s*It prints `([^`]*)`", text[m.end() :])
                yield pytest.param(path, i, documented and documented.group(1), id=f"{path.name}[{i}]")


EXAMPLES = list(blocks())


WRITES = {("own_task.md", 0): ["pendulum_best.gif"]}  # files an example writes to its temp folder
# Lines an example must print (a regular expression), and where MuJoCo had to find a headless
# backend by itself (MUJOCO_GL unset, as in a user's shell): the one it chose, after the example.
PRINTS = {("own_task.md", 0): r"alignment after 100 answers: -?\d\.\d{3}"}
HEADLESS = {("own_task.md", 0): ("egl", "osmesa")}


def user_env(home: Path, temp: Path | None = None) -> dict[str, str]:
    """A user's shell after ``source .venv/bin/activate``: nothing of the test harness.

    ``temp`` (``TMPDIR``) keeps what an example writes to the temporary folder inside the test's.
    """
    bin_dir = str(Path(sys.executable).parent)
    env = {
        "PATH": os.pathsep.join([bin_dir, "/usr/local/bin", "/usr/bin", "/bin"]),
        "VIRTUAL_ENV": str(Path(bin_dir).parent),
        "HOME": str(home),
        "LANG": "C.UTF-8",
        "OMP_NUM_THREADS": "1",
    }
    return env if temp is None else {**env, "TMPDIR": str(temp)}


# Runs the page's examples given as files, each in a fresh namespace, in this process; one line
# "@@ <index> ok <MUJOCO_GL>" or "@@ <index> failed <MUJOCO_GL>" after each, the traceback on
# stderr.
RUNNER = """
import os, runpy, sys, traceback
for index, script in zip(sys.argv[1::2], sys.argv[2::2]):
    try:
        runpy.run_path(script, run_name="__main__")
        outcome = "ok"
    except BaseException:
        traceback.print_exc()
        outcome = "failed"
    print(f"@@ {index} {outcome} {os.environ.get('MUJOCO_GL', '-')}", flush=True)
"""
# The process the pages are forked from: it imports torch, then for each JSON line on stdin runs
# RUNNER in a fork (in the page's folder, with its HOME and TMPDIR, stdout and stderr to files)
# and answers one line when that fork has ended.
ZYGOTE = """
import json, os, sys
import torch
for line in sys.stdin:
    job = json.loads(line)
    pid = os.fork()
    if pid == 0:
        status = 1
        try:
            os.chdir(job["work"])
            os.environ.update(HOME=job["home"], TMPDIR=job["work"])
            import tempfile
            tempfile.tempdir = None  # from TMPDIR again
            for fd, name in ((1, "out"), (2, "err")):
                os.dup2(os.open(job[name], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), fd)
            os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
            sys.stdin, sys.argv = open(os.devnull), ["-c", *job["args"]]
            exec(compile(job["runner"], "<runner>", "exec"), {"__name__": "__main__"})
            status = 0
        except SystemExit as stop:  # a command's exit status
            status = stop.code if isinstance(stop.code, int) else int(stop.code is not None)
        finally:
            import atexit
            atexit._run_exitfuncs()  # as at a process's end (its workers joined, files closed)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(status)
    _, status = os.waitpid(pid, 0)
    print(json.dumps({"status": status}), flush=True)
"""


class Zygote:
    """ZYGOTE as a subprocess with a user's environment (its own session, killed whole on a timeout)."""

    def __init__(self, folder: Path):
        (folder / "home").mkdir()
        self.proc = subprocess.Popen(
            [sys.executable, "-c", ZYGOTE], cwd=folder, env=user_env(folder / "home", temp=folder),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True,
        )  # fmt: skip

    def run(self, job: dict, timeout: float) -> int:
        """Run one page's job; the wait status of its fork."""
        self.proc.stdin.write(json.dumps(job) + "\n")
        self.proc.stdin.flush()
        if not select.select([self.proc.stdout], [], [], timeout)[0]:
            os.killpg(self.proc.pid, signal.SIGKILL)
            raise AssertionError(f"the page's examples did not finish within {timeout} s")
        line = self.proc.stdout.readline()
        assert line, f"the process the pages are forked from ended (status {self.proc.wait()})"
        return json.loads(line)["status"]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.proc.stdout.close()


@pytest.fixture(scope="module")
def zygote(tmp_path_factory):
    z = Zygote(tmp_path_factory.mktemp("zygote"))
    try:
        yield z
    finally:
        z.close()


_pages: dict[Path, dict] = {}


def run_page(path: Path, tmp_path_factory, zygote: Zygote) -> dict:
    """Each example's printed lines and outcome, the page's examples run once in one process."""
    if path not in _pages:
        folder = tmp_path_factory.mktemp(path.stem)
        (folder / "home").mkdir()
        work = folder / "work"
        work.mkdir()
        args = []
        for i, m in enumerate(re.finditer(r"```python\n(.*?)```", path.read_text(), re.S)):
            if any(p.values[:2] == (path, i) for p in EXAMPLES):
                script = folder / f"example_{i}.py"
                script.write_text(m.group(1))
                args += [str(i), str(script)]
        out, err = folder / "stdout.txt", folder / "stderr.txt"
        job = {"work": str(work), "home": str(folder / "home"), "out": str(out), "err": str(err),
               "args": args, "runner": RUNNER}  # fmt: skip
        status = zygote.run(job, PAGE_SECONDS)
        stdout, stderr = out.read_text(), err.read_text()
        if status != 0:
            stderr += f"\n(the page's process ended with wait status {status})"
        results, printed = {}, []
        for line in stdout.splitlines():
            marker = re.fullmatch(r"@@ (\d+) (ok|failed) (\S+)", line)
            if marker:
                results[int(marker.group(1))] = (marker.group(2), printed, marker.group(3))
                printed = []
            else:
                printed.append(line)
        _pages[path] = {"results": results, "stderr": stderr, "work": work}
    return _pages[path]


def same_line(printed: str, documented: str) -> bool:
    """The words equal, each number within PRINT_TOL of the documented one."""
    if NUMBER.split(printed) != NUMBER.split(documented):
        return False
    pairs = zip(NUMBER.findall(printed), NUMBER.findall(documented))
    return all(abs(float(a) - float(b)) <= PRINT_TOL for a, b in pairs)


def test_the_readme_and_the_docs_have_examples():
    names = {p.values[0].name for p in EXAMPLES}
    assert {"nonbatch.md", "selectors.md", "tasks.md", "quickstart.md"} <= names
    documented = {p.values[0].name for p in EXAMPLES if p.values[2]}
    assert {"own_data.md"} <= documented  # the pages that state a printed line


def test_a_printed_line_is_compared_word_for_word_and_figure_by_figure():
    assert same_line("100 queries, alignment 0.883", "100 queries, alignment 0.881")
    assert not same_line("100 queries, alignment 0.905", "100 queries, alignment 0.966")
    assert not same_line("100 queries, alignment -0.881", "100 queries, alignment 0.881")
    assert not same_line("90 queries, alignment 0.881", "100 queries, alignment 0.881")
    assert not same_line("100 answers, alignment 0.881", "100 queries, alignment 0.881")


@pytest.mark.slow
@pytest.mark.parametrize("path, index, documented", EXAMPLES)
def test_example_runs(path, index, documented, tmp_path_factory, zygote):
    if path.name in NEEDS:
        importlib.import_module(NEEDS[path.name])
    page = run_page(path, tmp_path_factory, zygote)
    outcome, printed, mujoco_gl = page["results"].get(index, ("did not finish", [], None))
    assert outcome == "ok", f"{path.name}[{index}] {outcome}:\n{page['stderr'][-4000:]}"
    if documented:
        assert printed, f"{path.name}[{index}] printed nothing; the page says it prints {documented!r}"
        assert same_line(printed[-1], documented), f"printed {printed[-1]!r}, the page says {documented!r}"
    for name in WRITES.get((path.name, index), []):
        assert (page["work"] / name).stat().st_size > 0, name
    if (path.name, index) in PRINTS:
        assert any(re.search(PRINTS[path.name, index], line) for line in printed), printed
    if (path.name, index) in HEADLESS:
        assert mujoco_gl in HEADLESS[path.name, index], f"MUJOCO_GL={mujoco_gl} after the example"


def shell_blocks(path: Path) -> list[list[str]]:
    """The ``torchpref`` command lines of each ```` ```bash ```` block of ``path`` that has any."""
    found = []
    for m in re.finditer(r"```bash\n(.*?)```", path.read_text(), re.S):
        lines = [shlex.split(line, comments=True) for line in m.group(1).splitlines()]
        lines = [words for words in lines if words]
        if any(words[0] == "torchpref" for words in lines):
            assert all(words[0] == "torchpref" for words in lines), f"not only torchpref commands: {lines}"
            found.append(lines)
    return found


def test_the_quickstart_has_commands():
    assert shell_blocks(QUICKSTART), "the quickstart shows no torchpref command"


# A quickstart command run in a fork of the zygote: `torchpref ARGS` as the console script runs it.
COMMAND = "import sys\nfrom torchpref.cli import main\nsys.exit(main(sys.argv[1:]))\n"


@pytest.mark.slow
@pytest.mark.parametrize(
    "block", range(len(shell_blocks(QUICKSTART))), ids=lambda i: f"quickstart.md[bash {i}]"
)
def test_quickstart_commands_run(block, tmp_path, zygote):
    # One after the other in one folder with a user's environment. The last command of a block
    # runs as typed, the installed `torchpref` from PATH; the others run the same arguments in a
    # fork of the zygote (torch imported once, not once a command); the console script is the
    # same for every command.
    (tmp_path / "home").mkdir()
    env = user_env(tmp_path / "home")
    lines = shell_blocks(QUICKSTART)[block]
    for n, words in enumerate(lines):
        if n < len(lines) - 1:
            out, err = tmp_path / f"stdout{n}.txt", tmp_path / f"stderr{n}.txt"
            job = {"work": str(tmp_path), "home": str(tmp_path / "home"), "out": str(out), "err": str(err),
                   "args": words[1:], "runner": COMMAND}  # fmt: skip
            status = os.waitstatus_to_exitcode(zygote.run(job, COMMAND_SECONDS))
            output = (out.read_text(), err.read_text())
        else:
            command = [installed_command(), *words[1:]]  # `torchpref` from PATH, as typed
            done = subprocess.run(
                command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=COMMAND_SECONDS
            )
            status, output = done.returncode, (done.stdout, done.stderr)
        assert status == 0, f"{shlex.join(words)} failed:\n{output[0]}\n{output[1]}"
