"""Crash test of the study server: SIGKILL ``torchpref study serve`` again and again.

Simulated participants answer over HTTP (loopback only) while a killer SIGKILLs the server at
seeded random moments: 0 to ``--max-delay`` ms after a restart is ready, or right after a
participant has written a POST's bytes and before it reads the reply (the server is then killed
while it handles the answer). After each kill the server is restarted on a new port and the
participants reconnect; one whose POST got no reply retries the very same answer (a
participant never sends a different answer to a query it already sent).

With ``--damage-fraction F``, before a fraction F of the restarts one participant's latest
learner checkpoint is damaged (a byte of its tensors blob flipped, or its JSON cut short), as a
torn write or a bad copy would: the server must rebuild that learner from the answer log and
the participant go on.

At the end, with the server stopped, the database is checked with :mod:`sqlite3`: every
acknowledged answer is stored unchanged, no query is answered twice, ``PRAGMA
integrity_check`` is ok, queries, batches and checkpoints agree; then after a final restart
every participant must continue at its first unanswered query (or be done), every participant
then answers to the end, and each participant's whole log must replay: a fresh learner with
its seed asks exactly the batches the log holds, so no rebuild changed a query.

    python benchmarks/study_crash.py --kills 200 --participants 4 --queries 30 \
        --batch-size 5 --seed 0 --damage-fraction 0.1 --out study_crash.json

Prints progress on stderr and one JSON summary line on stdout; exits 1 when a check fails.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import http.client
import json
import os
import queue
import random
import re
import signal
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

CLI = [sys.executable, "-c", "import sys; from torchpref.cli import main; sys.exit(main())"]
HOST = "127.0.0.1"
REQUEST_TIMEOUT = 10.0  # seconds, every HTTP request
READY_TIMEOUT = 90.0  # seconds for a server to print that it listens
_SERVING = re.compile(r"serving .* on http://127\.0\.0\.1:(\d+)")
NO_REPLY = (OSError, http.client.HTTPException)  # refused, reset, closed early, timed out


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def cli(*args: str) -> None:
    """Run ``torchpref ARGS`` in this process, its output on stderr (raises on failure).

    Only the server has to be a process of its own (it is the one SIGKILLed); building the pool
    and the study here spares an import of torch each.
    """
    from torchpref.cli import main as torchpref

    with contextlib.redirect_stdout(sys.stderr):  # stdout carries the JSON summary alone
        status = torchpref(list(args))
    if status != 0:
        raise RuntimeError(f"torchpref {' '.join(args)} failed ({status})")


def make_study(root: Path, queries: int, batch_size: int, samples: int, seed: int) -> Path:
    """A Driver pool of independent pairs and a clip-less study on it; returns the study folder."""
    n = 8
    while n * (n - 1) // 2 < max(queries, batch_size):
        n += 1
    pool, study = root / "pool", root / "study"
    cli("pool", "--task", "driver", "--pairs-from", str(n), "--seed", str(seed), "--out", str(pool))
    cli(
        "study", "create", str(study), "--task", "driver", "--pool", str(pool), "--queries", str(queries),
        "--batch-size", str(batch_size), "--no-clips", "--samples", str(samples), "--seed", str(seed),
        "--quiet",
    )  # fmt: skip
    return study


def answer_for(query: str) -> str:
    """The deterministic answer a simulated participant gives to a query."""
    return "left" if hashlib.sha256(query.encode()).digest()[0] & 1 else "right"


# ---- the server ----------------------------------------------------------------------------
class Server:
    """``torchpref study serve DIR --port 0`` as a subprocess (stderr appended to ``log_path``).

    ``start_command(args, log_path)``, if given, starts ``torchpref ARGS`` instead and returns a
    ``Popen``-like handle with a text ``stdout`` (the suite forks its own process for it).
    """

    def __init__(self, study: Path, log_path: Path, start_command=None):
        self.study, self.log_path = study, log_path
        self.start_command = start_command
        self.proc: subprocess.Popen | None = None
        self.port: int | None = None

    def start(self) -> float:
        """Start it and wait until it prints its port; returns the seconds that took."""
        assert self.proc is None
        start = time.perf_counter()
        args = ["study", "serve", str(self.study), "--port", "0"]
        if self.start_command is not None:
            self.proc = self.start_command(args, self.log_path)
        else:
            with self.log_path.open("a") as err:
                self.proc = subprocess.Popen(
                    [*CLI, *args], stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL, text=True
                )
        lines: queue.Queue = queue.Queue()
        proc = self.proc

        def pump():  # keeps draining stdout so the server never blocks on it
            for line in proc.stdout:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=pump, daemon=True).start()
        deadline = start + READY_TIMEOUT
        while True:
            try:
                line = lines.get(timeout=max(0.01, deadline - time.perf_counter()))
            except queue.Empty:
                self.kill()
                raise RuntimeError(f"the server did not listen within {READY_TIMEOUT:.0f} s") from None
            if line is None:
                self.kill()
                tail = self.log_path.read_text()[-2000:]
                raise RuntimeError(f"the server exited before listening:\n{tail}")
            match = _SERVING.search(line)
            if match:
                self.port = int(match.group(1))
                return time.perf_counter() - start

    def send(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Kill it (SIGKILL unless told) and reap it; safe to call twice."""
        if self.proc is None:
            return
        self.send(sig)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=30)
        self.proc, self.port = None, None


