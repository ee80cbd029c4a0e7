"""The path of one browser answer, counted by tracing it: the hops docs/architecture.md states.

A hop is a call from a function of one torchpref module into a function of another (Python's
profiler sees each call; frames outside torchpref, such as Starlette's or contextlib's, are
looked through to the torchpref caller below them), each ordered pair of modules counted once
along the path; and the same between rooms (a subpackage of torchpref or a top-level module).
Two paths, since the rounds run apart from the server:

- the request path: ``POST /api/answer`` until its reply, then ``GET /api/query`` answered
  ``preparing`` and, once the batch is stored, ``GET /api/query`` with the next query; with
  the process's committing thread, which commits the answer (and the query's shown mark) while
  the request waits (it is started inside the trace, so the profiler follows it too);
- the round path: one round of the round loop for the participant whose batch the answer
  completed (their learner in memory: the common case), from finding them due to their next
  batch and checkpoint stored.
"""

from __future__ import annotations

import asyncio
import json
import re
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("starlette")

from torchpref.study import Study, database  # noqa: E402
from torchpref.study.scheduler import Scheduler  # noqa: E402
from torchpref.study.server import create_app  # noqa: E402

from .test_study import make_config  # noqa: E402

DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"


class Hops:
    """Records ``(caller module, callee module)`` for every call between torchpref modules."""

    def __init__(self):
        self.edges: dict[tuple[str, str], None] = {}  # ordered as first seen
        self.private: set[str] = set()
        self.lock = threading.Lock()

    def __call__(self, frame, event, arg):
        if event != "call":
            return
        callee = frame.f_globals.get("__name__", "")
        if not callee.startswith("torchpref"):
            return
        caller = frame.f_back
        while caller is not None and not caller.f_globals.get("__name__", "").startswith("torchpref"):
            caller = caller.f_back
        if caller is None:
            return
        source = caller.f_globals["__name__"]
        if source != callee:
            name = frame.f_code.co_name
            with self.lock:
                self.edges.setdefault((source, callee), None)
                own = "self" in frame.f_locals and frame.f_locals["self"] is caller.f_locals.get("self")
                if name.startswith("_") and not name.startswith("__") and name != "<lambda>" and not own:
                    self.private.add(f"{source} -> {callee}.{name}")

    def __enter__(self):
        threading.setprofile(self)
        sys.setprofile(self)
        return self

    def __exit__(self, *exc):
        sys.setprofile(None)
        threading.setprofile(None)

    @property
    def modules(self) -> set[str]:
        return {m for edge in self.edges for m in edge}

    @property
    def room_edges(self) -> set[tuple[str, str]]:
        """The hops between rooms: a subpackage (``torchpref.learner``) or a top-level module."""
        return {(room(a), room(b)) for a, b in self.edges if room(a) != room(b)}

    @property
    def rooms(self) -> set[str]:
        return {room(m) for m in self.modules}


def room(module: str) -> str:
    """A module's room: its subpackage of torchpref (``torchpref.study``), or the module itself."""
    return ".".join(module.split(".")[:2])


def asgi(app, method: str, path: str, token: str, body: dict | None = None) -> dict:
    """One request to the ASGI app in this thread (Starlette's thread pool runs the handlers)."""
    data = json.dumps(body).encode() if body is not None else b""
    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
        "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"",
        "headers": [(b"authorization", f"Bearer {token}".encode()), (b"content-type", b"application/json"),
                    (b"content-length", str(len(data)).encode())],
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "root_path": "",
    }  # fmt: skip
    sent, received = [], [{"type": "http.request", "body": data, "more_body": False}]

    async def receive():
        return received.pop(0) if received else {"type": "http.disconnect"}

    async def send(message):
        sent.append(message)

    asyncio.run(app(scope, receive, send))
    return json.loads(b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body"))


def documented(label: str, unit: str = "modules") -> tuple[int, int]:
    """``(hops, modules)`` that docs/architecture.md states for ``label`` (e.g. "request path").

    ``unit="rooms"``: ``(hops, rooms)`` of its ``**LABEL: N room hops over M rooms**``.
    """
    text = DOC.read_text()
    hops = "room hops?" if unit == "rooms" else "hops?"
    match = re.search(rf"\*\*{label}: (\d+) {hops} over (\d+) {unit}\*\*", text)
    assert match, f"docs/architecture.md states no '**{label}: N {hops} over M {unit}**'"
    return int(match.group(1)), int(match.group(2))


def committers_ended(timeout: float = 10.0) -> None:
    """Wait until no committing thread runs, so that the next write starts one the trace sees.

    The profiler follows only the threads started while it is set; the committing thread of
    earlier writes would commit the traced answer unseen.
    """
    deadline = time.monotonic() + timeout
    while any(t.name == "torchpref-commits" and t.is_alive() for t in threading.enumerate()):
        assert time.monotonic() < deadline, "the committing thread did not end"
        time.sleep(0.01)


@pytest.fixture(scope="module")
def traced(tmp_path_factory, driver_pool):
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(database, "COMMITTER_IDLE_S", 0.05)  # it ends soon after each write
        yield trace_one_answer(tmp_path_factory, driver_pool)


def trace_one_answer(tmp_path_factory, driver_pool) -> tuple[Hops, Hops]:
    root = tmp_path_factory.mktemp("answer_path")
    study, _ = Study.create(root / "study", make_config(driver_pool), workers=1, progress=False)
    p = study.add_participant()
    pid, token = p["participant"], p["token"]
    scheduler = Scheduler(study)
    scheduler.round(scheduler.due())  # the first batch; the learner stays in memory
    app = create_app(study, "thread")  # the lifespan is not run: no rounds in the background
    queries = study.store.queries(pid)
    for q in queries[:-1]:
        study.store.record_answer(pid, q.id, "left")
    committers_ended()
    with Hops() as request:
        reply = asgi(app, "POST", "/api/answer", token, {"query": queries[-1].id, "answer": "left"})
        assert reply["stored"] and not reply["duplicate"]
        assert asgi(app, "GET", "/api/query", token)["preparing"]
    with Hops() as rounds:
        due = scheduler.due()
        assert due == [pid]
        scheduler.round(due)
    committers_ended()
    with request:
        assert "query" in asgi(app, "GET", "/api/query", token)
    assert len(study.store.queries(pid)) == 2 * len(queries)
    return request, rounds


def test_the_request_path_has_the_documented_hops(traced):
    request, _ = traced
    print("request path:", len(request.edges), len(request.modules), [" -> ".join(e) for e in request.edges])
    assert (len(request.edges), len(request.modules)) == documented("request path")
    print("rooms:", sorted(request.room_edges))
    assert (len(request.room_edges), len(request.rooms)) == documented("request path", "rooms")
    assert not request.private


def test_the_round_path_has_the_documented_hops(traced):
    _, rounds = traced
    print("round path:", len(rounds.edges), len(rounds.modules), [" -> ".join(e) for e in rounds.edges])
    assert (len(rounds.edges), len(rounds.modules)) == documented("round path")
    print("rooms:", sorted(rounds.room_edges))
    assert (len(rounds.room_edges), len(rounds.rooms)) == documented("round path", "rooms")
    assert not rounds.private, sorted(rounds.private)
