"""The study server under slow, idle, broken and too many clients (loopback only, bounded)."""

from __future__ import annotations

import contextlib
import http.client
import logging
import shutil
import socket
import threading
import time

import pytest

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")
pytest.importorskip("httpx2")

from starlette.testclient import TestClient  # noqa: E402

from torchpref import QueryPool  # noqa: E402
from torchpref.study import Study, StudyConfig, pool_identity  # noqa: E402
from torchpref.study import server as server_module  # noqa: E402
from torchpref.study.server import SECURITY_HEADERS, create_app, uvicorn_config  # noqa: E402

HEADER_TIMEOUT, KEEP_ALIVE, BODY_TIMEOUT = 1.0, 1, 1.0  # short, so that the test is
SLACK = 2.0  # seconds beyond a timeout within which the server must have acted


@pytest.fixture(scope="module")
def template(tmp_path_factory, driver_pool):
    pool_dir = driver_pool  # conftest's, read-only
    pool = QueryPool.load(pool_dir)
    config = StudyConfig(task="driver", pool=str(pool_dir), pool_identity=pool_identity(pool), queries=6,
                         batch_size=3, samples=100, clips=False)  # fmt: skip
    directory = tmp_path_factory.mktemp("study") / "template"
    _, admin = Study.create(directory, config, workers=1, progress=False)
    return directory, admin


@pytest.fixture
def study(template, tmp_path):
    directory, admin = template
    shutil.copytree(directory, tmp_path / "study", ignore=shutil.ignore_patterns("*-shm"))
    s = Study(tmp_path / "study")
    s.admin = admin
    return s


class Running:
    """uvicorn serving the study on 127.0.0.1 in a thread, as ``serve`` does, stopped afterwards."""

    def __init__(self, study, max_connections: int = 64):
        import uvicorn

        app = create_app(study, "thread")
        config = uvicorn_config(app, header_timeout=HEADER_TIMEOUT, keep_alive=KEEP_ALIVE,
                                max_connections=max_connections, log_config=None)  # fmt: skip
        self.server = uvicorn.Server(config)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(128)
        self.port = self.sock.getsockname()[1]
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self):
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started and time.monotonic() < deadline:
            time.sleep(0.01)
        assert self.server.started, "the server did not start"
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(timeout=20)
        self.sock.close()
        assert not self.thread.is_alive()

    def connect(self) -> socket.socket:
        s = socket.create_connection(("127.0.0.1", self.port), timeout=HEADER_TIMEOUT + SLACK + 5)
        return s

    def get(self, path: str, headers: dict | None = None) -> tuple[int, dict, bytes]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        try:
            conn.request("GET", path, headers=headers or {})
            reply = conn.getresponse()
            return reply.status, {k.lower(): v for k, v in reply.getheaders()}, reply.read()
        finally:
            conn.close()


def closed_by_server(sock: socket.socket, within: float) -> float | None:
    """Seconds until the server closed ``sock`` (reading whatever it sent), or None if it did not."""
    start = time.monotonic()
    sock.settimeout(0.1)
    while time.monotonic() - start < within:
        try:
            if sock.recv(65536) == b"":
                return time.monotonic() - start
        except TimeoutError:
            continue
        except OSError:
            return time.monotonic() - start
    return None


def raw_reply(sock: socket.socket, data: bytes) -> bytes:
    sock.sendall(data)
    out = b""
    sock.settimeout(5)
    while True:
        try:
            part = sock.recv(65536)
        except (TimeoutError, ConnectionResetError):
            break
        if not part:
            break
        out += part
    return out


def test_slow_and_idle_connections_are_closed_while_others_are_served(study):
    p = study.add_participant()
    with Running(study) as running:
        idle = [running.connect() for _ in range(10)]
        slow = [running.connect() for _ in range(10)]
        for s in slow:
            s.sendall(b"GET /api/query HTTP/1.1\r\nHost: x\r\n")
        served, stop = [], threading.Event()

        def trickle():  # one more header byte every 0.2 s, never the end of the headers
            while not stop.is_set():
                for s in slow:
                    with contextlib.suppress(OSError):
                        s.sendall(b"X")
                stop.wait(0.2)

        def normal():  # a participant's page polling throughout
            while not stop.is_set():
                status, _, _ = running.get("/api/query", {"Authorization": f"Bearer {p['token']}"})
                served.append(status)
                stop.wait(0.1)

        threads = [threading.Thread(target=trickle), threading.Thread(target=normal)]
        for t in threads:
            t.start()
        try:
            times = [closed_by_server(s, HEADER_TIMEOUT + SLACK) for s in idle + slow]
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=10)
            for s in idle + slow:
                s.close()
        assert all(t is not None for t in times), times  # every one closed by the server
        assert min(times) >= 0  # (the deadline counts from the connection, not from this loop)
        assert served and set(served) == {200}, served

        # a kept-alive connection left idle after a reply is closed after the keep-alive timeout
        s = running.connect()
        reply = raw_reply_once(s, b"GET /favicon.ico HTTP/1.1\r\nHost: x\r\n\r\n")
        assert reply.startswith(b"HTTP/1.1 204")
        assert closed_by_server(s, KEEP_ALIVE + SLACK) is not None
        s.close()


