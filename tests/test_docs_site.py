"""The documentation site builds in strict mode, links only inside itself, and is complete.

``mkdocs build --strict`` turns every warning into an error: a broken link or anchor between
pages, a page missing from the nav, a docstring that griffe cannot parse. On the built HTML this
checks that every link and asset resolves to a file of the site (and its ``#anchor`` to an id of
that page), that nothing is fetched or linked from outside, that the generated CLI reference
holds every subcommand of the parser (so one added later appears without a checked-in copy), and
that the API reference has a page for each public module.
"""

from __future__ import annotations

import argparse
import html
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]
API_MODULES = {  # page -> an object its page must document
    "learner": "torchpref.learner.active.ActiveLearner",
    "pool": "torchpref.pool.QueryPool",
    "objectives": "torchpref.objectives.InformationGain",
    "selectors": "torchpref.selectors.Selector",
    "posterior": "torchpref.posterior.AdaptiveMetropolis",
    "likelihood": "torchpref.likelihood.BradleyTerry",
    "users": "torchpref.users.SimulatedUser",
    "population": "torchpref.learner.batched.ask_together",
    "study": "torchpref.study.Study",
    "envs": "torchpref.envs.Task",
    "callbacks": "torchpref.callbacks.Callback",
    "errors": "torchpref.errors.TorchprefError",
}
LINK = re.compile(r"""\b(href|src)\s*=\s*["']([^"']*)["']""")
ID = re.compile(r"""\bid\s*=\s*["']([^"']+)["']""")
BUILD_SECONDS = 300

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        importlib.import_module(module)  # the docs extra of dev: a missing package fails, never skips
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "OMP_NUM_THREADS": "1"}
    config = str(ROOT / "mkdocs.yml")
    command = [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", config, "-d", str(out)]
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=BUILD_SECONDS)
    assert done.returncode == 0, f"mkdocs build --strict failed:\n{done.stdout}\n{done.stderr}"
    assert "WARNING" not in done.stderr, done.stderr
    return out


def pages(site: Path) -> list[Path]:
    return sorted(site.rglob("*.html"))


def ids(page: Path, cache: dict[Path, set[str]]) -> set[str]:
    if page not in cache:
        cache[page] = {html.unescape(i) for i in ID.findall(page.read_text(encoding="utf-8"))}
    return cache[page]


def test_every_link_and_asset_resolves_inside_the_site(site):
    problems, cache = [], {}
    for page in pages(site):
        for attr, target in LINK.findall(page.read_text(encoding="utf-8")):
            target = html.unescape(target)
            parts = urlsplit(target)
            if parts.scheme == "data" or target.startswith("javascript:"):
                continue
            if parts.scheme or parts.netloc:
                problems.append(f"{page.relative_to(site)}: {attr} leads outside the site: {target}")
                continue
            # 404.html links from the site's root (it is served for any missing path)
            base = site if parts.path.startswith("/") else page.parent
            file = (base / unquote(parts.path.lstrip("/"))).resolve() if parts.path else page
            if file.is_dir():
                file = file / "index.html"
            if not file.is_relative_to(site.resolve()) or not file.exists():
                problems.append(f"{page.relative_to(site)}: broken {attr}: {target}")
            elif (
                (fragment := unquote(parts.fragment))
                and file.suffix == ".html"
                and fragment not in ids(file, cache)
            ):
                problems.append(f"{page.relative_to(site)}: no anchor #{parts.fragment} in {target}")
    assert problems == []


def test_no_web_fonts_or_remote_assets(site):
    for path in [*site.rglob("*.css"), *pages(site)]:
        text = path.read_text(encoding="utf-8", errors="replace")
        assert "fonts.googleapis" not in text and "fonts.gstatic" not in text, path
        assert not re.search(r"@import\s+url\(\s*['\"]?(https?:)?//", text), path


def commands(parser: argparse.ArgumentParser, words=("torchpref",)):
    yield " ".join(words)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from commands(sub, (*words, name))


def test_the_cli_reference_has_every_subcommand(site):
    from torchpref.cli import build_parser

    text = html.unescape((site / "cli.html").read_text(encoding="utf-8"))
    every = list(commands(build_parser()))
    assert {"torchpref run", "torchpref pool", "torchpref study create"} <= set(every)
    missing = [c for c in every if f"usage: {c} " not in text and f"usage: {c}\n" not in text]
    assert missing == []
    assert "--queries" in text and "--w-true" in text  # the options themselves, not only the names


def test_the_api_reference_documents_each_module(site):
    for page, obj in API_MODULES.items():
        path = site / "reference" / f"{page}.html"
        assert path.is_file(), f"no API page for torchpref.{page}"
        assert obj in ids(path, {}), f"reference/{page}.html does not document {obj}"


def test_the_home_page_is_the_readme(site):
    text = (site / "index.html").read_text(encoding="utf-8")
    assert "Ten lines of Python" in text and "What is inside" in text
    assert 'href="usage.html"' in text  # README's docs/usage.md, as a link of the site
