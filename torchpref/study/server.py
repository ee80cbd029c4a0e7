"""The study's HTTP server: a Starlette app of JSON routes, the page and the clips; no math.

Routes (the participant's token in ``Authorization: Bearer`` or the link's ``?token=``, which
the page moves out of the address bar at once; the admin token only in the header):

- ``GET /``: the page (plain HTML and JavaScript from ``static/``);
- ``GET /api/query``: the current query ``{"query", "left", "right", "answered", "total",
  "answers"}``, ``{"preparing": true, "retry_after_ms"}`` while the next batch is computed,
  or ``{"done": true}``;
- ``POST /api/answer`` ``{"query": id, "answer": "left" | "right" | "same"}``: 200
  ``{"stored": true, "duplicate": ...}`` once the answer is committed; 409 for a different
  answer to an answered query; 404 for a query that is not the participant's;
- ``GET /clips/{id}.webm``: a clip by content hash, with HTTP range requests;
- ``GET /api/instructions``: ``{"html", "legend"}``, the study's instructions
  (``instructions.md``, else the task's default) as HTML, shown before the first query and
  behind the page's help button, and a line under the clips that says what they show;
- ``GET /api/admin/status`` and ``GET /api/admin/export``: need the admin token.

The two routes a participant calls all the time run on the event loop: they read the database
there (reads in WAL mode wait for no writer) and queue their writes for the store's committing
thread (:meth:`~torchpref.study.store.Store.submit`), which commits the answers that arrive
together in one transaction with one sync to disk, so a commit's fsync never blocks the event
loop and a POST is answered once its answer is committed. The other handlers are plain
functions, which Starlette runs in its thread pool. Batches are computed in rounds by a worker
process started and stopped with the app (:class:`~torchpref.study.rounds.RoundProcess`),
which learns of answers from the database: a POST stores its answer and replies, nothing more.

:func:`serve` bounds what a slow or idle client can hold: a request's headers must arrive
within :data:`HEADER_TIMEOUT_S` of the connection (or of the previous reply), a POST body within
:data:`BODY_TIMEOUT_S`, an idle kept-alive connection is closed after
:data:`KEEP_ALIVE_TIMEOUT_S`, and beyond :data:`MAX_CONNECTIONS` open connections a new one
gets 503. Every response the process sends, uvicorn's own 400 and that 503 included, carries
:data:`SECURITY_HEADERS`.
"""

from __future__ import annotations

import asyncio
import json
import re
import socket
import sys
from pathlib import Path

from ..errors import MissingDependencyError, StudyError
from .instructions import LEGENDS, read_instructions, render_markdown
from .store import AnswerConflict, Revoked, UnknownQuery
from .study import Study

STATIC = Path(__file__).parent / "static"
MAX_BODY = 4096  # bytes of a POST body
HEADER_TIMEOUT_S = 10.0  # a request's line and headers, from the connection or the previous reply
BODY_TIMEOUT_S = 10.0  # a POST body, once its headers are in
KEEP_ALIVE_TIMEOUT_S = 5  # an idle kept-alive connection (uvicorn's timeout_keep_alive)
MAX_CONNECTIONS = 1024  # open connections at once; beyond it a new one gets 503 and is closed
_CLIP_RE = re.compile(r"^[0-9a-f]{64}$")
_QUERY_RE = re.compile(r"^q[0-9a-f]{16}$")
SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self'; media-src 'self'; img-src 'self'; "
        "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
}


def _starlette():
    try:
        import starlette  # noqa: F401
    except ImportError as err:
        raise MissingDependencyError(
            'the study server needs Starlette and uvicorn; install them with: pip install "torchpref[study]"'
        ) from err


