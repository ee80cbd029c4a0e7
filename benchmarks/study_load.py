"""Load test of the study server: P simulated participants answer over HTTP on loopback.

For every P of ``--participants`` and every mode (``human``: a seeded think time before each
answer; ``fast``: none), a fresh clip-less Driver study is created (``torchpref study create
--no-clips``, participants added in-process with ``Study.add_participant``), ``torchpref study
serve DIR --port 0`` is started as a subprocess (127.0.0.1 only) and P threads answer it, each
with one keep-alive ``http.client`` connection (reopened after 4 s idle, below uvicorn's 5 s
keep-alive timeout, or after any error), like a browser tab (``--fresh-connections``: one
connection per request):

1. ``GET /api/query``; on ``{"preparing": true}`` wait ``max(100, retry_after_ms)`` ms (as the
   page does) and ask again;
2. human mode: think for a lognormal time (mean ``--think-ms``, sigma 0.5, seeded per
   participant; cut short only by the run's end);
3. ``POST /api/answer`` with a deterministic answer; it must be 200, ``stored``, ``duplicate:
   false``, with ``answered`` one more than before.

A ``--retry-fraction`` of the participants (at least one when the fraction is above 0) send
the same POST twice for up to 3 of their answers, as if the first reply were lost: both must be
200, the second ``duplicate: true``. A ``--reload-fraction`` "reload the page" once mid-study,
while thinking: a fresh ``GET /api/query`` must return the same pending query id.

Figures (latencies in ms, percentiles by nearest rank; each configuration is one JSON line):

- ``post_answer_ms``: wall time of each first ``POST /api/answer`` (request written to reply
  read); ``duplicate_post_ms`` the retried ones.
- ``next_query_ready_ms``: from the moment the reply to an acknowledged POST was read until a
  ``GET /api/query`` returned a real query (or ``done``), including every ``preparing`` reply
  and its wait in between: what a participant sees between clicking and the next pair.
  ``after_batch`` counts only POSTs that completed a batch (answered a multiple of b, before
  the last answer), where the next batch must be computed; ``after_any_post`` counts every
  POST but the last; ``first`` is from a participant's first GET (its first batch is queued
  when the server starts, since the participants exist before it does).
- ``get_query_ms``: each single ``GET /api/query`` (a blocked event loop shows here).
- ``preparing_replies``, ``errors`` (non-200 replies by status, and requests with no reply),
  ``answers_acknowledged``, throughput (acknowledged answers per second of the run).
- With the server stopped, the database is read with :mod:`sqlite3`: ``answers_lost``
  (acknowledged but not stored with that answer: must be 0), ``duplicates_stored`` (``COUNT(*)
  - COUNT(DISTINCT query)`` of the answers, must be 0) and ``answers_in_db`` against
  ``answers_acknowledged`` (more only for a POST cut off by the run's end).
- ``server_cpu_s``: user + system seconds of the server process (``/proc/PID/stat``) from
  listening to the run's end, its mean percentage of one core and the peak over 1 s windows;
  ``worker_cpu_s`` those of its child processes (the round worker; a worker restarted during
  the run counts from its start); ``client_cpu_s`` the harness's own (it shares the machine's
  cores with the server); ``load_average_start`` / ``_end`` the machine's load averages (1, 5
  and 15 minutes, as ``uptime`` prints them) when the participants started and stopped.

The stated goals apply at human pace: p99 of ``POST /api/answer`` under 200 ms and p99 of the
next-query-ready time under 1 s (judged on ``after_batch`` and ``after_any_post``); fast mode is
reported only. A human-pace run stops at ``--duration-s`` (default 60 s; fast mode 300 s), so
participants may be unfinished then (``participants_done`` says how many finished).

    python benchmarks/study_load.py --participants 1,10,50,100,200 --mode both --queries 30 \
        --batch-size 10 --think-ms 3000 --duration-s 60 --samples 1000 --seed 0 --out load.json

The pool is all pairs of ``--pool-trajectories`` Driver trajectories (100: 4950 pairs), built
once; ``--pool-size K`` builds K independent pairs instead (e.g. 50000; it takes longer to
simulate, and with ``--no-clips`` no clip is rendered). Prints one JSON line per configuration
and a final summary line on stdout (progress on stderr); ``--out`` writes them all as one JSON
document. ``--serve-args`` adds arguments to every ``study serve`` (``--rounds thread``: the
rounds in the server's process; ``--ray-address ADDR``: their draws and scoring on a Ray
cluster; ``--ray-head``: start a Ray head on 127.0.0.1 with ``--ray-cpus`` CPUs for the run,
at nice ``+--ray-nice`` like the round worker, since here its workers share the server's CPU,
serve every configuration with ``--ray-address`` at it and stop it at the end). Exits 1 when
an answer is lost or duplicated, a check fails or a participant of a fast run does not finish;
a goal not met is reported, not an exit status.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import math
import os
import random
import signal
import sqlite3
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from study_crash import HOST, NO_REPLY, REQUEST_TIMEOUT, Server, answer_for, cli, log  # noqa: E402

# torchpref.study.scheduler.ROUND_LOG_ENV, spelled out: this script also runs older versions
ROUND_LOG_ENV = "TORCHPREF_STUDY_ROUND_LOG"

IDLE_REOPEN = 4.0  # s: reopen a connection idle this long (uvicorn closes idle ones after 5 s)
THINK_SIGMA = 0.5  # of the lognormal think time
STUCK_S = 120.0  # s of preparing replies in a row before a participant counts as stuck
POLL_MIN_MS, POLL_MAX_MS = 100, 5000
GOAL_POST_P99_MS, GOAL_READY_P99_MS = 200.0, 1000.0


# ---- figures -------------------------------------------------------------------------------
def percentile(values: list[float], q: float) -> float | None:
    """The nearest-rank ``q``-th percentile (None for no values)."""
    if not values:
        return None
    ordered = sorted(values)
    return ordered[max(0, math.ceil(q / 100 * len(ordered)) - 1)]


def figures(values: list[float]) -> dict:
    r = lambda v: None if v is None else round(v, 1)  # noqa: E731
    return {"n": len(values), "p50": r(percentile(values, 50)), "p99": r(percentile(values, 99)),
            "max": r(max(values) if values else None)}  # fmt: skip


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` (None when it is gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after the command name, which may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def children(pid: int) -> list[int]:
    """The child processes of ``pid`` (the server's round worker)."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            out += [int(c) for c in task.read_text().split()]
        except OSError:
            continue
    return out


def tree_cpu_seconds(pid: int) -> float:
    """CPU seconds of the children of ``pid`` alive now (0 when none)."""
    return sum(cpu_seconds(c) or 0.0 for c in children(pid))


def load_average() -> list[float]:
    """The machine's 1, 5 and 15 minute load averages (``uptime``'s figures)."""
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


class CpuMonitor(threading.Thread):
    """Samples a process's CPU seconds every second: the peak percentage of one core."""

    def __init__(self, pid: int):
        super().__init__(daemon=True)
        self.pid, self.peak = pid, 0.0
        self.halt = threading.Event()

    def run(self) -> None:
        last, t_last = cpu_seconds(self.pid), time.perf_counter()
        while not self.halt.wait(1.0) and last is not None:
            now, t_now = cpu_seconds(self.pid), time.perf_counter()
            if now is None:
                return
            self.peak = max(self.peak, 100 * (now - last) / (t_now - t_last))
            last, t_last = now, t_now


# ---- a participant's connection --------------------------------------------------------------
class Client:
    """One keep-alive HTTP connection to the server; every request has ``REQUEST_TIMEOUT``."""

    def __init__(self, port: int, token: str, fresh: bool = False):
        self.port, self.token, self.fresh = port, token, fresh
        self.conn: http.client.HTTPConnection | None = None
        self.last = 0.0

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def call(self, method: str, path: str, body: dict | None = None) -> tuple[int, dict, float]:
        """``(status, JSON body, milliseconds)``; raises ``NO_REPLY`` (the connection is closed)."""
        if self.conn is not None and time.perf_counter() - self.last > IDLE_REOPEN:
            self.close()
        if self.conn is None:
            self.conn = http.client.HTTPConnection(HOST, self.port, timeout=REQUEST_TIMEOUT)
        headers = {"Authorization": f"Bearer {self.token}"}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        start = time.perf_counter()
        try:
            self.conn.request(method, path, body=data, headers=headers)
            resp = self.conn.getresponse()
            raw = resp.read()
        except NO_REPLY:
            self.close()
            raise
        self.last = time.perf_counter()
        ms = 1000 * (self.last - start)
        if resp.will_close or self.fresh:
            self.close()
        try:
            return resp.status, json.loads(raw), ms
        except ValueError:
            return resp.status, {"raw": raw[:200].decode(errors="replace")}, ms


# ---- the participants ------------------------------------------------------------------------
@dataclass
class Sim:
    id: str
    token: str
    rng: random.Random
    retry_at: set[int] = field(default_factory=set)  # answer numbers POSTed twice
    reload_at: int | None = None  # the answer number before which the page is reloaded
    acked: dict[str, str] = field(default_factory=dict)
    done: bool = False
    stuck: bool = False
    reloads: list[bool] = field(default_factory=list)  # True: the reload saw the same query


class Load:
    """One configuration: a served study, its participants' threads and the counters."""

    def __init__(self, study: Path, workdir: Path, participants: int, mode: str, batch_size: int,
                 think_ms: float, duration_s: float, seed: int, retry_fraction: float = 0.1,
                 reload_fraction: float = 0.1, fresh: bool = False, start_command=None):  # fmt: skip
        self.fresh = fresh
        self.study, self.mode, self.batch_size = study, mode, batch_size
        self.think_ms, self.duration_s = think_ms, duration_s
        self.server = Server(study, workdir / f"server_{mode}_{participants}.log", start_command)
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.problems: list[str] = []
        keys = ("post", "dup_post", "get", "ready_any", "ready_batch", "ready_first", "ready_done")
        self.lat: dict[str, list[float]] = {k: [] for k in keys}
        self.count = dict.fromkeys(["preparing", "no_reply", "duplicate_posts", "duplicate_acks_ok"], 0)
        self.errors: dict[str, int] = {}
        rng = random.Random(f"study_load/{seed}/{mode}/{participants}")
        from torchpref.study import Study

        api = Study(study)
        total = api.config.queries
        self.sims = []
        for i in range(participants):
            row = api.add_participant(f"load{i}")
            self.sims.append(
                Sim(row["participant"], row["token"], random.Random(f"{seed}/{mode}/{participants}/{i}"))
            )

        def pick(fraction: float) -> list[Sim]:  # at least one when the fraction is above 0
            return (
                rng.sample(self.sims, min(participants, max(1, round(fraction * participants))))
                if fraction
                else []
            )

        for s in pick(retry_fraction):
            s.retry_at = set(rng.sample(range(total), min(3, total)))
        for s in pick(reload_fraction):
            s.reload_at = rng.randrange(1, total) if total > 1 else 0
        self.total = total

    def problem(self, message: str) -> None:
        with self.lock:
            self.problems.append(message)
        log(f"PROBLEM: {message}")

    def note(self, key: str, ms: float) -> None:
        with self.lock:
            self.lat[key].append(ms)

    def error(self, what: str, status: int | str, body) -> None:
        with self.lock:
            key = f"{what} {status}"
            self.errors[key] = self.errors.get(key, 0) + 1
        log(f"{what} -> {status} {body}")

    def think(self, s: Sim) -> None:
        if self.mode == "human":
            mu = math.log(self.think_ms / 1000) - THINK_SIGMA**2 / 2
            self.stop.wait(s.rng.lognormvariate(mu, THINK_SIGMA))

    def get(self, s: Sim, client: Client) -> dict | None:
        """A query (or done) after polling through ``preparing``; None when the run stops."""
        since_preparing = None
        while not self.stop.is_set():
            try:
                status, body, ms = client.call("GET", "/api/query")
            except NO_REPLY as err:
                self.error("GET", type(err).__name__, err)
                with self.lock:
                    self.count["no_reply"] += 1
                self.stop.wait(0.1)
                continue
            self.note("get", ms)
            if status != 200:
                self.error("GET", status, body)
                self.stop.wait(0.1)
                continue
            if "query" in body or body.get("done"):
                return body
            if not body.get("preparing"):
                self.problem(f"{s.id}: unexpected GET body {body}")
                return None
            with self.lock:
                self.count["preparing"] += 1
            since_preparing = since_preparing or time.perf_counter()
            if time.perf_counter() - since_preparing > STUCK_S:
                self.problem(f"{s.id}: preparing for {STUCK_S:.0f} s after {len(s.acked)} answers")
                s.stuck = True
                return None
            wait = min(POLL_MAX_MS, max(POLL_MIN_MS, int(body.get("retry_after_ms") or 1000)))
            self.stop.wait(wait / 1000)
        return None

    def post(self, s: Sim, client: Client, query: str, answer: str, key: str) -> dict | None:
        """POST one answer; the 200 body, or None (an error, counted)."""
        try:
            status, body, ms = client.call("POST", "/api/answer", {"query": query, "answer": answer})
        except NO_REPLY as err:
            self.error("POST", type(err).__name__, err)
            with self.lock:
                self.count["no_reply"] += 1
            return None
        self.note(key, ms)
        if status != 200 or body.get("stored") is not True:
            self.error("POST", status, body)
            if status in (404, 409):
                self.problem(f"{s.id}: POST {query}={answer} -> {status} {body}")
            return None
        return body

    def participant(self, s: Sim, port: int) -> None:
        client = Client(port, s.token, self.fresh)
        since, kind = time.perf_counter(), "ready_first"
        try:
            while not self.stop.is_set():
                body = self.get(s, client)
                if body is None:
                    return
                self.note(kind, 1000 * (time.perf_counter() - since))
                if body.get("answered") != len(s.acked):
                    self.problem(
                        f"{s.id}: GET says {body.get('answered')} answered, {len(s.acked)} acknowledged"
                    )
                if body.get("done"):
                    if len(s.acked) != self.total:
                        self.problem(f"{s.id}: done after {len(s.acked)} of {self.total} answers")
                    s.done = True
                    return
                query, n = body["query"], len(s.acked)
                if query in s.acked:
                    self.problem(f"{s.id}: asked {query} again after it was acknowledged")
                    return
                if s.reload_at == n and not s.reloads:  # reload the page while thinking
                    self.think(s)
                    again = self.get(s, Client(port, s.token, self.fresh))
                    if again is None:
                        return
                    same = again.get("query") == query
                    s.reloads.append(same)
                    if not same:
                        self.problem(f"{s.id}: a reload showed {again} instead of the pending {query}")
                self.think(s)
                if self.stop.is_set():
                    return
                answer = answer_for(query)
                ack = self.post(s, client, query, answer, "post")
                if ack is None:
                    self.stop.wait(0.1)
                    continue  # the next GET shows the same query, or the next one if it was stored
                if ack.get("duplicate") or ack.get("query") != query or ack.get("answered") != n + 1:
                    self.problem(f"{s.id}: the ack of {query}={answer} is {ack} after {n} answers")
                s.acked[query] = answer
                if n in s.retry_at:  # the first reply "was lost": the same POST again
                    with self.lock:
                        self.count["duplicate_posts"] += 1
                    dup = self.post(s, client, query, answer, "dup_post")
                    if dup is not None and dup.get("duplicate") is True and dup.get("answered") == n + 1:
                        with self.lock:
                            self.count["duplicate_acks_ok"] += 1
                    else:
                        self.problem(f"{s.id}: the repeated POST of {query} got {dup}")
                since = time.perf_counter()
                if n + 1 == self.total:
                    kind = "ready_done"  # until the GET says done
                else:
                    kind = "ready_batch" if (n + 1) % self.batch_size == 0 else "ready_any"
        except Exception as err:  # a harness bug: report it rather than hang
            self.problem(f"participant {s.id} crashed: {type(err).__name__}: {err}")
        finally:
            client.close()

    def run(self) -> dict:
        threads: list[threading.Thread] = []
        monitor = None
        cpu0 = client0 = None
        try:
            ready_s = self.server.start()
            pid, port = self.server.proc.pid, self.server.port
            threads = [
                threading.Thread(target=self.participant, args=(s, port), daemon=True) for s in self.sims
            ]
            cpu0, client0 = cpu_seconds(pid), time.process_time()
            worker0, load0 = tree_cpu_seconds(pid), load_average()
            monitor = CpuMonitor(pid)
            monitor.start()
            start = time.perf_counter()
            deadline = start + self.duration_s
            for t in threads:
                t.start()
            for t in threads:
                t.join(timeout=max(0.0, deadline - time.perf_counter()))
            truncated = any(t.is_alive() for t in threads)
            self.stop.set()
            for t in threads:
                t.join(timeout=max(0.0, deadline + 2 * REQUEST_TIMEOUT + 5 - time.perf_counter()))
            wall = time.perf_counter() - start
            if any(t.is_alive() for t in threads):
                self.problem("a participant thread did not stop")
            cpu1, client1 = cpu_seconds(pid), time.process_time()
            worker1, load1 = tree_cpu_seconds(pid), load_average()
            monitor.halt.set()
            if self.server.proc.poll() is not None:
                self.problem(f"the server exited with {self.server.proc.returncode} during the run")
            self.server.kill(signal.SIGTERM)
        finally:
            self.stop.set()
            if monitor is not None:
                monitor.halt.set()
            self.server.kill()
        db = check_database(self.study / "study.sqlite", self.sims)
        for message in db["problems"]:
            self.problem(f"database: {message}")
        failures = (
            self.server.log_path.read_text().count("the next batch of")
            if self.server.log_path.exists()
            else 0
        )
        if failures:
            self.problem(f"{failures} batch computations failed (see {self.server.log_path})")
        acked = sum(len(s.acked) for s in self.sims)
        cpu = None if cpu0 is None or cpu1 is None else cpu1 - cpu0
        ready = {"after_batch": figures(self.lat["ready_batch"]),
                 "after_any_post": figures(self.lat["ready_batch"] + self.lat["ready_any"]),
                 "first": figures(self.lat["ready_first"])}  # fmt: skip
        post = figures(self.lat["post"])
        reloads = [r for s in self.sims for r in s.reloads]
        out = {
            "mode": self.mode,
            "participants": len(self.sims),
            "participants_done": sum(s.done for s in self.sims),
            "participants_stuck": sum(s.stuck for s in self.sims),
            "truncated_by_duration": truncated,
            "wall_s": round(wall, 2),
            "server_ready_s": round(ready_s, 2),
            "answers_acknowledged": acked,
            "answers_in_db": db["answers"],
            "answers_lost": db["lost"],
            "duplicates_stored": db["duplicates"],
            "throughput_answers_per_s": round(acked / wall, 2) if wall > 0 else None,
            "post_answer_ms": post,
            "duplicate_post_ms": figures(self.lat["dup_post"]),
            "next_query_ready_ms": ready,
            "get_query_ms": figures(self.lat["get"]),
            "preparing_replies": self.count["preparing"],
            "duplicate_posts": self.count["duplicate_posts"],
            "duplicate_acks_ok": self.count["duplicate_acks_ok"],
            "reloads": len(reloads),
            "reloads_same_query": sum(reloads),
            "errors": sum(self.errors.values()),
            "errors_by_kind": dict(self.errors),
            "batch_failures": failures,
            "server_cpu_s": None if cpu is None else round(cpu, 2),
            "server_cpu_pct_of_core": None if cpu is None else round(100 * cpu / wall, 1),
            "server_cpu_peak_pct_1s": round(monitor.peak, 1),
            "worker_cpu_s": round(worker1 - worker0, 2),
            "client_cpu_s": round(client1 - client0, 2),
            "load_average_start": load0,
            "load_average_end": load1,
        }
        if self.mode == "human":
            p99 = lambda f: f["p99"] is not None and f["p99"] < GOAL_READY_P99_MS  # noqa: E731
            out["goals"] = {
                "post_answer_p99_lt_200ms": post["p99"] is not None and post["p99"] < GOAL_POST_P99_MS,
                "next_query_ready_p99_lt_1s": p99(ready["after_batch"]) and p99(ready["after_any_post"]),
            }
        if self.mode == "fast" and out["participants_done"] != len(self.sims):
            self.problem(f"{len(self.sims) - out['participants_done']} fast participants did not finish")
        out["problems"] = list(self.problems)
        out["ok"] = not self.problems
        return out


# ---- the database check ----------------------------------------------------------------------
def check_database(path: Path, sims: list[Sim]) -> dict:
    """With the server stopped: every acknowledged answer stored unchanged, none stored twice."""
    problems: list[str] = []
    db = sqlite3.connect(path, timeout=30)
    try:
        total, distinct = db.execute("SELECT COUNT(*), COUNT(DISTINCT query) FROM answers").fetchone()
        integrity = db.execute("PRAGMA integrity_check").fetchone()[0]
        if integrity != "ok":
            problems.append(f"integrity_check: {integrity}")
        lost = 0
        for s in sims:
            stored = dict(
                db.execute("SELECT query, answer FROM answers WHERE participant = ?", (s.id,)).fetchall()
            )
            for query, answer in s.acked.items():
                if stored.get(query) != answer:
                    lost += 1
                    problems.append(f"{s.id}: acknowledged {query}={answer!r}, stored {stored.get(query)!r}")
            extra = set(stored) - set(s.acked)
            if len(extra) > 1:  # at most one POST cut off by the run's end
                problems.append(f"{s.id}: {len(extra)} answers stored but never acknowledged")
    finally:
        db.close()
    if total != distinct:
        problems.append(f"{total - distinct} queries answered more than once")
    acked = sum(len(s.acked) for s in sims)
    if total < acked:
        problems.append(f"{total} answers stored, {acked} acknowledged")
    return {"problems": problems, "answers": total, "duplicates": total - distinct, "lost": lost}


# ---- studies ---------------------------------------------------------------------------------
def make_pool(root: Path, trajectories: int, size: int | None, seed: int) -> Path:
    """All pairs of ``trajectories`` Driver trajectories, or ``size`` independent pairs."""
    pool = root / "pool"
    extra = (
        ["--size", str(size), "--workers", str(os.cpu_count() or 1)]
        if size
        else ["--pairs-from", str(trajectories)]
    )
    cli("pool", "--task", "driver", *extra, "--seed", str(seed), "--out", str(pool))
    return pool


def make_study(directory: Path, pool: Path, queries: int, batch_size: int, samples: int, seed: int) -> Path:
    cli(
        "study", "create", str(directory), "--task", "driver", "--pool", str(pool),
        "--queries", str(queries), "--batch-size", str(batch_size), "--no-clips",
        "--samples", str(samples), "--seed", str(seed), "--quiet",
    )  # fmt: skip
    return directory


def run_config(workdir: Path, pool: Path, participants: int, mode: str, queries: int, batch_size: int,
               samples: int, seed: int, think_ms: float = 3000, duration_s: float | None = None,
               retry_fraction: float = 0.1, reload_fraction: float = 0.1,
               fresh: bool = False, start_command=None) -> dict:  # fmt: skip
    """One configuration in a fresh study under ``workdir``: its JSON-ready figures.

    ``start_command`` starts the server (``study_crash.Server``'s; default a new interpreter).
    """
    duration = duration_s if duration_s is not None else (60.0 if mode == "human" else 300.0)
    study = make_study(workdir / f"study_{mode}_{participants}", pool, queries, batch_size, samples, seed)
    load = Load(study, workdir, participants, mode, batch_size, think_ms, duration, seed,
                retry_fraction=retry_fraction, reload_fraction=reload_fraction, fresh=fresh,
                start_command=start_command)  # fmt: skip
    round_log = workdir / f"rounds_{mode}_{participants}.jsonl"
    round_log.unlink(missing_ok=True)
    before = os.environ.get(ROUND_LOG_ENV)
    os.environ[ROUND_LOG_ENV] = str(round_log)  # the server's round worker inherits it
    try:
        out = load.run()
    finally:
        if before is None:
            os.environ.pop(ROUND_LOG_ENV, None)
        else:
            os.environ[ROUND_LOG_ENV] = before
    out["rounds"] = round_figures(round_log)
    config = {"queries": queries, "batch_size": batch_size, "samples": samples, "seed": seed,
              "think_ms": think_ms if mode == "human" else 0, "duration_cap_s": duration,
              "connections": "fresh" if fresh else "keep-alive"}  # fmt: skip
    return {**{"mode": mode, "participants": participants}, **config, **out}


def round_figures(path: Path) -> dict:
    """The round worker's rounds (its ``ROUND_LOG_ENV`` lines): sizes, seconds, where they went.

    ``first_s`` is the first round (every participant's first batch, learners built);
    ``seconds`` and ``participants`` are over the later ones, ``per_participant_ms`` their
    seconds over their participants, and ``phases_s`` the later rounds' seconds summed by part
    (``prepare``: reading the answers and telling the learners; ``ask``: choosing the batches,
    on Ray ``send`` + ``wait`` + ``load``, the shards' own ``shard_*`` parts within ``wait``;
    ``store``: the batches and checkpoints written).
    """
    try:
        rounds = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except OSError:
        return {"count": 0}
    if not rounds:
        return {"count": 0}
    later = rounds[1:]
    sizes = [r["participants"] for r in later]
    parts = sorted({k for r in later for k, v in r.items() if isinstance(v, float)} - {"at", "seconds"})
    return {
        "count": len(rounds),
        "first_s": rounds[0]["seconds"],
        "first_participants": rounds[0]["participants"],
        "seconds": figures([r["seconds"] for r in later]),
        "participants": figures([float(n) for n in sizes]),
        "per_participant_ms": round(1000 * sum(r["seconds"] for r in later) / max(1, sum(sizes)), 2),
        "phases_s": {k: round(sum(r.get(k, 0.0) for r in later), 2) for k in parts},
    }


def summarise(results: list[dict], wall: float) -> dict:
    goals = {f"human P={r['participants']}": r["goals"] for r in results if "goals" in r}
    return {
        "summary": True,
        "configurations": len(results),
        "wall_s": round(wall, 1),
        "answers_acknowledged": sum(r["answers_acknowledged"] for r in results),
        "answers_lost": sum(r["answers_lost"] for r in results),
        "duplicates_stored": sum(r["duplicates_stored"] for r in results),
        "errors": sum(r["errors"] for r in results),
        "goals": goals,
        "goals_met": all(all(g.values()) for g in goals.values()) if goals else None,
        "problems": sum(len(r["problems"]) for r in results),
        "ok": all(r["ok"] for r in results),
    }


class RayHead:
    """A Ray head of our own on 127.0.0.1 for the run (``ray start --head --block``).

    It runs in a session of its own and is stopped by signalling that session's processes
    only (``ray stop`` would stop every Ray of this user).
    """

    def __init__(self, cpus: int, nice: int = 5):
        import socket
        import subprocess

        def free_port() -> int:
            with socket.socket() as sock:
                sock.bind((HOST, 0))
                return sock.getsockname()[1]

        exe = Path(sys.executable).with_name("ray")
        if not exe.exists():
            raise SystemExit(f"--ray-head needs the ray command beside python ({exe}): install the ray extra")
        self.temp = tempfile.mkdtemp(prefix="tpray", dir="/tmp")  # short: Ray's socket paths have a limit
        port = free_port()
        ports = {p: free_port() for p in ("ray-client-server", "dashboard", "dashboard-agent-listen")}
        self.address = f"{HOST}:{port}"
        self.log_path = Path(self.temp) / "start.log"
        with open(self.log_path, "w") as out:
            self.proc = subprocess.Popen(
                [str(exe), "start", "--head", "--block", f"--node-ip-address={HOST}", f"--port={port}",
                 f"--num-cpus={cpus}", "--include-dashboard=false", "--disable-usage-stats",
                 f"--temp-dir={self.temp}", "--object-store-memory=200000000",
                 *(f"--{p}-port={n}" for p, n in ports.items())],
                env=dict(os.environ, RAY_USAGE_STATS_ENABLED="0"),
                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                preexec_fn=lambda: os.nice(nice),  # its workers as the round worker: requests first
            )  # fmt: skip
        deadline = time.monotonic() + 120
        while not (Path(self.temp) / "ray_current_cluster").exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise SystemExit("ray start --head did not come up:\n" + self.log_path.read_text()[-3000:])
            time.sleep(0.2)
        log(f"Ray head at {self.address} ({cpus} CPUs, nice +{nice})")

    def tasks_ran(self) -> bool:
        """Whether the head's workers have run the rounds' shards (``RoundShard`` actors) so far."""
        logs = Path(self.temp).glob("session_latest/logs/worker-*")
        return any(":actor_name:RoundShard" in p.read_text(errors="replace") for p in logs)

    def stop(self) -> None:
        import shutil
        import subprocess

        self.proc.send_signal(signal.SIGTERM)  # --block: it stops what it started
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for stat in Path("/proc").glob("[0-9]*/stat"):  # anything left of that session
            try:
                if int(stat.read_text().rsplit(")", 1)[1].split()[3]) == self.proc.pid:
                    os.kill(int(stat.parent.name), signal.SIGKILL)
            except (OSError, ValueError, IndexError):
                continue
        shutil.rmtree(self.temp, ignore_errors=True)


def serve_with(extra: list[str]) -> None:
    """Start every server of this run with ``extra`` after ``study serve DIR --port 0``."""
    import study_crash

    code = f"import sys; from torchpref.cli import main; sys.exit(main(sys.argv[1:] + {extra!r}))"
    study_crash.CLI = [sys.executable, "-c", code]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--participants", default="1,10,50,100,200", help="comma-separated P values")
    parser.add_argument("--mode", choices=["human", "fast", "both"], default="both")
    parser.add_argument("--queries", type=int, default=30, help="N per participant")
    parser.add_argument("--batch-size", type=int, default=10, help="b")
    parser.add_argument("--think-ms", type=float, default=3000, help="human pace: mean think time per answer")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="cap per configuration (default 60 s human, 300 s fast)")  # fmt: skip
    parser.add_argument("--samples", type=int, default=1000, help="M posterior samples")
    parser.add_argument("--pool-trajectories", type=int, default=100, help="pool of all pairs of these")
    parser.add_argument("--pool-size", type=int, default=None, help="K independent pairs instead")
    parser.add_argument("--retry-fraction", type=float, default=0.1, help="participants who POST twice")
    parser.add_argument("--reload-fraction", type=float, default=0.1, help="participants who reload once")
    parser.add_argument("--fresh-connections", action="store_true", help="one connection per request")
    parser.add_argument("--serve-args", default="",
                        help='more arguments of torchpref study serve, e.g. "--rounds thread" or '
                        '"--ray-address 127.0.0.1:6379"')  # fmt: skip
    parser.add_argument("--ray-head", action="store_true",
                        help="start a Ray head on 127.0.0.1 and serve with --ray-address at it")  # fmt: skip
    parser.add_argument("--ray-cpus", type=int, default=os.cpu_count() or 1,
                        help="CPUs of that head (default: this machine's)")  # fmt: skip
    parser.add_argument("--ray-nice", type=int, default=5,
                        help="its processes' nice increment (default 5, the round worker's)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", default=None, help="keep the studies here (default: a temporary folder)")
    parser.add_argument("--out", default=None, help="also write every line as one JSON document here")
    args = parser.parse_args(argv)
    serve_args = args.serve_args.split()
    if args.ray_head and "--ray-address" in serve_args:
        parser.error("--ray-head starts its own cluster: leave --ray-address out of --serve-args")
    counts = [int(p) for p in args.participants.split(",") if p.strip()]
    modes = ["human", "fast"] if args.mode == "both" else [args.mode]
    start = time.perf_counter()
    results = []
    head = RayHead(args.ray_cpus, args.ray_nice) if args.ray_head else None
    if head is not None:
        serve_args += ["--ray-address", head.address]
    if serve_args:
        serve_with(serve_args)
    with contextlib.ExitStack() as stack, tempfile.TemporaryDirectory(prefix="study_load_") as tmp:
        if head is not None:
            stack.callback(head.stop)
        workdir = Path(args.workdir) if args.workdir else Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        pool = make_pool(workdir, args.pool_trajectories, args.pool_size, args.seed)
        for mode in modes:
            for p in counts:
                log(f"{mode} P={p} ...")
                r = run_config(
                    workdir, pool, p, mode, args.queries, args.batch_size, args.samples, args.seed,
                    think_ms=args.think_ms, duration_s=args.duration_s,
                    retry_fraction=args.retry_fraction, reload_fraction=args.reload_fraction,
                    fresh=args.fresh_connections,
                )  # fmt: skip
                if head is not None:
                    r["ray_address"] = head.address
                    r["ray_tasks_ran"] = head.tasks_ran()
                results.append(r)
                print(json.dumps(r), flush=True)
    summary = summarise(results, time.perf_counter() - start)
    print(json.dumps(summary), flush=True)
    if args.out:
        Path(args.out).write_text(
            json.dumps({"command": sys.argv, "results": results, "summary": summary}, indent=1)
        )
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