def raw_reply_once(sock: socket.socket, data: bytes) -> bytes:
    """Send ``data`` and read one reply's head (the connection stays open)."""
    sock.sendall(data)
    sock.settimeout(5)
    out = b""
    while b"\r\n\r\n" not in out:
        out += sock.recv(65536)
    return out


def test_a_slow_body_gets_408_and_a_client_leaving_mid_body_is_quiet(study, monkeypatch, caplog):
    monkeypatch.setattr(server_module, "BODY_TIMEOUT_S", BODY_TIMEOUT)
    p = study.add_participant()
    head = (f"POST /api/answer HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {p['token']}\r\n"
            "Content-Type: application/json\r\nContent-Length: 60\r\n\r\n").encode()  # fmt: skip
    with caplog.at_level(logging.INFO), Running(study) as running:
        s = running.connect()
        start = time.monotonic()
        reply = raw_reply(s, head + b'{"query": ')
        assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
        assert time.monotonic() - start < BODY_TIMEOUT + SLACK
        s.close()
        for _ in range(3):  # leave in the middle of a body
            s = running.connect()
            s.sendall(head + b'{"query": "q')
            time.sleep(0.1)
            s.close()
        time.sleep(0.5)
        assert running.get("/favicon.ico")[0] == 204
    assert "Exception in ASGI application" not in caplog.text
    assert "Traceback" not in caplog.text


def test_uvicorns_own_400_and_the_busy_503_carry_the_security_headers(study):
    with Running(study, max_connections=4) as running:
        for request in (b"GARBAGE\r\n\r\n",
                        b"POST /api/answer HTTP/1.1\r\nHost: x\r\nContent-Length: abc\r\n\r\n"):  # fmt: skip
            s = running.connect()
            reply = raw_reply(s, request).decode("latin-1").lower()
            s.close()
            assert reply.startswith("http/1.1 400"), reply[:200]
            for header, value in SECURITY_HEADERS.items():
                assert f"{header.lower()}: {value.lower()}" in reply, header
        held = [running.connect() for _ in range(4)]
        time.sleep(0.2)
        s = running.connect()
        reply = raw_reply(s, b"").decode("latin-1").lower()
        s.close()
        assert reply.startswith("http/1.1 503"), reply[:200]
        assert "x-content-type-options: nosniff" in reply and "content-security-policy:" in reply
        for h in held:
            h.close()
        time.sleep(0.3)  # the held connections are gone: new ones are served again
        assert running.get("/favicon.ico")[0] == 204


def test_the_api_answers_the_documented_status_codes(study):
    p = study.add_participant()
    auth = {"Authorization": f"Bearer {p['token']}"}
    with TestClient(create_app(study, "thread")) as client:
        for _ in range(50):
            body = client.get("/api/query", headers=auth).json()
            if "query" in body:
                break
            client.app.rounds.wait_idle()
        query = body["query"]

        def post(data):
            return client.post("/api/answer", headers=auth, json=data).status_code

        assert post({}) == 400  # not an object with "query" and "answer"
        assert post({"query": query}) == 400
        assert post({"answer": "left"}) == 400
        assert post({"query": query, "answer": "up"}) == 422  # an answer the study does not take
        assert post({"query": "q" + "0" * 16, "answer": "left"}) == 404
        # the admin token is taken from the header only (an address lands in proxy logs)
        assert client.get(f"/api/admin/status?token={study.admin}").status_code == 401
        assert (
            client.get("/api/admin/status", headers={"Authorization": f"Bearer {study.admin}"}).status_code
            == 200
        )
        assert client.get(f"/api/admin/export?token={study.admin}").status_code == 401
        assert post({"query": query, "answer": "left"}) == 200
    doc = (server_module.Path(__file__).resolve().parents[1] / "docs" / "studies.md").read_text()
    assert "400 for a body that is not a JSON object with `query` and `answer`" in doc