# ---- participants --------------------------------------------------------------------------
@dataclass
class Participant:
    id: str
    token: str
    sent: dict[str, str] = field(default_factory=dict)  # every answer ever sent, per query
    acked: dict[str, str] = field(default_factory=dict)  # answers acknowledged (200, stored)
    fresh: set[str] = field(default_factory=set)  # queries acknowledged with duplicate false
    posted: set[str] = field(default_factory=set)  # queries POSTed at least once
    unreplied: set[str] = field(default_factory=set)  # POST bytes written, no reply read
    pending: str | None = None  # sent but not acknowledged yet: retry this first
    done: bool = False
    broken: bool = False


def request(port: int, method: str, path: str, token: str, body: dict | None = None, on_sent=None):
    """One HTTP request on a fresh connection: ``(status, JSON body)``; raises ``NO_REPLY``."""
    conn = http.client.HTTPConnection(HOST, port, timeout=REQUEST_TIMEOUT)
    try:
        headers = {"Authorization": f"Bearer {token}"}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        conn.request(method, path, body=data, headers=headers)
        if on_sent is not None:
            on_sent()
        resp = conn.getresponse()
        raw = resp.read()
        try:
            return resp.status, json.loads(raw)
        except ValueError:
            return resp.status, {"raw": raw[:200].decode(errors="replace")}
    finally:
        conn.close()