def create_app(study: Study, rounds=None):
    """The ASGI app serving ``study`` (its rounds started and stopped with the app).

    Args:
        study: the open study.
        rounds: where the batches are computed: a :class:`~torchpref.study.rounds.RoundProcess`
            (the default: a worker process) or :class:`~torchpref.study.rounds.RoundThread`
            (a thread of this process), or ``"process"`` / ``"thread"`` for a new one.
    """
    _starlette()
    from contextlib import asynccontextmanager

    from starlette.applications import Starlette
    from starlette.requests import ClientDisconnect, Request
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Route

    from .rounds import RoundProcess, RoundThread

    if rounds is None or rounds == "process":
        rounds = RoundProcess(study)
    elif rounds == "thread":
        rounds = RoundThread(study)
    elif isinstance(rounds, str):
        raise ValueError(f"rounds must be 'process' or 'thread', not {rounds!r}")
    store, config = study.store, study.config
    total, answers = config.total, list(config.answers)  # fixed for the study's life
    clips = study.clip_store()
    instructions = render_markdown(read_instructions(study.directory, config.task))

    def error(status: int, message: str) -> JSONResponse:
        return JSONResponse({"error": message}, status_code=status, headers={"Cache-Control": "no-store"})

    def ok(body: dict) -> JSONResponse:
        return JSONResponse(body, headers={"Cache-Control": "no-store"})

    def token_of(request: Request, header_only: bool = False) -> str | None:
        header = request.headers.get("authorization", "")
        if header.lower().startswith("bearer "):
            return header[7:].strip()
        return None if header_only else request.query_params.get("token")

    def participant_of(request: Request):
        """The participant, or the error response to send."""
        token = token_of(request)
        if not token or len(token) > 200:
            return None, error(401, "missing token: open the link you were given")
        participant = store.participant_by_token(token)
        if participant is None:
            return None, error(401, "unknown token: open the link you were given")
        if participant.revoked:
            return None, error(403, "this link was revoked by the study's organisers")
        return participant, None

    def clip_url(trajectory: int) -> str | None:
        clip = store.clip_of(trajectory)
        return None if clip is None else f"/clips/{clip}.webm"

    def describe(query, answered: int) -> dict:
        a, b = study.trajectories(query.pool_index)
        left, right = (a, b) if query.left_side == 0 else (b, a)
        return {
            "query": query.id,
            "left": clip_url(left) if config.clips else None,
            "right": clip_url(right) if config.clips else None,
            "answered": answered,
            "total": total,
            "answers": answers,
        }

    def get_instructions(request: Request) -> Response:
        return ok({"html": instructions, "legend": LEGENDS.get(config.task, "")})

    async def get_query(request: Request) -> Response:
        participant, err = participant_of(request)
        if err is not None:
            return err
        query = store.current_query(participant.id, wait=False)  # the shown mark is queued, not awaited
        answered, _ = store.counts(participant.id)
        if query is not None:
            return ok(describe(query, answered))
        if answered >= total:
            return ok({"done": True, "answered": answered, "total": total})
        return ok({"preparing": True, **rounds.preparing(participant), "answered": answered,
                   "total": total})  # fmt: skip

    async def post_answer(request: Request) -> Response:
        participant, err = participant_of(request)
        if err is not None:
            return err
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY):
            return error(413, f"the request body is larger than {MAX_BODY} bytes")
        body = b""
        try:
            async with asyncio.timeout(BODY_TIMEOUT_S):
                async for part in request.stream():
                    body += part
                    if len(body) > MAX_BODY:
                        return error(413, f"the request body is larger than {MAX_BODY} bytes")
        except ClientDisconnect:
            return Response(status_code=400)  # the client left mid-body: nothing to answer, or log
        except TimeoutError:
            return error(408, f"the request body did not arrive within {BODY_TIMEOUT_S:g} s")
        try:
            data = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError):
            return error(400, 'the body must be JSON: {"query": id, "answer": "left" | "right" | "same"}')
        if (
            not isinstance(data, dict)
            or set(data) - {"query", "answer", "client"}
            or not {"query", "answer"} <= set(data)
        ):
            return error(400, 'the body must be an object with "query" and "answer"')
        query_id, answer = data.get("query"), data.get("answer")
        if not isinstance(query_id, str) or not _QUERY_RE.match(query_id):
            return error(404, "unknown query")
        if answer not in answers:
            return error(422, f"answer must be one of {', '.join(answers)}")
        try:  # committed by the store's committing thread (with any answers queued beside it)
            stored = await asyncio.wrap_future(store.submit_answer(participant.id, query_id, answer))
        except UnknownQuery:
            return error(404, "unknown query")
        except AnswerConflict as conflict:
            return error(409, str(conflict))
        except Revoked:
            return error(403, "this link was revoked by the study's organisers")
        return ok(
            {
                "stored": True,
                "duplicate": stored.duplicate,
                "query": query_id,
                "answer": stored.query.answer,
                "answered": stored.answered,
                "total": total,
                "done": stored.answered >= total,
            }
        )

    def get_clip(request: Request) -> Response:
        clip = request.path_params["clip"]
        if not _CLIP_RE.match(clip) or not store.has_clip(clip):
            return error(404, "no such clip")
        try:
            path = clips.path(clip)
        except KeyError:
            return error(404, "no such clip")
        return FileResponse(
            path, media_type="video/webm", headers={"Cache-Control": "private, max-age=31536000, immutable"}
        )

    def admin(request: Request) -> Response | None:
        token = token_of(request, header_only=True)  # never in the address (it lands in logs)
        if not token or not study.check_admin(token):
            return error(401, "this needs the study's admin token in an Authorization: Bearer header")
        return None

    def get_status(request: Request) -> Response:
        return admin(request) or ok(study.status())

    def get_export(request: Request) -> Response:
        denied = admin(request)
        if denied is not None:
            return denied
        from ..pool import versions

        return ok({"config": json.loads(config.to_json()), "seed": config.seed, "versions": versions(),
                   "answers": study.answer_rows()})  # fmt: skip

    def static(name: str, media_type: str):
        def handler(request: Request) -> Response:
            return FileResponse(STATIC / name, media_type=media_type, headers={"Cache-Control": "no-cache"})

        return handler

    @asynccontextmanager
    async def lifespan(app):
        rounds.start()
        try:
            yield
        finally:
            rounds.stop()

    app = Starlette(
        routes=[
            Route("/", static("index.html", "text/html; charset=utf-8")),
            Route("/favicon.ico", lambda request: Response(status_code=204)),
            Route("/static/app.js", static("app.js", "text/javascript; charset=utf-8")),
            Route("/static/style.css", static("style.css", "text/css; charset=utf-8")),
            Route("/api/query", get_query),
            Route("/api/instructions", get_instructions),
            Route("/api/answer", post_answer, methods=["POST"]),
            Route("/clips/{clip}.webm", get_clip),
            Route("/api/admin/status", get_status),
            Route("/api/admin/export", get_export),
        ],
        lifespan=lifespan,
    )

    async def with_headers(scope, receive, send):
        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {k.lower() for k, _ in headers}
                for k, v in SECURITY_HEADERS.items():
                    if k.lower().encode() not in present:
                        headers.append((k.lower().encode(), v.encode()))
                message = dict(message, headers=headers)
            await send(message)

        await app(scope, receive, send_with_headers if scope["type"] == "http" else send)

    with_headers.rounds = rounds  # type: ignore[attr-defined]
    return with_headers


