"""The README's and the docs' Python examples run as written.

A ```` ```python ```` block counts as an example when it starts with an import; the other blocks
are signatures (``fn(psi: Tensor [K, d], ...) -> ...``) and are only listed. The quickstart's
```` ```bash ```` blocks of ``torchpref`` commands run too, one command after the other in a
fresh folder (its install block, ``make`` and ``pip``, does not).
"""

import importlib
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NEEDS = {"tasks_mujoco.md": "mujoco"}  # optional dependency an example needs
QUICKSTART = ROOT / "docs" / "quickstart.md"
COMMAND_SECONDS = 240  # per command of the quickstart (each takes a few seconds)


def blocks():
    for path in FILES:
        text = path.read_text()
        for i, m in enumerate(re.finditer(r"```python\n(.*?)```", text, re.S)):
            code = m.group(1)
            if code.lstrip().startswith(("import ", "from ")):
                yield pytest.param(path, code, id=f"{path.name}[{i}]")


EXAMPLES = list(blocks())


def test_the_readme_and_the_docs_have_examples():
    names = {p.values[0].name for p in EXAMPLES}
    assert {"README.md", "nonbatch.md", "selectors.md", "tasks.md", "quickstart.md"} <= names


@pytest.mark.slow
@pytest.mark.parametrize("path, code", EXAMPLES)
def test_example_runs(path, code, capsys):
    if path.name in NEEDS:
        importlib.import_module(NEEDS[path.name])  # the envs extra: a missing one fails, never skips
    exec(compile(code, str(path), "exec"), {"__name__": "__docs__"})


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


@pytest.mark.slow
@pytest.mark.parametrize(
    "block", range(len(shell_blocks(QUICKSTART))), ids=lambda i: f"quickstart.md[bash {i}]"
)
def test_quickstart_commands_run(block, tmp_path):
    env = {**os.environ, "TORCHPREF_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    for words in shell_blocks(QUICKSTART)[block]:
        command = [sys.executable, "-m", "torchpref.cli", *words[1:]]
        done = subprocess.run(
            command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=COMMAND_SECONDS
        )
        assert done.returncode == 0, f"{shlex.join(words)} failed:\n{done.stdout}\n{done.stderr}"