class Harness:
    """The participants' threads, the killer and the counters."""

    def __init__(self, study: Path, workdir: Path, queries: int, batch_size: int, seed: int,
                 max_delay: float = 0.3, post_fraction: float = 0.4, post_wait: float = 2.0,
                 damage_fraction: float = 0.0, schedule: list[str] | None = None,
                 damage_at: set[int] | None = None, start_command=None):  # fmt: skip
        """Kill moments and damage are drawn from ``seed`` unless given.

        ``schedule`` names each kill's moment in turn instead ("after_post": as a POST's bytes
        are written, "after_post_delayed": 5 ms after, "timed": ``max_delay / 2`` after the
        restart is ready); ``damage_at`` holds the restarts (1 for the first) before which a
        checkpoint is damaged instead of a ``damage_fraction`` of them. The suite's test uses
        both: a few chosen kills rather than many random ones. ``start_command`` is the
        :class:`Server`'s (default: a new interpreter at each start).
        """
        self.study, self.queries, self.batch_size = study, queries, batch_size
        self.rng = random.Random(seed)
        self.damage_rng = random.Random(f"{seed}/damage")  # its own stream: kill moments as without
        self.damage_fraction = damage_fraction
        self.schedule, self.damage_at = schedule, damage_at
        self.kills_started = 0
        self.damaged: list[dict] = []
        self.max_delay, self.post_fraction, self.post_wait = max_delay, post_fraction, post_wait
        self.server = Server(study, workdir / "server.log", start_command)
        self.cond = threading.Condition()
        self.port: int | None = None
        self.gen = 0  # bumped at every start and kill
        self.armed: int | None = None  # a generation to kill right after the next POST is sent
        self.armed_delay = 0.0  # 0: SIGKILL from the participant's thread as the bytes are written
        self.killed = threading.Event()
        self.stopping = threading.Event()
        self.kills_done = threading.Event()
        self.participants: list[Participant] = []
        self.problems: list[str] = []
        self.stats = dict.fromkeys(
            ["gets", "preparing", "posts", "retries", "no_reply", "not_sent", "acked", "duplicate_acks",
             "unacked_then_found_stored", "unacked_then_stored_on_retry", "double_fresh_acks",
             "conflicts", "not_found", "http_errors"], 0,
        )  # fmt: skip
        self.kill_modes = {"timed": 0, "after_post": 0, "after_post_delayed": 0, "post_wait_expired": 0}
        self.restart_seconds: list[float] = []
        self._study_api = None

    # ---- bookkeeping -------------------------------------------------------------------------
    def count(self, key: str, n: int = 1) -> None:
        with self.cond:
            self.stats[key] += n

    def problem(self, message: str) -> None:
        with self.cond:
            self.problems.append(message)
        log(f"PROBLEM: {message}")

    def add_participant(self) -> Participant:
        with self.cond:
            if self._study_api is None:
                from torchpref.study import Study

                self._study_api = Study(self.study)
            row = self._study_api.add_participant()
            p = Participant(row["participant"], row["token"])
            self.participants.append(p)
        return p

    # ---- the server's life -------------------------------------------------------------------
    def start_server(self) -> None:
        restart = len(self.restart_seconds)  # 0: the first start
        if self.damage_at is not None:
            damage = restart in self.damage_at
        else:
            damage = bool(restart) and self.damage_rng.random() < self.damage_fraction
        if damage:
            self.damage_checkpoint()  # the server is down: as a torn write or a bad copy would
        seconds = self.server.start()
        with self.cond:
            self.gen += 1
            self.port = self.server.port
            self.restart_seconds.append(seconds)
            self.cond.notify_all()

    def damage_checkpoint(self) -> None:
        """Damage one participant's latest checkpoint: a byte of its blob flipped, or its JSON cut."""
        db = sqlite3.connect(self.study / "study.sqlite", timeout=30)
        try:
            rows = db.execute(
                "SELECT participant, MAX(batch) FROM checkpoints GROUP BY participant ORDER BY participant"
            ).fetchall()
            if self.damage_at is not None:  # chosen restarts: a learner that has a batch to come
                with self.cond:
                    ahead = {p.id for p in self.participants if len(p.acked) + self.batch_size < self.queries}
                rows = [row for row in rows if row[0] in ahead] or rows
            if not rows:
                return
            pid, batch = self.damage_rng.choice(rows)
            meta, blob = db.execute(
                "SELECT meta, tensors FROM checkpoints WHERE participant = ? AND batch = ?", (pid, batch)
            ).fetchone()
            if self.damage_rng.random() < 0.8:
                blob = bytearray(blob)
                blob[self.damage_rng.randrange(len(blob))] ^= 1 << self.damage_rng.randrange(8)
                db.execute("UPDATE checkpoints SET tensors = ? WHERE participant = ? AND batch = ?",
                           (bytes(blob), pid, batch))  # fmt: skip
                what = "blob bit flipped"
            else:
                db.execute("UPDATE checkpoints SET meta = ? WHERE participant = ? AND batch = ?",
                           (meta[: self.damage_rng.randrange(len(meta))], pid, batch))  # fmt: skip
                what = "JSON cut short"
            db.commit()
            self.damaged.append({"participant": pid, "batch": batch, "what": what})
        finally:
            db.close()

    def finish_all(self, timeout: float = 120.0) -> None:
        """With the final server up: every participant answers to the end."""
        deadline = time.monotonic() + timeout
        for p in self.participants:
            while not p.done and not p.broken and time.monotonic() < deadline:
                port, gen = self.current(timeout=1.0)
                if port is None:
                    self.problem("the final server is down")
                    return
                try:
                    self.step(p, port, gen)
                except NO_REPLY as err:
                    self.problem(f"{p.id}: the final server gave no reply ({err})")
                    return
            if not p.done:
                self.problem(f"{p.id}: did not finish on the final server")

    def check_replay(self) -> int:
        """Replay each participant's log with a fresh learner; the number whose log replays."""
        from torchpref.errors import StudyError
        from torchpref.study import Study

        study, ok = Study(self.study), 0
        for p in self.participants:
            participant = study.store.participant(p.id)
            learning = [q for q in study.store.queries(p.id) if q.repeat_of is None]
            try:
                study.replay_learner(participant, learning)
                ok += 1
            except StudyError as err:
                self.problem(f"{p.id}: {err}")
        study.store.close()
        return ok

    def kill_server(self) -> None:
        with self.cond:
            self.armed = None
            self.gen += 1
            self.port = None
            self.server.send(signal.SIGKILL)
            self.cond.notify_all()
        self.server.kill()

    def current(self, timeout: float) -> tuple[int | None, int]:
        """The live server's port and generation (None while it is down, after ``timeout``)."""
        with self.cond:
            self.cond.wait_for(lambda: self.port is not None or self.stopping.is_set(), timeout)
            return self.port, self.gen

    def wait_newer(self, gen: int, timeout: float) -> None:
        with self.cond:
            self.cond.wait_for(lambda: self.gen > gen or self.stopping.is_set(), timeout)

    def post_sent(self, gen: int) -> None:
        """Called right after a POST's bytes are written: SIGKILL now if the killer armed it."""
        with self.cond:
            if self.armed is not None and self.armed == gen:
                self.armed = None
                if self.armed_delay == 0:
                    self.server.send(signal.SIGKILL)
                self.killed.set()

    # ---- a participant's thread ----------------------------------------------------------------
    def post(self, p: Participant, query: str, port: int, gen: int) -> None:
        answer = p.sent[query]
        if query in p.posted:
            self.count("retries")
        p.posted.add(query)
        self.count("posts")
        written = False

        def on_sent():
            nonlocal written
            written = True
            self.post_sent(gen)

        try:
            status, body = request(port, "POST", "/api/answer", p.token, {"query": query, "answer": answer},
                                   on_sent)  # fmt: skip
        except NO_REPLY:
            if written:
                p.unreplied.add(query)
                self.count("no_reply")
            else:
                self.count("not_sent")
            raise
        if status == 200 and body.get("stored") is True:
            if body.get("query") != query or body.get("answer") != answer:
                self.problem(f"{p.id}: the ack of {query} says {body} (sent {answer!r})")
            duplicate = bool(body.get("duplicate"))
            if duplicate:
                self.count("duplicate_acks")
                if query in p.unreplied and query not in p.acked:
                    self.count("unacked_then_found_stored")
            else:
                if query in p.fresh:
                    self.count("double_fresh_acks")
                    self.problem(f"{p.id}: {query} was acknowledged as newly stored twice")
                if query in p.unreplied and query not in p.acked:
                    self.count("unacked_then_stored_on_retry")
                p.fresh.add(query)
            if query not in p.acked:
                self.count("acked")
            p.acked[query] = answer
            p.pending = None
            if body.get("answered") != len(p.acked):
                self.problem(
                    f"{p.id}: the server counts {body.get('answered')} answers, acked {len(p.acked)}"
                )
        elif status == 409:
            self.count("conflicts")
            self.problem(f"{p.id}: 409 for {query} (always sent {answer!r}): {body}")
            p.broken = True
        elif status == 404:
            self.count("not_found")
            self.problem(f"{p.id}: 404 for its own query {query}: {body}")
            p.broken = True
        else:
            self.count("http_errors")
            log(f"{p.id}: POST {query} -> {status} {body}")
            time.sleep(0.05)

    def step(self, p: Participant, port: int, gen: int) -> None:
        """One request of participant ``p``: retry the pending answer, or get and answer a query."""
        if p.pending is not None:
            self.post(p, p.pending, port, gen)
            return
        self.count("gets")
        status, body = request(port, "GET", "/api/query", p.token)
        if status != 200:
            self.count("http_errors")
            log(f"{p.id}: GET -> {status} {body}")
            time.sleep(0.05)
            return
        if body.get("answered") != len(p.acked):
            self.problem(f"{p.id}: GET says {body.get('answered')} answered, {len(p.acked)} were acked")
        if "query" in body:
            query = body["query"]
            if query in p.acked:
                self.problem(f"{p.id}: was asked {query} again, already acknowledged")
                p.broken = True
                return
            p.sent.setdefault(query, answer_for(query))  # never a different answer to a sent query
            p.pending = query
            self.post(p, query, port, gen)
        elif body.get("preparing"):
            self.count("preparing")
            time.sleep(min(int(body.get("retry_after_ms", 50)), 50) / 1000)
        elif body.get("done"):
            if len(p.acked) != self.queries:
                self.problem(f"{p.id}: done after {len(p.acked)} acknowledged answers of {self.queries}")
            p.done = True
        else:
            self.problem(f"{p.id}: unexpected GET body {body}")
            p.broken = True

    def worker(self, p: Participant) -> None:
        try:
            while not self.stopping.is_set():
                if p.done or p.broken:
                    if self.kills_done.is_set():
                        return
                    p = self.add_participant()  # keep the kills meeting live participants
                    continue
                port, gen = self.current(timeout=1.0)
                if port is None:
                    continue
                try:
                    self.step(p, port, gen)
                except NO_REPLY:
                    self.wait_newer(gen, timeout=1.0)
        except Exception as err:  # a harness bug: report it rather than hang
            self.problem(f"worker of {p.id} crashed: {type(err).__name__}: {err}")

    # ---- the killer --------------------------------------------------------------------------
    def kill_once(self) -> None:
        mode = self.schedule[self.kills_started] if self.schedule is not None else None
        self.kills_started += 1
        if mode not in (None, "after_post", "after_post_delayed", "timed"):
            raise ValueError(f"unknown kill moment {mode!r}; known: after_post, after_post_delayed, timed")
        if mode is None:
            after_post = self.rng.random() < self.post_fraction
        else:
            after_post = mode in ("after_post", "after_post_delayed")
        if after_post:
            self.killed.clear()
            # half at once, half up to 10 ms later: while the answer is parsed, committed, replied
            if mode is None:
                delay = 0.0 if self.rng.random() < 0.5 else self.rng.uniform(0.0, 0.010)
            else:
                delay = 0.0 if mode == "after_post" else 0.005
            with self.cond:
                self.armed, self.armed_delay = self.gen, delay
            if self.killed.wait(self.post_wait):
                if delay:
                    time.sleep(delay)
                    self.kill_modes["after_post_delayed"] += 1
                else:
                    self.kill_modes["after_post"] += 1
            else:
                self.kill_modes["post_wait_expired"] += 1
        else:
            time.sleep(self.rng.uniform(0.0, self.max_delay) if mode is None else self.max_delay / 2)
            self.kill_modes["timed"] += 1
        self.kill_server()

    def run(self, participants: int, kills: int, progress_every: int = 10) -> dict:
        start = time.perf_counter()
        initial = [self.add_participant() for _ in range(participants)]
        threads = [threading.Thread(target=self.worker, args=(p,), daemon=True) for p in initial]
        try:
            self.start_server()
            for t in threads:
                t.start()
            for k in range(kills):
                self.kill_once()
                if k + 1 < kills:
                    self.start_server()
                if (k + 1) % progress_every == 0 or k + 1 == kills:
                    log(f"kill {k + 1}/{kills}: {self.stats['acked']} answers acknowledged, "
                        f"{len(self.participants)} participants, {len(self.problems)} problems")  # fmt: skip
            self.kills_done.set()
            self.stopping.set()
            with self.cond:
                self.cond.notify_all()
            for t in threads:
                t.join(timeout=REQUEST_TIMEOUT + 5)
                if t.is_alive():
                    self.problem("a participant thread did not stop")
            stopped = check_database(self.study / "study.sqlite", self.participants, self.queries,
                                     self.batch_size)  # fmt: skip
            for message in stopped["problems"]:
                self.problem(f"database (server killed): {message}")
            self.start_server()  # the final restart
            self.check_continuation()
            self.finish_all()
            self.server.kill(signal.SIGTERM)
            replayed = self.check_replay()
            final = check_database(self.study / "study.sqlite", self.participants, self.queries,
                                   self.batch_size)  # fmt: skip
            for message in final["problems"]:
                self.problem(f"database (final): {message}")
        finally:
            self.stopping.set()
            self.server.kill()
        wall = time.perf_counter() - start
        log_text = self.server.log_path.read_text() if self.server.log_path.exists() else ""
        failures = log_text.count("the next batch of")
        rebuilt = [
            line.split("replayed): ", 1)[-1]
            for line in log_text.splitlines()
            if "rebuilt the learner" in line
        ]
        reasons: dict[str, int] = {}
        for reason in rebuilt:  # the reason without the participant's id
            key = re.sub(r"p\d+-[0-9a-f]{8}", "P", reason)
            key = re.sub(r"\(batch \d+\)", "(batch k)", key)
            key = key if len(key) < 120 else key[:117] + "..."
            reasons[key] = reasons.get(key, 0) + 1
        if failures:
            self.problem(f"{failures} batch computations failed (see {self.server.log_path})")
        restarts = self.restart_seconds[1:]
        return {
            "kills": sum(self.kill_modes.values()),
            "kill_modes": dict(self.kill_modes),
            "restarts": len(restarts),
            "answers_acknowledged": self.stats["acked"],
            "answers_lost": max(stopped["lost"], final["lost"]),
            "duplicates": max(stopped["duplicates"], final["duplicates"]),
            "retries": self.stats["retries"],
            "posts_without_reply": self.stats["no_reply"],
            "unacknowledged_then_found_stored": self.stats["unacked_then_found_stored"],
            "unacknowledged_then_stored_on_retry": self.stats["unacked_then_stored_on_retry"],
            "pending_at_stop_stored": stopped["pending_stored"],
            "pending_at_stop_not_stored": stopped["pending_not_stored"],
            "conflicts": self.stats["conflicts"],
            "http_errors": self.stats["http_errors"],
            "batch_failures": failures,
            "checkpoints_damaged": len(self.damaged),
            "checkpoints_damaged_how": {
                w: sum(d["what"] == w for d in self.damaged) for w in ("blob bit flipped", "JSON cut short")
            },  # fmt: skip
            "learners_rebuilt_from_log": len(rebuilt),
            "rebuild_reasons": reasons,
            "logs_that_replay": replayed,
            "tracebacks_in_log": log_text.count("Traceback"),
            "participants": len(self.participants),
            "participants_done": final["done"],
            "answers_in_db": final["answers"],
            "queries_in_db": final["queries"],
            "integrity_check": final["integrity"],
            "requests": {
                "gets": self.stats["gets"],
                "preparing": self.stats["preparing"],
                "posts": self.stats["posts"],
            },  # fmt: skip
            "wall_s": round(wall, 2),
            "restart_to_ready_mean_s": round(statistics.mean(restarts), 3) if restarts else None,
            "restart_to_ready_max_s": round(max(restarts), 3) if restarts else None,
            "problems": list(self.problems),
            "ok": not self.problems,
        }

    def check_continuation(self, timeout: float = 60.0) -> None:
        """After the final restart: each participant continues at its first unanswered query."""
        db = sqlite3.connect(self.study / "study.sqlite", timeout=30)
        try:
            for p in self.participants:
                deadline = time.monotonic() + timeout
                while True:
                    port, _ = self.current(timeout=1.0)
                    if port is None:
                        self.problem("the final server is down")
                        return
                    # the log before the GET: a batch stored after it cannot look like one missed
                    answered = db.execute(
                        "SELECT COUNT(*) FROM answers WHERE participant = ?", (p.id,)
                    ).fetchone()[0]
                    first = db.execute(
                        "SELECT q.id FROM queries q LEFT JOIN answers a ON a.query = q.id "
                        "WHERE q.participant = ? AND a.query IS NULL ORDER BY q.seq LIMIT 1",
                        (p.id,),
                    ).fetchone()
                    status, body = request(port, "GET", "/api/query", p.token)
                    if status != 200:
                        self.problem(f"{p.id}: final GET -> {status} {body}")
                        break
                    if body.get("answered") != answered:
                        self.problem(
                            f"{p.id}: final GET says {body.get('answered')} answered, the log {answered}"
                        )
                    if "query" in body:
                        if first is None or body["query"] != first[0]:
                            self.problem(f"{p.id}: continues at {body['query']}, first unanswered is {first}")
                        break
                    if body.get("done"):
                        if answered != self.queries or first is not None:
                            self.problem(f"{p.id}: done with {answered} answers, first unanswered {first}")
                        break
                    if not body.get("preparing"):
                        self.problem(f"{p.id}: unexpected final GET body {body}")
                        break
                    if first is not None:
                        self.problem(f"{p.id}: preparing although {first[0]} is unanswered")
                        break
                    if time.monotonic() > deadline:
                        self.problem(f"{p.id}: still preparing {timeout:.0f} s after the final restart")
                        break
                    time.sleep(0.05)
                # settle a pending answer with the same answer: it is stored exactly once
                if p.pending is not None and not p.broken:
                    port, gen = self.current(timeout=1.0)
                    try:
                        self.post(p, p.pending, port, gen)
                    except NO_REPLY as err:
                        self.problem(f"{p.id}: the final server gave no reply ({err})")
                    if p.pending is not None:
                        self.problem(f"{p.id}: the pending answer was not acknowledged on the final server")
        finally:
            db.close()


