"""The README's example prints the line the README says it prints."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    return re.search(r"## Ten lines of Python\n\n```python\n(.*?)```", README.read_text(), re.S).group(1)


def _documented() -> tuple[int, float]:
    found = re.search(r"It prints `(\d+) queries, alignment (-?\d\.\d{3})`", README.read_text())
    assert found, "the README no longer states the line its example prints"
    return int(found.group(1)), float(found.group(2))


@pytest.mark.slow
def test_the_readme_example_prints_the_documented_line(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    exec(compile(_example(), str(README), "exec"), {"__name__": "__readme__"})
    printed = capsys.readouterr().out.strip().splitlines()[-1]
    queries, alignment = re.fullmatch(r"(\d+) queries, alignment (-?\d\.\d{3})", printed).groups()
    assert (int(queries), round(float(alignment), 3)) == _documented(), f"it printed {printed!r}"
