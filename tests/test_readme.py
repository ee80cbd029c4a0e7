"""The README's example prints the line the README says it prints, and asks what `torchpref run` asks.

The example runs as a user runs it: in a process of its own (a fork of one that has imported
torch and nothing else: ``run_fresh``) with a user's environment (``tests/test_docs_examples.py``'s
``user_env``: none of the suite's variables) in an empty folder. Its printed line must be the
README's to the last of its 3 decimals, and `torchpref run` with the same settings must ask the
same queries and learn the same w over its first three batches (the random first batch and two
active ones: every setting of the run shows there); the example's records come back as JSON for
that comparison.
"""

import json
import re
from pathlib import Path

import pytest

from torchpref.cli import main

from .conftest import run_fresh
from .test_docs_examples import user_env

README = Path(__file__).resolve().parents[1] / "README.md"
W = "--w-true=0.5,-0.3,0.7,0.1"  # the example's w_true
CLI_QUERIES = 30  # `torchpref run` asks the example's first 30 of its 100 (its later batches ask as they do)


def _example() -> str:
    return re.search(r"## Ten lines of Python\n\n```python\n(.*?)```", README.read_text(), re.S).group(1)


def _documented() -> tuple[int, float]:
    found = re.search(r"It prints `(\d+) queries, alignment (-?\d\.\d{3})`", README.read_text())
    assert found, "the README no longer states the line its example prints"
    return int(found.group(1)), float(found.group(2))


@pytest.mark.slow
def test_the_readme_example_prints_the_documented_line_and_asks_what_run_asks(tmp_path, monkeypatch):
    (tmp_path / "home").mkdir()
    work = tmp_path / "work"
    work.mkdir()
    records = tmp_path / "records.json"
    dump = f"\nimport json\njson.dump([r.to_json() for r in records], open({str(records)!r}, 'w'))\n"
    done = run_fresh(_example() + dump, env=user_env(tmp_path / "home", temp=work), cwd=work)
    assert done.returncode == 0, done.stderr[-4000:]
    printed = done.stdout.strip().splitlines()[-1]
    queries, alignment = re.fullmatch(r"(\d+) queries, alignment (-?\d\.\d{3})", printed).groups()
    assert (int(queries), round(float(alignment), 3)) == _documented(), f"it printed {printed!r}"
    # the same settings through the CLI ask the same queries and learn the same w: its first
    # CLI_QUERIES (the random first batch and two active ones) are the example's first batches
    api = json.loads(records.read_text())[: CLI_QUERIES // 10]
    monkeypatch.setenv("TORCHPREF_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run.json"
    run = ["run", "--seed", "0", W, "--holdout", "0", "--queries", str(CLI_QUERIES), "--quiet"]
    assert main([*run, "--out", str(out)]) == 0
    cli = json.loads(out.read_text())["batches"]
    assert len(cli) == len(api) == 3
    assert [b["indices"] for b in cli] == [b["indices"] for b in api]
    assert [b["alignment"] for b in cli] == pytest.approx([b["alignment"] for b in api], abs=1e-6)