# ---- the database checks -------------------------------------------------------------------
def check_database(path: Path, participants: list[Participant], queries: int, batch_size: int) -> dict:
    """Check the study database (its server stopped) against what the participants saw."""
    problems: list[str] = []
    db = sqlite3.connect(path, timeout=30)
    try:
        integrity = db.execute("PRAGMA integrity_check").fetchone()[0]
        if integrity != "ok":
            problems.append(f"integrity_check: {integrity}")
        fk = db.execute("PRAGMA foreign_key_check").fetchall()
        if fk:
            problems.append(f"foreign_key_check: {fk[:5]}")
        total, distinct = db.execute("SELECT COUNT(*), COUNT(DISTINCT query) FROM answers").fetchone()
        duplicates = total - distinct
        if duplicates:
            problems.append(f"{duplicates} queries answered more than once")
        stray = db.execute(
            "SELECT COUNT(*) FROM answers a LEFT JOIN queries q ON q.id = a.query "
            "WHERE q.id IS NULL OR q.participant != a.participant"
        ).fetchone()[0]
        if stray:
            problems.append(f"{stray} answers to no query of their participant")
        bad_outcome = db.execute(
            "SELECT COUNT(*) FROM answers a JOIN queries q ON q.id = a.query WHERE a.outcome != "
            "CASE WHEN a.answer = 'same' THEN 0 "
            "WHEN (a.answer = 'left') = (q.left_side = 0) THEN 1 ELSE -1 END"
        ).fetchone()[0]
        if bad_outcome:
            problems.append(f"{bad_outcome} answers whose outcome disagrees with the side shown")
        lost = pending_stored = pending_not_stored = done = 0
        for p in participants:
            rows = db.execute(
                "SELECT q.id, q.seq, q.batch, a.answer FROM queries q LEFT JOIN answers a ON a.query = q.id "
                "WHERE q.participant = ? ORDER BY q.seq",
                (p.id,),
            ).fetchall()
            stored = {r[0]: r[3] for r in rows if r[3] is not None}
            for query, answer in p.acked.items():
                if stored.get(query) != answer:
                    lost += 1
                    problems.append(f"{p.id}: acknowledged {query}={answer!r}, stored {stored.get(query)!r}")
            for query, answer in p.sent.items():
                if query in stored and stored[query] != answer:
                    problems.append(f"{p.id}: sent {query}={answer!r}, stored {stored[query]!r}")
            if p.pending is not None:
                if p.pending in stored:
                    pending_stored += 1
                else:
                    pending_not_stored += 1
            seqs = [r[1] for r in rows]
            if seqs != list(range(len(rows))):
                problems.append(f"{p.id}: seqs are not 0..{len(rows) - 1}: {seqs}")
            if len(rows) > queries:
                problems.append(f"{p.id}: {len(rows)} queries, more than N = {queries}")
            answered = [r[3] is not None for r in rows]
            if answered != sorted(answered, reverse=True):
                problems.append(f"{p.id}: the answers are not a prefix of the queries by seq")
            if len(rows) == queries and all(answered):
                done += 1
            # batches: 0, 1, ... in seq order, each full (b, or what is left of N)
            batches: dict[int, list[int]] = {}
            for _, seq, batch, _ in rows:
                batches.setdefault(batch, []).append(seq)
            if sorted(batches) != list(range(len(batches))):
                problems.append(f"{p.id}: batch numbers {sorted(batches)}")
            start = 0
            for k in sorted(batches):
                expected = list(range(start, start + min(batch_size, queries - start)))
                if batches[k] != expected:
                    problems.append(f"{p.id}: batch {k} holds seqs {batches[k]}, expected {expected}")
                start += len(batches[k])
            # checkpoints: one per batch, knowing the answers before it; a final one when done
            checkpoints = dict(
                db.execute(
                    "SELECT batch, answered FROM checkpoints WHERE participant = ?", (p.id,)
                ).fetchall()
            )
            before = 0
            for k in sorted(batches):
                if checkpoints.get(k) != before:
                    problems.append(
                        f"{p.id}: checkpoint of batch {k} knows {checkpoints.get(k)}, expected {before}"
                    )
                before += len(batches[k])
            extra = {k: v for k, v in checkpoints.items() if k not in batches}
            if extra and (extra != {len(batches): queries} or not (len(rows) == queries and all(answered))):
                problems.append(f"{p.id}: unexpected checkpoints {extra}")
        answers = total
        n_queries = db.execute("SELECT COUNT(*) FROM queries").fetchone()[0]
    finally:
        db.close()
    return {
        "problems": problems, "integrity": integrity, "duplicates": duplicates, "lost": lost,
        "pending_stored": pending_stored, "pending_not_stored": pending_not_stored, "done": done,
        "answers": answers, "queries": n_queries,
    }  # fmt: skip