def serve(
    directory: str | Path,
    host: str = "127.0.0.1",
    port: int = 8000,
    device: str = "cpu",
    rounds: str = "process",
    ray_address: str | None = None,
) -> None:
    """Serve the study in ``directory`` until interrupted (Ctrl-C or SIGTERM).

    Prints ``serving <study> on http://host:port`` once the socket listens (``port=0`` picks a
    free port and prints it).

    Args:
        directory: the study folder.
        host: the address to listen on.
        port: the port (0: a free one).
        device: where the learners compute.
        rounds: ``"process"`` (a worker process computes the batches) or ``"thread"`` (a
            thread of the server's own process).
        ray_address: draw the rounds' posteriors and score the pool as Ray tasks on the
            cluster at this address (``host:port`` of its head).
    """
    _starlette()
    from .rounds import RoundProcess

    study = Study(directory, device=device)
    runner = _runner(study, rounds, device, ray_address)
    if isinstance(runner, RoundProcess):
        runner.start()  # its imports overlap the checks below (the app's start finds it running)
    try:
        _serve(study, runner, directory, host, port)
    finally:
        runner.stop()


def _runner(study: Study, rounds: str, device: str, ray_address: str | None):
    """The rounds' runner :func:`serve` uses."""
    from .rounds import RoundProcess, RoundThread

    if ray_address is not None:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise MissingDependencyError(
                '--ray-address needs Ray; install it with: pip install "torchpref[ray]"'
            ) from None
    if rounds == "thread":
        return RoundThread(study, ray_address=ray_address)
    return RoundProcess(study, device=device, ray_address=ray_address)


