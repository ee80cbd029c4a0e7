"""The README's example prints the line the README says it prints, and asks what `torchpref run` asks.

The example runs once here, in this process: its printed line must be the README's to the last
of its 3 decimals, and `torchpref run` with the same settings must ask the same queries and learn
the same w. (`tests/test_docs_examples.py` runs it again as a user would, in a fresh process.)
"""

import json
import re
from pathlib import Path

import pytest

from torchpref.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"
W = "--w-true=0.5,-0.3,0.7,0.1"  # the example's w_true


def _example() -> str:
    return re.search(r"## Ten lines of Python\n\n```python\n(.*?)```", README.read_text(), re.S).group(1)


def _documented() -> tuple[int, float]:
    found = re.search(r"It prints `(\d+) queries, alignment (-?\d\.\d{3})`", README.read_text())
    assert found, "the README no longer states the line its example prints"
    return int(found.group(1)), float(found.group(2))


@pytest.mark.slow
def test_the_readme_example_prints_the_documented_line_and_asks_what_run_asks(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    namespace = {"__name__": "__readme__"}
    exec(compile(_example(), str(README), "exec"), namespace)
    printed = capsys.readouterr().out.strip().splitlines()[-1]
    queries, alignment = re.fullmatch(r"(\d+) queries, alignment (-?\d\.\d{3})", printed).groups()
    assert (int(queries), round(float(alignment), 3)) == _documented(), f"it printed {printed!r}"
    # the same settings through the CLI ask the same queries and learn the same w
    api = [r.to_json() for r in namespace["records"]]
    out = tmp_path / "run.json"
    assert main(["run", "--seed", "0", W, "--holdout", "0", "--quiet", "--out", str(out)]) == 0
    cli = json.loads(out.read_text())["batches"]
    assert [b["indices"] for b in cli] == [b["indices"] for b in api]
    assert [b["alignment"] for b in cli] == pytest.approx([b["alignment"] for b in api], abs=1e-6)
