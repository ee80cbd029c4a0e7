"""The README's and the docs' Python examples run as written.

A ```` ```python ```` block counts as an example when it starts with an import; the other blocks
are signatures (``fn(psi: Tensor [K, d], ...) -> ...``) and are only listed.
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NEEDS = {"tasks_mujoco.md": "mujoco"}  # optional dependency an example needs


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
    assert {"README.md", "nonbatch.md", "selectors.md", "tasks.md"} <= names


@pytest.mark.slow
@pytest.mark.parametrize("path, code", EXAMPLES)
def test_example_runs(path, code, capsys):
    if path.name in NEEDS:
        pytest.importorskip(NEEDS[path.name])
    exec(compile(code, str(path), "exec"), {"__name__": "__docs__"})
