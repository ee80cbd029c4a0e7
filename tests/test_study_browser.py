"""The participant page in a real browser: Debian's Chromium driven by Playwright.

A tiny Driver study (6 queries in batches of 3, weak answers) is served by
``torchpref study serve`` in a subprocess; the test answers every query by click and by
keyboard, reloads the page mid-study, reaches the end page and reads the database back.

``TORCHPREF_SCREENSHOT=1`` also writes ``docs/images/study_page.png``.
"""

from __future__ import annotations

import os
import re
import selectors
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest

pytest.importorskip("starlette", reason="the study server needs starlette (pip install 'torchpref[study]')")
pytest.importorskip("uvicorn", reason="the study server needs uvicorn (pip install 'torchpref[study]')")

from .conftest import CommandFork, chromium_path, run_cli  # noqa: E402

if chromium_path() is None:
    pytest.skip("no chromium (apt-get install chromium): skipping the browser test", allow_module_level=True)

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SCREENSHOT = ROOT / "docs" / "images" / "study_page.png"
QUERIES = 6
WAIT_MS = 20_000  # for any one thing the page does


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A study folder and its one participant (``{participant, token, url}``)."""
    base = tmp_path_factory.mktemp("study_browser")
    pool, folder = base / "pool", base / "study"
    # built in this process (run_cli); only the server is a subprocess, as a participant meets it
    run_cli("pool", "--task", "driver", "--pairs-from", "6", "--seed", "0", "--out", str(pool))
    run_cli(
        "study", "create", str(folder), "--task", "driver", "--pool", str(pool), "--queries", str(QUERIES),
        "--batch-size", "3", "--weak", "--frames", "6", "--samples", "200", "--quiet", "--workers", "1",
    )  # fmt: skip
    from torchpref.study import Study

    participant = Study(folder).add_participant("browser test")
    return folder, participant


@pytest.fixture(scope="module")
def server(study):
    """``http://127.0.0.1:PORT`` of ``torchpref study serve`` on the study (stopped afterwards)."""
    folder, _ = study
    log = folder.parent / "serve.log"
    # a fork of this process (torch imported already), SIGTERMed as a real server; the installed
    # command's own start is tests/test_cli_study_links.py's. Its rounds run in a thread of the
    # server (the round process's loop, without a spawned interpreter importing torch): the
    # round process is the subject of tests/test_study_rounds.py, test_study_crash.py and
    # test_study_load.py
    command = ["study", "serve", str(folder), "--host", "127.0.0.1", "--port", "0", "--rounds", "thread"]
    proc = CommandFork(command, stderr=log, workers=False)
    try:
        line, deadline = "", time.monotonic() + 60
        with selectors.DefaultSelector() as sel:
            sel.register(proc.stdout, selectors.EVENT_READ)
            while not line and time.monotonic() < deadline and proc.poll() is None:
                if sel.select(timeout=0.5):
                    line = proc.stdout.readline()
        match = re.search(r"on (http://127\.0\.0\.1:\d+)", line)
        if match is None:
            pytest.fail(f"the server did not start (first line {line!r}):\n{log.read_text()}")
        yield match.group(1)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=15)
        proc.stdout.close()


def state(page) -> str:
    return page.get_attribute("#app", "data-state")


def next_query(page, previous: str | None, seen: set[str]) -> str | None:
    """Wait for a query other than ``previous`` (or the end page); its id, or None when done."""
    page.wait_for_function(
        """prev => { const app = document.getElementById('app');
                     (window.seenStates ||= new Set()).add(app.dataset.state);  // 'preparing' may show
                     return app.dataset.state === 'done'
                         || (app.dataset.state === 'query' && app.dataset.query !== prev); }""",
        arg=previous or "",
        timeout=WAIT_MS,
        polling=20,
    )
    seen.update(page.evaluate("() => [...window.seenStates]"))
    return None if state(page) == "done" else page.get_attribute("#app", "data-query")