def _serve(study: Study, runner, directory, host: str, port: int) -> None:
    import uvicorn

    problem = study.store.check()  # the full integrity check, once, before anyone is served
    if problem is not None:
        raise StudyError(
            f"{study.store.path} is damaged ({problem}); restore it from a backup before serving it"
        )
    study.pool  # noqa: B018 (load and verify the pool before the first participant arrives)
    app = create_app(study, runner)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # IPPROTO_TCP, so that asyncio sets TCP_NODELAY on each connection (else Nagle's algorithm
    # and delayed ACKs add about 40 ms to a reply on a kept-alive connection)
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as err:
        raise StudyError(f"cannot listen on {host}:{port} ({err.strerror}); choose another --port") from err
    sock.listen(512)
    bound = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn_config(app))
    print(f"serving {directory} on http://{host}:{bound}", flush=True)
    print(f"  participants: torchpref study add-participant {directory}", file=sys.stderr, flush=True)
    link_base = study.config.public_url.rstrip("/")
    if link_base.startswith(("http://127.0.0.1", "http://localhost")) and not link_base.endswith(f":{bound}"):
        print(
            f"  note: participant links start with the study's public URL {link_base}; for this server "
            f"add participants with --public-url http://{host}:{bound}",
            file=sys.stderr,
            flush=True,
        )
    server.run(sockets=[sock])


def uvicorn_config(
    app,
    *,
    header_timeout: float = HEADER_TIMEOUT_S,
    keep_alive: float = KEEP_ALIVE_TIMEOUT_S,
    max_connections: int = MAX_CONNECTIONS,
    **options,
):
    """The ``uvicorn.Config`` :func:`serve` runs ``app`` with: the timeouts and the cap above.

    ``options`` go to ``uvicorn.Config`` as well (the tests pass ``log_config=None``).
    """
    import uvicorn

    settings = dict(log_level="warning", access_log=False, lifespan="on", timeout_graceful_shutdown=10)
    settings.update(options)
    return uvicorn.Config(
        app, http=guarded_protocol(header_timeout, max_connections), timeout_keep_alive=keep_alive, **settings
    )


def guarded_protocol(header_timeout: float = HEADER_TIMEOUT_S, max_connections: int = MAX_CONNECTIONS):
    """The h11 protocol of uvicorn, with a header deadline, a connection cap and headers on its own replies.

    uvicorn closes an idle kept-alive connection, but waits for ever for the headers of a request
    that trickle in byte by byte (slowloris); this one closes a connection whose request line and
    headers are not all in ``header_timeout`` seconds after it opened or after its previous reply.
    Beyond ``max_connections`` open connections a new one is answered 503 and closed. The 400
    that uvicorn writes itself for a request it cannot parse carries :data:`SECURITY_HEADERS`.
    """
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    extra = [(k.lower().encode(), v.encode()) for k, v in SECURITY_HEADERS.items()]

    class GuardedH11Protocol(H11Protocol):
        _deadline = None  # asyncio.TimerHandle of the headers being waited for
        _waiting_cycle = None  # the request cycle before them: a new one means they arrived

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            if len(self.connections) > max_connections:
                body = b"the study server is busy; try again in a moment"
                head = [b"HTTP/1.1 503 Service Unavailable", b"content-type: text/plain; charset=utf-8",
                        b"content-length: " + str(len(body)).encode(), b"connection: close",
                        b"retry-after: 1",
                        *(k + b": " + v for k, v in extra)]  # fmt: skip
                transport.write(b"\r\n".join(head) + b"\r\n\r\n" + body)
                transport.close()
                return
            self._wait_for_headers()

        def _wait_for_headers(self) -> None:
            self._stop_waiting()
            self._waiting_cycle = self.cycle
            self._deadline = self.loop.call_later(header_timeout, self._headers_too_slow)

        def _stop_waiting(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
                self._deadline = None

        def _headers_too_slow(self) -> None:
            self._deadline = None
            if not self.transport.is_closing():
                self.transport.close()  # no reply: a client this slow is not reading one

        def handle_events(self) -> None:
            super().handle_events()
            if self._deadline is not None and self.cycle is not self._waiting_cycle:
                self._stop_waiting()  # a request's headers are complete

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._wait_for_headers()  # the next request on this connection

        def connection_lost(self, exc) -> None:
            self._stop_waiting()
            super().connection_lost(exc)

        def send_400_response(self, msg: str) -> None:
            headers = [(b"content-type", b"text/plain; charset=utf-8"), (b"connection", b"close"), *extra]
            for event in (h11.Response(status_code=400, headers=headers, reason=b"Bad Request"),
                          h11.Data(data=msg.encode("ascii", "replace")), h11.EndOfMessage()):  # fmt: skip
                self.transport.write(self.conn.send(event))
            self.transport.close()

    return GuardedH11Protocol
