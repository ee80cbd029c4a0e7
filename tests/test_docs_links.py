"""The Markdown files of the repository: every relative link resolves, none leads outside.

Checked: every ``*.md`` file of the checkout (README.md, docs/**, benchmarks/, ...), except
hidden folders (``.venv``, ``.pytest_cache``), ``*.egg-info`` and ``build``. Links are inline
links and images ``[text](target)``, reference definitions ``[label]: target`` and autolinks
``<https://...>``; fenced code blocks and inline code are not prose and are skipped.

- A relative link, its ``#anchor`` and ``?query`` stripped, names a file or folder inside the
  repository (a link to ``#anchor`` alone is fine).
- No link or bare URL leads outside the repository (a scheme such as ``https:``, or an absolute
  path): the docs must read the same offline and in a source archive.
- The prose mentions no issue or pull-request numbers and no internal notes ("left to the
  lead"): the docs describe the package, not how its work was split.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP_DIRS = {"build", "node_modules"}

FENCE = re.compile(r"^( {0,3})(`{3,}|~{3,}).*?^\1\2[`~]*[ \t]*$", re.M | re.S)
INLINE_CODE = re.compile(r"(`+)(?!`).*?(?<!`)\1(?!`)", re.S)
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+[\"'(][^)]*)?\)")
REFERENCE = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)", re.M)
AUTOLINK = re.compile(r"<([a-zA-Z][a-zA-Z0-9+.-]*:[^>\s]*)>")
BARE_URL = re.compile(r"\b(?:https?|ftp)://\S+|\bwww\.\w[\w.-]*\.\w+")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")
INTERNAL = [
    (re.compile(r"\b(?:issue|pr|pull request|ticket)s?\s*#?\d+", re.I), "an issue number"),
    (re.compile(r"(?<![\w&/])#\d+\b"), "an issue number"),
    (re.compile(r"\bleft to the lead\b|\bthe lead\b", re.I), "an internal note"),
]


def markdown_files(root: Path) -> list[Path]:
    """Every Markdown file under ``root`` that belongs to the repository's text."""
    skipped = lambda d: d.startswith(".") or d.endswith(".egg-info") or d in SKIP_DIRS  # noqa: E731
    files = []
    for folder, subfolders, names in os.walk(root):  # a skipped folder (.venv) is not walked
        subfolders[:] = [d for d in subfolders if not skipped(d)]
        files += [Path(folder) / name for name in names if name.endswith(".md")]
    return sorted(files)


def prose(text: str) -> str:
    """``text`` without fenced code blocks and inline code (the line structure kept)."""
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    return INLINE_CODE.sub(" ", text)


def links(text: str) -> list[str]:
    """The link targets of Markdown ``text`` (inline, reference definitions, autolinks)."""
    body = prose(text)
    return [*INLINE_LINK.findall(body), *REFERENCE.findall(body), *AUTOLINK.findall(body)]


def problems(path: Path, root: Path) -> list[str]:
    """What is wrong with the links and prose of the Markdown file ``path`` of repository ``root``."""
    text = path.read_text(encoding="utf-8")
    found = []
    for target in links(text):
        if SCHEME.match(target) or target.startswith(("/", "//")):
            found.append(f"links outside the repository: {target}")
            continue
        relative = unquote(target.split("#", 1)[0].split("?", 1)[0])
        if not relative:
            continue  # an anchor in the same file
        resolved = (path.parent / relative).resolve()
        if not resolved.is_relative_to(root.resolve()):
            found.append(f"links outside the repository: {target}")
        elif not resolved.exists():
            found.append(f"broken link: {target}")
    body = prose(text)
    bare = AUTOLINK.sub(" ", INLINE_LINK.sub(" ", REFERENCE.sub(" ", body)))  # links: checked above
    found += [f"links outside the repository: {url}" for url in BARE_URL.findall(bare)]
    for pattern, what in INTERNAL:
        found += [f"mentions {what}: {m.group(0)!r}" for m in pattern.finditer(body)]
    return found


def test_the_repository_has_markdown_docs():
    names = {p.relative_to(ROOT).as_posix() for p in markdown_files(ROOT)}
    assert {"README.md", "docs/usage.md", "docs/results/same_work.md"} <= names
    assert not any(n.startswith(".") or ".venv" in n for n in names)


@pytest.mark.parametrize("path", markdown_files(ROOT), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_links_resolve_and_stay_inside_the_repository(path):
    assert problems(path, ROOT) == []


def test_the_checker_finds_each_kind_of_problem(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "there.md").write_text("# There\n")
    (tmp_path / "outside.md").write_text("x\n")
    doc = tmp_path / "docs" / "doc.md"
    doc.write_text(
        "Fine: [there](there.md#there), [here](#top), ![pic](./there.md), [up](../docs/).\n"
        "Broken: [gone](missing.md#x).\n"
        "Out: [web](https://example.org/a) and <http://example.org> and www.example.org.\n"
        "Escapes: [../../etc](../../etc/passwd), [abs](/etc/passwd).\n"
        "[ref]: nowhere.md\n"
        "## Issue 3\n"
        "The full run is left to the lead (see #12).\n"
        "```\n[code](not-a-link.md) issue 9 https://in.code.block\n```\n"
        "Inline `[code](neither.md)` is code.\n"
    )
    assert problems(doc, tmp_path) == [
        "broken link: missing.md#x",
        "links outside the repository: https://example.org/a",
        "links outside the repository: ../../etc/passwd",
        "links outside the repository: /etc/passwd",
        "broken link: nowhere.md",
        "links outside the repository: http://example.org",
        "links outside the repository: www.example.org",
        "mentions an issue number: 'Issue 3'",
        "mentions an issue number: '#12'",
        "mentions an internal note: 'left to the lead'",
    ]