def run_crash(workdir: Path, kills: int, participants: int, queries: int, batch_size: int, seed: int,
              samples: int = 200, max_delay: float = 0.3, post_fraction: float = 0.4,
              damage_fraction: float = 0.0) -> dict:  # fmt: skip
    """Build a study in ``workdir`` and crash its server ``kills`` times; the summary dict."""
    workdir = Path(workdir)
    start = time.perf_counter()
    study = make_study(workdir, queries, batch_size, samples, seed)
    log(f"study ready in {time.perf_counter() - start:.1f} s: {study}")
    harness = Harness(
        study,
        workdir,
        queries,
        batch_size,
        seed,
        max_delay=max_delay,
        post_fraction=post_fraction,
        damage_fraction=damage_fraction,
    )
    summary = harness.run(participants, kills)
    summary["config"] = {"kills": kills, "participants": participants, "queries": queries,
                         "batch_size": batch_size, "seed": seed, "samples": samples,
                         "max_delay_ms": int(max_delay * 1000), "post_fraction": post_fraction,
                         "damage_fraction": damage_fraction}  # fmt: skip
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=200)
    parser.add_argument("--participants", type=int, default=4)
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=5)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-delay-ms", type=int, default=300, help="timed kills: 0 to this after ready")
    parser.add_argument("--post-fraction", type=float, default=0.4, help="kills fired right after a POST")
    parser.add_argument("--damage-fraction", type=float, default=0.0,
                        help="restarts before which a learner checkpoint is damaged")  # fmt: skip
    parser.add_argument("--workdir", default=None, help="keep the study here (default: a temporary folder)")
    parser.add_argument("--out", default=None, help="also write the summary JSON here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="study_crash_") as tmp:
        workdir = Path(args.workdir) if args.workdir else Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        summary = run_crash(workdir, args.kills, args.participants, args.queries, args.batch_size, args.seed,
                            samples=args.samples, max_delay=args.max_delay_ms / 1000,
                            post_fraction=args.post_fraction,
                            damage_fraction=args.damage_fraction)  # fmt: skip
    text = json.dumps(summary)
    if args.out:
        Path(args.out).write_text(json.dumps(summary, indent=1))
    print(text, flush=True)
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
