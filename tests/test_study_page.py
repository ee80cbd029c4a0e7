"""The study page in a browser: instructions first, a legend, key hints in button order, phone labels.

Drives Debian's chromium through Playwright (never ``playwright install``). With
``TORCHPREF_SCREENSHOT=1`` it also writes the page at a desktop and a phone width to
``docs/images/``.
"""

import os
import re
import time
from pathlib import Path

import pytest

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")

from torchpref.study.instructions import default_instructions, render_markdown  # noqa: E402

from .conftest import CommandFork, chromium_path, run_cli  # noqa: E402

if chromium_path() is None:
    pytest.skip("no chromium (apt-get install chromium): skipping the browser test", allow_module_level=True)

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
IMAGES = ROOT / "docs" / "images"
WAIT_MS = 20_000
CUSTOM = "# Our study\n\nPick the **calmer** drive. By answering you agree to take part (consent form A).\n"


def _cli(*args):
    return run_cli(*args)  # in this process: only the server is a subprocess, as a participant meets it


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    """Two driver studies (weak answers): the task's default instructions, and a researcher's file."""
    base = tmp_path_factory.mktemp("study_page")
    pool = base / "pool"
    _cli("pool", "--task", "driver", "--pairs-from", "6", "--seed", "0", "--out", str(pool))
    (base / "instructions.md").write_text(CUSTOM)
    made = {}
    for name, extra in (("default", []), ("custom", ["--instructions", str(base / "instructions.md")])):
        folder = base / name
        _cli("study", "create", str(folder), "--task", "driver", "--pool", str(pool), "--queries",
             "4", "--batch-size", "2", "--weak", "--frames", "8", "--samples", "100", "--quiet",
             "--workers", "1", *extra)  # fmt: skip
        made[name] = folder
    return made


def _serve(folder):
    import json

    token = json.loads(_cli("study", "add-participant", str(folder)))["token"]
    # a fork of this process (torch imported already): the installed command's own start is
    # tests/test_cli_study_links.py's; its rounds in a thread (as tests/test_study_browser.py's)
    proc = CommandFork(["study", "serve", str(folder), "--port", "0", "--rounds", "thread"], workers=False)
    line, deadline = "", time.monotonic() + 60
    while not line and time.monotonic() < deadline and proc.poll() is None:
        line = proc.stdout.readline()
    match = re.search(r"on (http://127\.0\.0\.1:\d+)", line)
    assert match, line
    return proc, f"{match.group(1)}/?token={token}"


def _shot(page, name):
    if os.environ.get("TORCHPREF_SCREENSHOT") == "1":
        IMAGES.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(IMAGES / name), full_page=True)


def test_markdown_is_escaped_and_the_driver_default_explains_the_cars():
    assert "&lt;script&gt;" in render_markdown("<script>alert(1)</script>")
    text = default_instructions("driver")
    assert "orange car" in text and "white car" in text and "`v`" in text and "better" in text


def test_desktop_instructions_then_the_query_with_legend_and_ordered_keys(studies, browser):
    proc, url = _serve(studies["default"])
    try:
        page = browser.new_page(viewport={"width": 1100, "height": 760})
        page.set_default_timeout(WAIT_MS)
        page.goto(url, wait_until="domcontentloaded")
        page.wait_for_function("() => document.getElementById('app').dataset.state === 'intro'")
        page.wait_for_function("() => document.getElementById('instructions-text').textContent.length > 0")
        assert "orange car" in page.text_content("#instructions-text")
        _shot(page, "study_instructions.png")
        page.click("#btn-start")
        page.wait_for_function("() => document.getElementById('app').dataset.state === 'query'")
        buttons = page.eval_on_selector_all(
            ".answers button:not([hidden])",
            "bs => bs.map(b => [b.id, b.querySelector('kbd.num').textContent])",
        )
        assert buttons == [["btn-left", "1"], ["btn-same", "2"], ["btn-right", "3"]]
        assert "Orange: the car you judge" in page.text_content("#legend") and page.is_visible("#legend")
        assert page.text_content("#left-label") == "Left" and page.text_content("#right-label") == "Right"
        page.wait_for_timeout(800)  # the clips play to their last frame
        _shot(page, "study_page_desktop.png")
        page.keyboard.press("h")  # the help button brings the instructions back...
        page.wait_for_function("() => document.getElementById('app').dataset.state === 'intro'")
        assert page.text_content("#btn-start") == "Back to the question"
        page.click("#btn-start")  # ...and returns to the same query
        page.wait_for_function("() => document.getElementById('app').dataset.state === 'query'")
        page.keyboard.press("2")  # 2 is the middle button: about the same
        page.wait_for_function("() => document.getElementById('progress-text').textContent === '1 of 4'")
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_phone_calls_the_stacked_clips_top_and_bottom_and_shows_the_researchers_text(studies, browser):
    proc, url = _serve(studies["custom"])
    try:
        page = browser.new_page(viewport={"width": 390, "height": 844}, is_mobile=True, has_touch=True)
        page.set_default_timeout(WAIT_MS)
        page.goto(url, wait_until="domcontentloaded")
        page.wait_for_function("() => document.getElementById('instructions-text').textContent.length > 0")
        assert "Pick the calmer drive" in page.text_content("#instructions-text")
        assert page.inner_html("#instructions-text").startswith("<h2>Our study</h2>")
        page.click("#btn-start")
        page.wait_for_function("() => document.getElementById('app').dataset.state === 'query'")
        assert page.text_content("#left-label") == "Top" and page.text_content("#right-label") == "Bottom"
        assert page.text_content("#btn-left").startswith("Top is better")
        assert page.text_content("#btn-right").startswith("Bottom is better")
        top, bottom = (page.eval_on_selector(f"#{s}-video", "v => v.getBoundingClientRect().top")
                       for s in ("left", "right"))  # fmt: skip
        assert bottom > top + 50, "the clips are stacked"
        page.wait_for_timeout(800)
        _shot(page, "study_page_phone.png")
    finally:
        proc.terminate()
        proc.wait(timeout=30)
