"""The docs' examples run as a user runs them, and print what the docs say.

(The README's example runs in ``tests/test_readme.py``, in the same way: a fresh process with a
user's environment, its printed line checked, and its queries compared with ``torchpref run``'s.)

A ```` ```python ```` block counts as an example when it starts with an import; the other blocks
are signatures (``fn(psi: Tensor [K, d], ...) -> ...``) and are only listed. Each page's examples
run in a process of their own, in a fresh folder, with a user's environment: the project's
``python`` first on PATH (as after ``source .venv/bin/activate``), a fresh HOME, and none of the
suite's variables (no MUJOCO_GL, SDL_VIDEODRIVER or TORCHPREF_CACHE); only OMP_NUM_THREADS=1 is
kept, the suite's one torch thread. That process is ``conftest.run_fresh``'s: a fork of the one
process per test process that has imported torch and nothing else (torch's import, 1.5 CPU
seconds, once instead of once a page; no torchpref module, no MuJoCo: a page's own imports still
choose MuJoCo's headless backend), with the page's environment in place of the suite's. Each
example runs in a namespace of its own. Where the page says "It prints `...`" after an example,
the last line the example printed must be that line, its numbers within ``PRINT_TOL``.

The quickstart's ```` ```bash ```` blocks of ``torchpref`` commands run too, one after the other
in a fresh folder with a user's environment (its install block, ``make`` and ``pip``, does not):
the last command of a block with the installed ``torchpref`` command, the others with the same
arguments in ``run_fresh``'s forks (the console script is the same for every command).
"""

import importlib
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import installed_command, run_fresh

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
_pages: dict[Path, dict] = {}


def run_page(path: Path, tmp_path_factory) -> dict:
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
        done = run_fresh(
            RUNNER, *args, env=user_env(folder / "home", temp=work), cwd=work, timeout=PAGE_SECONDS
        )
        stdout, stderr = done.stdout, done.stderr
        if done.returncode != 0:
            stderr += f"\n(the page's process ended with status {done.returncode})"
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
def test_example_runs(path, index, documented, tmp_path_factory):
    if path.name in NEEDS:
        importlib.import_module(NEEDS[path.name])
    page = run_page(path, tmp_path_factory)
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


# A quickstart command run by run_fresh: `torchpref ARGS` as the console script runs it.
COMMAND = "import sys\nfrom torchpref.cli import main\nsys.exit(main(sys.argv[1:]))\n"


@pytest.mark.slow
@pytest.mark.parametrize(
    "block", range(len(shell_blocks(QUICKSTART))), ids=lambda i: f"quickstart.md[bash {i}]"
)
def test_quickstart_commands_run(block, tmp_path):
    # One after the other in one folder with a user's environment. The last command of a block
    # runs as typed, the installed `torchpref` from PATH; the others run the same arguments in a
    # fork of conftest's zygote (run_fresh: torch imported once, not once a command); the console
    # script is the same for every command.
    (tmp_path / "home").mkdir()
    env = user_env(tmp_path / "home")
    lines = shell_blocks(QUICKSTART)[block]
    for n, words in enumerate(lines):
        if n < len(lines) - 1:
            forked = user_env(tmp_path / "home", temp=tmp_path)
            done = run_fresh(COMMAND, *words[1:], env=forked, cwd=tmp_path, timeout=COMMAND_SECONDS)
            status, output = done.returncode, (done.stdout, done.stderr)
        else:
            command = [installed_command(), *words[1:]]  # `torchpref` from PATH, as typed
            done = subprocess.run(
                command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=COMMAND_SECONDS
            )
            status, output = done.returncode, (done.stdout, done.stderr)
        assert status == 0, f"{shlex.join(words)} failed:\n{output[0]}\n{output[1]}"