def check_videos(page) -> None:
    for side in ("left", "right"):
        src = page.get_attribute(f"#{side}-video", "src")
        assert src and re.fullmatch(r"/clips/[0-9a-f]{64}\.webm", src), src
    page.wait_for_function(
        """() => ['left-video', 'right-video'].every(id => {
                 const v = document.getElementById(id);
                 return v.readyState >= 2 && v.duration > 0 && !v.error; })""",
        timeout=WAIT_MS,
    )
    flags = page.evaluate(
        "() => ['left-video', 'right-video'].map(id => { const v = document.getElementById(id);"
        " return [v.muted, v.loop, v.playsInline]; })"
    )
    assert flags == [[True, False, True]] * 2


def test_participant_goes_through_the_whole_study(study, server, browser):
    folder, participant = study
    url = server + "/?token=" + participant["token"]
    page = browser.new_page(viewport={"width": 1100, "height": 760})
    page.set_default_timeout(WAIT_MS)
    console, errors, posts, seen = [], [], [], set()
    page.on("console", lambda m: console.append(f"{m.type}: {m.text} @ {m.location.get('url')}"))
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("request", lambda r: posts.append(r) if r.method == "POST" else None)

    page.goto(url, wait_until="domcontentloaded")
    page.click("#btn-start")  # the instructions come first, once
    expected: dict[str, str] = {}
    # (how, what, answer): the 3rd query is reloaded before it is answered
    plan = [
        ("click", "#btn-left", "left"),
        ("key", "3", "right"),  # number keys in the order of the buttons: 1 left, 2 same, 3 right
        ("key", "2", "same"),
        ("key", "ArrowLeft", "left"),
        ("click", "#btn-same", "same"),
        ("key", "ArrowRight", "right"),
    ]
    failures = iter(["abort", 503])  # of the 4th answer, then it goes through

    def flaky(route):
        how_to_fail = next(failures, None)
        if how_to_fail == "abort":
            route.abort("connectionfailed")
        elif how_to_fail is not None:
            route.fulfill(status=how_to_fail, json={"error": "overloaded"})
        else:
            route.continue_()

    query = None
    for i, (how, what, answer) in enumerate(plan):
        query = next_query(page, query, seen)
        assert query is not None and re.fullmatch(r"q[0-9a-f]{16}", query), query
        assert page.text_content("#progress-text") == f"{i} of {QUERIES}"
        assert page.evaluate("() => [document.getElementById('progress').value, "
                             "document.getElementById('progress').max]") == [i, QUERIES]  # fmt: skip
        assert page.is_visible("#btn-left") and page.is_visible("#btn-right") and page.is_visible("#btn-same")
        assert page.text_content("figure:first-child figcaption") == "Left"
        check_videos(page)
        if i == 0:
            if os.environ.get("TORCHPREF_SCREENSHOT") == "1":
                page.wait_for_timeout(600)  # both clips played to their last frame
                SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(SCREENSHOT))
            page.keyboard.press("r")  # replay: both restart together
            page.wait_for_function(
                """() => { const l = document.getElementById('left-video');
                           const r = document.getElementById('right-video');
                           return l.played.length > 0 && r.played.length > 0
                               && Math.abs(l.currentTime - r.currentTime) < 0.2; }""",
                timeout=WAIT_MS,
            )
        if i == 2:
            page.reload(wait_until="domcontentloaded")
            again = next_query(page, None, seen)
            assert again == query, "a reload must show the same pending query"
            check_videos(page)
        if i == 3:  # a network error, then a 503: the page sends the same answer again until stored
            page.route("**/api/answer", flaky)
        if i == 4:  # a (fake) 409: the page says so and shows the current query again
            page.route(
                "**/api/answer",
                lambda route: route.fulfill(status=409, json={"error": "already answered 'left'"}),
                times=1,
            )
            page.click(what)
            page.wait_for_function(
                """q => document.getElementById('status').textContent.includes("already answered 'left'")
                        && document.getElementById('app').dataset.query === q
                        && !document.getElementById('btn-same').disabled""",
                arg=query,
                timeout=WAIT_MS,
            )
        if how == "click":
            if i == 0:  # two clicks in one task: the second is ignored (no double submit)
                page.evaluate("b => { b = document.querySelector(b); b.click(); b.click(); }", what)
            else:
                page.click(what)
        else:
            page.keyboard.press(what)
        expected[query] = answer
        if i == 3:
            page.wait_for_function(
                "() => document.getElementById('status').textContent.includes('not saved yet')",
                timeout=WAIT_MS,
            )
            assert page.is_disabled("#btn-left") and page.is_disabled("#btn-right")
            next_query(page, query, seen)  # ...and then it is
            page.unroute("**/api/answer")

    assert next_query(page, query, seen) is None
    assert {"query", "done"} <= seen <= {"loading", "intro", "query", "preparing", "done"}, seen
    assert page.text_content("#preparing .big") == "Preparing your next questions…"
    assert page.text_content("#done-text") == f"Thank you — all {QUERIES} answers are saved."
    assert page.text_content("#progress-text") == f"{QUERIES} of {QUERIES}"
    answer_posts = [r for r in posts if r.url.endswith("/api/answer")]
    # one each, plus the two retries of the 4th and the 5th's faked conflict
    assert len(answer_posts) == QUERIES + 3, [r.post_data for r in answer_posts]
    assert len({r.post_data for r in answer_posts}) == QUERIES

    # a bad link says so
    page.goto(server + "/?token=not-a-token", wait_until="domcontentloaded")
    page.wait_for_function("() => document.getElementById('app').dataset.state === 'error'", timeout=WAIT_MS)
    assert "not valid" in page.text_content("#error-text")

    csp = [m for m in console if "Content Security Policy" in m or "Refused to" in m]
    assert not csp, csp
    # failed loads allowed: the ones faked above, the bad link's 401, the browser's /favicon.ico
    allowed = tuple(
        f"{why} @ {server}{path}"
        for why, path in [
            ("net::ERR_CONNECTION_FAILED", "/api/answer"),
            ("503 (Service Unavailable)", "/api/answer"),
            ("409 (Conflict)", "/api/answer"),
            ("401 (Unauthorized)", "/api/query"),
            ("404 (Not Found)", "/favicon.ico"),
        ]
    )
    assert [m for m in console if m.startswith("error") and not m.endswith(allowed)] == [], console
    assert not errors, errors
    page.close()

    db = sqlite3.connect(f"file:{folder / 'study.sqlite'}?mode=ro", uri=True)
    try:
        rows = db.execute(
            "SELECT query, answer FROM answers WHERE participant = ?", (participant["participant"],)
        ).fetchall()
        assert len(rows) == QUERIES
        assert len({q for q, _ in rows}) == QUERIES  # none twice
        assert dict(rows) == expected
        assert db.execute("SELECT COUNT(*) FROM answers").fetchone()[0] == QUERIES
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        db.close()


def test_the_token_moves_from_the_address_into_the_tabs_session(study, server, browser):
    _, participant = study
    page = browser.new_page()
    page.set_default_timeout(WAIT_MS)
    page.goto(server + "/?token=" + participant["token"], wait_until="domcontentloaded")
    page.wait_for_function("() => document.getElementById('app').dataset.state !== 'loading'")
    assert page.evaluate("() => document.getElementById('app').dataset.state") != "error"
    assert participant["token"] not in page.url and page.url.rstrip("/") == server
    assert page.evaluate("() => window.sessionStorage.getItem('torchpref-token')") == participant["token"]
    page.reload(wait_until="domcontentloaded")  # the address has no token now: the session has it
    page.wait_for_function("() => document.getElementById('app').dataset.state !== 'loading'")
    assert page.evaluate("() => document.getElementById('app').dataset.state") != "error"
    page.close()
