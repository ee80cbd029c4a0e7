"""The study database: SQLite, where the answer log is the truth.

Every connection runs in WAL mode with ``synchronous=FULL`` (a per-connection setting, so it
is set on each) and a busy timeout; transactions are explicit (``isolation_level=None`` and
``BEGIN IMMEDIATE``), so SQLite lets one writer in at a time and every answer is committed,
and on disk, before the server replies. WAL needs a local filesystem: do not put a study on
a network share.

Writers queue rather than poll: every write transaction first takes an exclusive ``flock`` on
``study.sqlite-lock`` (:data:`LOCK_SUFFIX`), which the kernel hands to the next writer of any
process the moment it is released (SQLite's busy timeout sleeps between attempts instead, up
to 100 ms at a time, and under a stream of short writes let some writers wait for seconds).
Within one process, answers and other small writes go through :meth:`Store.submit`: one
thread commits those queued meanwhile in one transaction (a group commit), so answers arriving
together share one sync to disk and each is acknowledged only once it is committed.

Tables (schema version :data:`SCHEMA_VERSION`):

- ``meta``: the schema version, the configuration (JSON), the admin token's hash and what
  the round worker last published (:data:`ROUND_STATE`);
- ``participants``: id, number, name, the token's SHA-256, seed, revocation time;
- ``trajectories``: each pool trajectory's clip id (the SHA-256 of its WebM file);
- ``queries``: every query handed out, with its opaque id, the participant, its place in the
  participant's sequence, the pool index, which side was shown left, when it was shown, and
  for a planted repeat the query it repeats (``learner_id`` -1: never told to the learner);
- ``answers``: append-only (triggers refuse updates and deletes), one per query;
- ``checkpoints``: each participant's learner state after each batch was chosen.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import fcntl
import hashlib
import json
import math
import os
import secrets
import sqlite3
import threading
import time
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import StudyError

SCHEMA_VERSION = 3
BUSY_TIMEOUT_MS = 30_000
DATABASE = "study.sqlite"
ROUND_STATE = "round_state"  # the meta key under which the round worker publishes its state
COMMITTER_IDLE_S = 2.0  # a process's committing thread ends after this long without a write
LOCK_SUFFIX = "-lock"  # beside the database: the file whose flock queues its writers (Store._writer)

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE participants (
    id TEXT PRIMARY KEY,
    number INTEGER NOT NULL UNIQUE,
    name TEXT,
    token_hash TEXT NOT NULL UNIQUE,
    seed INTEGER NOT NULL,
    created_at REAL NOT NULL,
    revoked_at REAL
);
CREATE TABLE trajectories (id INTEGER PRIMARY KEY, clip TEXT);
CREATE TABLE queries (
    id TEXT PRIMARY KEY,
    participant TEXT NOT NULL REFERENCES participants(id),
    seq INTEGER NOT NULL,
    batch INTEGER NOT NULL,
    learner_id INTEGER NOT NULL,
    pool_index INTEGER NOT NULL,
    left_side INTEGER NOT NULL CHECK (left_side IN (0, 1)),
    created_at REAL NOT NULL,
    shown_at REAL,
    repeat_of TEXT REFERENCES queries(id),
    UNIQUE (participant, seq)
);
CREATE TABLE answers (
    query TEXT PRIMARY KEY REFERENCES queries(id),
    participant TEXT NOT NULL REFERENCES participants(id),
    answer TEXT NOT NULL CHECK (answer IN ('left', 'right', 'same')),
    outcome INTEGER NOT NULL CHECK (outcome IN (-1, 0, 1)),
    answered_at REAL NOT NULL
);
CREATE INDEX answers_by_participant ON answers (participant);
CREATE TRIGGER answers_append_only_update BEFORE UPDATE ON answers
    BEGIN SELECT RAISE(ABORT, 'answers are append-only'); END;
CREATE TRIGGER answers_append_only_delete BEFORE DELETE ON answers
    BEGIN SELECT RAISE(ABORT, 'answers are append-only'); END;
CREATE TABLE checkpoints (
    participant TEXT NOT NULL REFERENCES participants(id),
    batch INTEGER NOT NULL,
    answered INTEGER NOT NULL,
    meta TEXT NOT NULL,
    tensors BLOB NOT NULL,
    created_at REAL NOT NULL,
    PRIMARY KEY (participant, batch)
);
"""

# Each entry upgrades a database from the version it is keyed by to the next one.
MIGRATIONS: dict[int, tuple[str, ...]] = {
    # version 2 records when each query was first shown, for answer times
    1: ("ALTER TABLE queries ADD COLUMN shown_at REAL",),
    # version 3 plants repeated queries, to measure consistency
    2: ("ALTER TABLE queries ADD COLUMN repeat_of TEXT REFERENCES queries(id)",),
}


def hash_token(token: str) -> str:
    """The SHA-256 hex digest under which a token is stored (tokens themselves never are)."""
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    """A fresh secret token: 256 bits from :mod:`secrets`, URL-safe."""
    return secrets.token_urlsafe(32)


@dataclass(frozen=True)
class Participant:
    """A row of ``participants``."""

    id: str
    number: int
    name: str | None
    seed: int
    created_at: float
    revoked_at: float | None

    @property
    def revoked(self) -> bool:
        """Whether the participant's token was revoked."""
        return self.revoked_at is not None


@dataclass(frozen=True)
class Query:
    """A row of ``queries`` with its answer, if any."""

    id: str
    participant: str
    seq: int
    batch: int
    learner_id: int
    pool_index: int
    left_side: int
    created_at: float
    shown_at: float | None
    repeat_of: str | None = None
    answer: str | None = None
    outcome: int | None = None
    answered_at: float | None = None


@dataclass(frozen=True)
class Stored:
    """What recording an answer did: ``duplicate`` when the same answer was already stored."""

    query: Query
    duplicate: bool
    answered: int


class AnswerConflict(StudyError):
    """A different answer to a query that is already answered (the first answer is kept)."""


class StaleBatch(StudyError):
    """A batch chosen for a participant whose queries changed meanwhile (nothing is stored)."""


class Revoked(StudyError, PermissionError):
    """An answer from a participant whose token was revoked (nothing is stored)."""


class UnknownQuery(StudyError, KeyError):
    """A query id that this participant was never given."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown query"


_QUERY_COLUMNS = (
    "q.id, q.participant, q.seq, q.batch, q.learner_id, q.pool_index, q.left_side, q.created_at, "
    "q.shown_at, q.repeat_of, a.answer, a.outcome, a.answered_at"
)


def outcome_of(answer: str, left_side: int) -> int:
    """The answer in the pool's orientation: ``+1`` for A, ``-1`` for B, ``0`` for the same.

    ``left_side`` is 0 when A was shown on the left, 1 when B was.

    >>> outcome_of("left", 0), outcome_of("left", 1), outcome_of("same", 1)
    (1, -1, 0)
    """
    if answer == "same":
        return 0
    a_chosen = (answer == "left") == (left_side == 0)
    return 1 if a_chosen else -1


class Store:
    """The study database at ``path``; one SQLite connection per thread.

    Opening an existing database runs ``PRAGMA quick_check`` (a damaged one is refused in one
    line naming the damaged table); rows read back are checked against the schema's values
    (an answer that is none of ``left``, ``right``, ``same``, an outcome that disagrees with
    the side shown), since a damaged file does not enforce its ``CHECK`` constraints.

    Args:
        path: the database file (``DIR/study.sqlite``).
        create: make a new database, readable by its owner only (0600; refused if one
            exists); otherwise open an existing one and migrate it to :data:`SCHEMA_VERSION`.
        readonly: open it read-only (nothing is written, not even a migration), so that a
            study on a read-only disk or in a read-only folder can be inspected.
    """

    def __init__(self, path: str | Path, create: bool = False, readonly: bool = False):
        self.path = Path(path)
        self.readonly = readonly and not create
        if create and self.path.exists():
            raise StudyError(f"a study database already exists at {self.path}")
        if not create and not self.path.is_file():
            raise StudyError(f"no study at {self.path.parent} (no {self.path.name}); create one first")
        self._local = threading.local()
        self._queued = threading.Condition()  # guards the three below (group commits, :meth:`submit`)
        self._queue: list[_Write] = []  # writes waiting for the next group commit
        self._committing = False  # whether this process's committing thread runs
        self._queue_pid = os.getpid()  # the process the queue belongs to (a fork starts its own)
        if create:
            os.close(os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))  # WAL files follow
            version = f"INSERT INTO meta VALUES ('schema_version', '{SCHEMA_VERSION}');"
            self.connection().executescript("BEGIN IMMEDIATE;" + _SCHEMA + version + "COMMIT;")
            return
        problem = self.check(quick=True)
        if problem is not None:
            raise StudyError(
                f"{self.path} is damaged ({problem}); restore it from a backup "
                f"(torchpref study status {self.path.parent} --check lists every problem)"
            )
        if self.readonly:
            version = self.schema_version()
            if version != SCHEMA_VERSION:
                raise StudyError(
                    f"{self.path} has schema {version}, not {SCHEMA_VERSION}; open it once writable "
                    "(torchpref study status) to upgrade it, or use the torchpref that wrote it"
                )
        else:
            self._migrate()

    # ---- connections and transactions ---------------------------------------------------
    def connection(self) -> sqlite3.Connection:
        """This thread's connection (WAL, ``synchronous=FULL``, busy timeout, foreign keys)."""
        db = getattr(self._local, "db", None)
        if db is None:
            try:
                db = self._connect()
            except sqlite3.DatabaseError as err:
                raise self._damaged(err) from err
            self._local.db = db
        return db

    def _connect(self) -> sqlite3.Connection:
        if self.readonly:
            # a folder we cannot write holds no -wal or -shm we could make: open it immutable
            writable = os.access(self.path.parent, os.W_OK) and os.access(self.path, os.W_OK)
            mode = "ro" if writable else "ro&immutable=1"
            uri = f"file:{urllib.parse.quote(str(self.path.resolve()))}?mode={mode}"
            db = sqlite3.connect(uri, uri=True, isolation_level=None, timeout=BUSY_TIMEOUT_MS / 1000)
            db.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
            db.execute("PRAGMA query_only = ON")
            return db
        db = sqlite3.connect(self.path, isolation_level=None, timeout=BUSY_TIMEOUT_MS / 1000)
        db.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        mode = db.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if mode.lower() != "wal":
            raise StudyError(f"{self.path}: SQLite refused WAL mode ({mode}); use a local filesystem")
        db.execute("PRAGMA synchronous = FULL")
        db.execute("PRAGMA foreign_keys = ON")
        return db

    def _damaged(self, err: Exception) -> StudyError:
        """The one-line error for SQLite's word that the file is damaged (or not a database)."""
        if isinstance(err, sqlite3.OperationalError) and "readonly" in str(err):
            return StudyError(
                f"{self.path} is read-only ({err}); commands that only read a study (status, export, "
                "report) work on it"
            )
        if "not a database" in str(err):
            return StudyError(f"{self.path} is not a readable study database ({err})")
        return StudyError(
            f"{self.path} is damaged ({err}); restore it from a backup "
            f"(torchpref study status {self.path.parent} --check lists every problem)"
        )

    @contextlib.contextmanager
    def transaction(self, synced: bool = True) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` (``ROLLBACK`` on an exception).

        Args:
            synced: commit to disk before returning (``synchronous=FULL``). False for what may
                be lost with the machine's power (when a query was shown, the round worker's
                state): the commit then waits for no sync of its own (``synchronous=NORMAL``
                for this transaction; the next synced commit syncs it too).
        """
        if self.readonly:
            raise StudyError(f"{self.path} was opened read-only; nothing can be written to it")
        db = self.connection()
        if not synced:
            db.execute("PRAGMA synchronous = NORMAL")
            try:
                with self.transaction() as inner:
                    yield inner
            finally:
                db.execute("PRAGMA synchronous = FULL")
            return
        with self._writer():
            try:
                db.execute("BEGIN IMMEDIATE")
            except sqlite3.DatabaseError as err:
                raise self._damaged(err) from err
            try:
                yield db
            except BaseException as err:
                with contextlib.suppress(sqlite3.Error):
                    db.execute("ROLLBACK")
                if _is_damage(err):
                    raise self._damaged(err) from err
                raise
            try:
                db.execute("COMMIT")
            except sqlite3.DatabaseError as err:
                raise self._damaged(err) from err

    def submit(self, op, synced: bool = True) -> concurrent.futures.Future:
        """Queue the write ``op(db)`` for this process's next group commit; its future.

        One thread of the process (started when a write is queued, ended after
        :data:`COMMITTER_IDLE_S` without one) commits the writes queued meanwhile together, in
        the order they were queued: one ``BEGIN IMMEDIATE``, the writes, one ``COMMIT``, so the
        answers of many participants share one sync to disk. A write that raises has its
        exception set on its future and the others are kept, so ``op`` must leave nothing
        written when it raises: it raises before it writes, or its one write is its last
        statement (SQLite undoes a failed statement alone). Each statement of ``op`` waits for
        this process's interpreter lock again while the transaction holds the database's write
        lock, so an ``op`` is a few statements. The future is done only after that ``COMMIT``
        (on disk when any write of the group is ``synced``); a write that was queued before
        another is committed no later than it.

        Args:
            op (Callable[[sqlite3.Connection], T]): the write; it runs in the committing
                thread, on that thread's connection, and touches nothing but ``db``.
            synced: whether the write must be on disk when its future is done (see
                :meth:`transaction`).

        Returns:
            concurrent.futures.Future[T]: what ``op`` returned, or raised (or the commit's error).
        """
        if self.readonly:
            raise StudyError(f"{self.path} was opened read-only; nothing can be written to it")
        write = _Write(op, synced)
        with self._queued:
            if self._queue_pid != os.getpid():  # a forked child: the parent's queue and thread are not here
                self._queue, self._committing, self._queue_pid = [], False, os.getpid()
            self._queue.append(write)
            if self._committing:
                self._queued.notify()
            else:
                self._committing = True
                threading.Thread(target=self._commit_loop, name="torchpref-commits", daemon=True).start()
        return write.future

    def _commit_loop(self) -> None:
        try:
            while True:
                with self._queued:
                    if not self._queue:
                        self._queued.wait(COMMITTER_IDLE_S)
                    if not self._queue:
                        self._committing = False
                        return
                    group, self._queue = self._queue, []
                self._commit_group(group)
        finally:
            self.close()  # this thread's connection and lock file
            with self._queued:
                if self._committing and self._queue_pid == os.getpid():  # ended by an error: go on
                    threading.Thread(target=self._commit_loop, name="torchpref-commits", daemon=True).start()

    def _commit_group(self, group: list[_Write]) -> None:
        group = [w for w in group if w.future.set_running_or_notify_cancel()]  # cancelled: not written
        if not group:
            return
        try:
            with self.transaction(synced=any(w.synced for w in group)) as db:
                for write in group:
                    try:
                        write.result = write.op(db)
                    except Exception as err:
                        if _is_damage(err):
                            raise  # the file, not this write: the transaction names it
                        write.error = err
        except BaseException as err:  # the transaction failed: none of the group was stored
            failed = err if isinstance(err, Exception) else StudyError(f"the commit failed ({err!r})")
            for write in group:
                write.future.set_exception(failed)
            if not isinstance(err, Exception):
                raise
            return
        for write in group:
            if write.error is not None:
                write.future.set_exception(write.error)
            else:
                write.future.set_result(write.result)

    @contextlib.contextmanager
    def _writer(self) -> Iterator[None]:
        """Hold the writers' lock (:data:`LOCK_SUFFIX`) while inside: writers queue in the kernel.

        SQLite's own wait for its write lock (the busy timeout) sleeps between attempts, up to
        100 ms at a time, and lets a newcomer in before a writer that has waited long: under a
        stream of short writes from several threads and processes a few writers waited for
        seconds. This ``flock`` is taken before ``BEGIN IMMEDIATE`` by every writer of this
        class, and the kernel wakes a waiter the moment it is released, so a writer waits only
        for the transactions ahead of it. It is a queue, not the guarantee: SQLite's lock still
        keeps one writer at a time (and the busy timeout still covers a writer outside this
        class). It is released with its process, however that ends.
        """
        local = self._local
        if getattr(local, "writing", False):  # nested in this thread's own transaction
            yield
            return
        lock = getattr(local, "lock", None)
        if lock is None or local.lock_pid != os.getpid():  # a forked child opens its own
            lock = open(  # noqa: SIM115 (kept open for the thread's transactions; closed with it)
                str(self.path) + LOCK_SUFFIX, "ab", buffering=0,
                opener=lambda path, flags: os.open(path, flags | os.O_CLOEXEC, 0o600),
            )  # fmt: skip
            local.lock, local.lock_pid = lock, os.getpid()
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        local.writing = True
        try:
            yield
        finally:
            local.writing = False
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)

    def read(self, sql: str, params: tuple = ()) -> list[tuple]:
        """Rows of one read-only statement (its own snapshot)."""
        try:
            return self.connection().execute(sql, params).fetchall()
        except sqlite3.DatabaseError as err:
            if _is_damage(err):
                raise self._damaged(err) from err
            raise

    def full_counts(self, table: str) -> dict[str, int]:
        """Rows per participant of ``table`` (``"answers"`` or ``"queries"``), read without its indexes.

        What an index says can be checked against it (a damaged index counts otherwise).
        """
        if table not in ("answers", "queries"):
            raise ValueError(f"full_counts counts answers or queries, not {table!r}")
        return dict(self.read(f"SELECT participant, COUNT(*) FROM {table} NOT INDEXED GROUP BY participant"))

    def check(self, quick: bool = False) -> str | None:
        """None for a sound database, else one line naming the damaged table(s) and the first problem.

        Args:
            quick: ``PRAGMA quick_check`` (pages and records, without matching each index to
                its table; fast, run on every open) instead of ``PRAGMA integrity_check``.
        """
        pragma = "quick_check" if quick else "integrity_check"
        db = self.connection()
        try:
            rows = db.execute(f"PRAGMA {pragma}").fetchall()
            verdict = [x for row in rows for x in str(row[0]).splitlines() if not x.startswith("***")]
        except sqlite3.DatabaseError as err:
            if "not a database" in str(err):
                raise self._damaged(err) from err
            verdict = [f"SQLite cannot read it: {err}"]
        if verdict == ["ok"]:
            return None
        try:
            names = [r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        except sqlite3.DatabaseError as err:
            return f"SQLite cannot read it: {err}"
        damaged = []
        for name in names:  # each table on its own (its indexes with it), to name the damaged ones
            try:
                rows = [r[0] for r in db.execute(f'PRAGMA {pragma}("{name}")').fetchall()]
            except sqlite3.DatabaseError:
                rows = ["unreadable"]
            if rows != ["ok"]:
                damaged.append(name)
        where = f"table{'s' * (len(damaged) > 1)} {', '.join(damaged)}" if damaged else "its pages"
        first = verdict[0] if verdict else "no verdict"
        return f"{pragma}: {where}: {first}" + (f" (and {len(verdict) - 1} more)" if len(verdict) > 1 else "")

    def close(self) -> None:
        """Close this thread's connection."""
        db = getattr(self._local, "db", None)
        if db is not None:
            db.close()
            self._local.db = None
        lock = getattr(self._local, "lock", None)
        if lock is not None:
            lock.close()
            self._local.lock = None

    def _migrate(self) -> None:
        try:
            with self.transaction() as db:
                row = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
                version = int(row[0]) if row else 0
                if version > SCHEMA_VERSION:
                    raise StudyError(
                        f"{self.path} was written by a newer torchpref (schema {version}; this one "
                        f"reads up to {SCHEMA_VERSION}); upgrade torchpref"
                    )
                if version < 1:
                    raise StudyError(f"{self.path} is not a torchpref study database")
                while version < SCHEMA_VERSION:
                    for statement in MIGRATIONS[version]:
                        db.execute(statement)
                    version += 1
                db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(version),))
        except sqlite3.DatabaseError as err:
            raise StudyError(f"{self.path} is not a readable study database ({err})") from err

    # ---- meta ------------------------------------------------------------------------------
    def schema_version(self) -> int:
        """The database's schema version."""
        return int(self.read("SELECT value FROM meta WHERE key = 'schema_version'")[0][0])

    def get_meta(self, key: str) -> str | None:
        """A ``meta`` value, or None."""
        rows = self.read("SELECT value FROM meta WHERE key = ?", (key,))
        return rows[0][0] if rows else None

    def set_meta(self, db: sqlite3.Connection, key: str, value: str) -> None:
        """Set a ``meta`` value inside the transaction ``db``."""
        db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    # ---- participants ----------------------------------------------------------------------
    def add_participant(self, name: str | None, seed_of) -> tuple[Participant, str]:
        """A new participant and their token (only its hash is stored).

        Args:
            name: a label for the researcher (never shown to others).
            seed_of (Callable[[int], int]): ``number -> seed`` for the participant's learner.
        """
        token = new_token()
        with self.transaction() as db:
            number = db.execute("SELECT COALESCE(MAX(number), 0) + 1 FROM participants").fetchone()[0]
            pid = f"p{number}-{secrets.token_hex(4)}"
            now = time.time()
            seed = int(seed_of(number))
            db.execute(
                "INSERT INTO participants VALUES (?, ?, ?, ?, ?, ?, NULL)",
                (pid, number, name, hash_token(token), seed, now),
            )
        return Participant(pid, number, name, seed, now, None), token

    def participants(self) -> list[Participant]:
        """Every participant, in the order they were added."""
        rows = self.read(
            "SELECT id, number, name, seed, created_at, revoked_at FROM participants ORDER BY number"
        )
        return [Participant(*row) for row in rows]

    def participant(self, pid: str) -> Participant | None:
        """The participant with id ``pid``, or None."""
        rows = self.read(
            "SELECT id, number, name, seed, created_at, revoked_at FROM participants WHERE id = ?", (pid,)
        )
        return Participant(*rows[0]) if rows else None

    def participant_by_token(self, token: str) -> Participant | None:
        """The participant whose token this is, or None."""
        rows = self.read(
            "SELECT id, number, name, seed, created_at, revoked_at FROM participants WHERE token_hash = ?",
            (hash_token(token),),
        )
        return Participant(*rows[0]) if rows else None

    def revoke(self, pid: str) -> bool:
        """Revoke a participant's token; False when there is no such participant."""
        with self.transaction() as db:
            cur = db.execute(
                "UPDATE participants SET revoked_at = COALESCE(revoked_at, ?) WHERE id = ?",
                (time.time(), pid),
            )
            return cur.rowcount == 1

    # ---- clips -----------------------------------------------------------------------------
    def set_clips(self, clips: dict[int, str]) -> None:
        """Record the clip id of each trajectory id."""
        with self.transaction() as db:
            db.executemany("INSERT OR REPLACE INTO trajectories VALUES (?, ?)", list(clips.items()))

    def clip_of(self, trajectory: int) -> str | None:
        """The clip id of a trajectory, or None when it has none yet."""
        rows = self.read("SELECT clip FROM trajectories WHERE id = ?", (int(trajectory),))
        return rows[0][0] if rows else None

    def has_clip(self, clip: str) -> bool:
        """Whether ``clip`` is the clip id of some trajectory of this study."""
        return bool(self.read("SELECT 1 FROM trajectories WHERE clip = ? LIMIT 1", (clip,)))

    # ---- queries and answers ---------------------------------------------------------------
    def queries(self, pid: str | None = None) -> list[Query]:
        """Every query (of participant ``pid``), with answers, in order."""
        where, params = ("WHERE q.participant = ?", (pid,)) if pid is not None else ("", ())
        rows = self.read(
            f"SELECT {_QUERY_COLUMNS} FROM queries q LEFT JOIN answers a ON a.query = q.id {where} "
            "ORDER BY q.participant, q.seq",
            params,
        )
        return [checked_query(row) for row in rows]

    def current_query(self, pid: str, mark_shown: bool = True, wait: bool = True) -> Query | None:
        """The participant's first unanswered query (marked shown), or None when there is none.

        Args:
            pid: the participant.
            mark_shown: record when the query was first shown (for answer times).
            wait: wait until that mark is committed; False queues it (:meth:`submit`) and returns
                at once (the server's way): it is committed within moments, and before any write
                queued after it, such as this participant's answer.
        """
        rows = self.read(
            f"SELECT {_QUERY_COLUMNS} FROM queries q LEFT JOIN answers a ON a.query = q.id "
            "WHERE q.participant = ? AND a.query IS NULL ORDER BY q.seq LIMIT 1",
            (pid,),
        )
        if not rows:
            return None
        query = checked_query(rows[0])
        if mark_shown and query.shown_at is None:
            now = time.time()
            marked = self.submit(  # a time for the report, not an answer: not synced on its own
                lambda db: db.execute("UPDATE queries SET shown_at = ? WHERE id = ? AND shown_at IS NULL",
                                      (now, query.id)).rowcount,
                synced=False,
            )  # fmt: skip
            if wait:
                marked.result()
        return query

    def progress(self) -> list[tuple[Participant, int, int, float | None]]:
        """Every participant with their answers, queries and last answer time, in one snapshot."""
        rows = self.read(
            "SELECT p.id, p.number, p.name, p.seed, p.created_at, p.revoked_at, "
            "(SELECT COUNT(*) FROM answers a WHERE a.participant = p.id), "
            "(SELECT COUNT(*) FROM queries q WHERE q.participant = p.id), "
            "(SELECT MAX(answered_at) FROM answers a WHERE a.participant = p.id) "
            "FROM participants p ORDER BY p.number"
        )
        return [(Participant(*row[:6]), int(row[6]), int(row[7]), row[8]) for row in rows]

    def counts(self, pid: str) -> tuple[int, int]:
        """``(answered, asked)``: the participant's answers and queries so far."""
        row = self.read(
            "SELECT (SELECT COUNT(*) FROM answers WHERE participant = ?), "
            "(SELECT COUNT(*) FROM queries WHERE participant = ?)",
            (pid, pid),
        )[0]
        return int(row[0]), int(row[1])

    def learning_count(self, pid: str) -> int:
        """The participant's learning queries so far: every query but the planted repeats."""
        sql = "SELECT COUNT(*) FROM queries WHERE participant = ? AND repeat_of IS NULL"
        return int(self.read(sql, (pid,))[0][0])

    def checkpointed_answers(self, pid: str) -> int:
        """Answers the participant's latest learner checkpoint was told (0 without a checkpoint)."""
        told = self.read("SELECT MAX(answered) FROM checkpoints WHERE participant = ?", (pid,))[0][0]
        return int(told or 0)

    def due_participants(self, queries: int) -> list[str]:
        """Participants whose next batch is due, in the order they were added (one snapshot).

        Due: not revoked, every query answered, and fewer than ``queries`` learning queries
        asked, or the latest checkpoint told fewer answers than there are (the final one, kept
        after the last answer, is still to store).
        """
        rows = self.read(
            "SELECT id FROM (SELECT p.id AS id, p.number AS number, "
            "(SELECT COUNT(*) FROM answers a WHERE a.participant = p.id) AS answered, "
            "(SELECT COUNT(*) FROM queries q WHERE q.participant = p.id) AS asked, "
            "(SELECT COUNT(*) FROM queries q WHERE q.participant = p.id AND q.repeat_of IS NULL) "
            "AS learning, "
            "(SELECT COALESCE(MAX(c.answered), 0) FROM checkpoints c WHERE c.participant = p.id) AS told "
            "FROM participants p WHERE p.revoked_at IS NULL) "
            "WHERE answered = asked AND (learning < ? OR told < learning) ORDER BY number",
            (int(queries),),
        )
        return [r[0] for r in rows]

    def last_answer_at(self, pid: str) -> float | None:
        """When the participant's latest answer was stored (None before the first)."""
        return self.read("SELECT MAX(answered_at) FROM answers WHERE participant = ?", (pid,))[0][0]

    def data_version(self) -> int:
        """SQLite's ``PRAGMA data_version`` on this thread's connection.

        It changes whenever another connection (of any process) commits, and is cheap to read:
        the round worker polls it to learn that answers came in.
        """
        return int(self.read("PRAGMA data_version")[0][0])

    def round_state(self) -> dict[str, Any]:
        """What the round worker last published (:data:`ROUND_STATE` in ``meta``), or ``{}``."""
        text = self.get_meta(ROUND_STATE)
        try:
            state = json.loads(text) if text else {}
        except ValueError:
            return {}
        return state if isinstance(state, dict) else {}

    def set_round_state(self, state: dict[str, Any]) -> None:
        """Publish the round worker's state (its rounds' times, the round running, back-offs).

        It is an estimate, not an answer: its commit is not synced to disk on its own
        (``synchronous=NORMAL`` for this one transaction; the next answer's commit syncs it).
        """
        with self.transaction(synced=False) as db:
            self.set_meta(db, ROUND_STATE, json.dumps(state, allow_nan=False))

    def record_answer(self, pid: str, query_id: str, answer: str) -> Stored:
        """Store an answer, committed (and synced to disk) before this returns.

        The same answer again is a duplicate (nothing new stored); a different one raises
        :class:`AnswerConflict`; a query of someone else (or none) raises :class:`UnknownQuery`;
        a revoked participant's raises :class:`Revoked`.
        """
        return self.submit_answer(pid, query_id, answer).result()

    def submit_answer(self, pid: str, query_id: str, answer: str) -> concurrent.futures.Future:
        """:meth:`record_answer` as a future of the :class:`Stored` (the server awaits it).

        The answer goes into the next group commit (:meth:`submit`); the future is done once
        it is committed and synced, or holds the error :meth:`record_answer` would raise.
        """

        def store(db: sqlite3.Connection) -> Stored:  # two statements: the write is the last
            rows = db.execute(
                f"SELECT {_QUERY_COLUMNS}, p.revoked_at, "
                "(SELECT COUNT(*) FROM answers WHERE participant = p.id) "
                "FROM queries q JOIN participants p ON p.id = q.participant "
                "LEFT JOIN answers a ON a.query = q.id WHERE q.id = ? AND q.participant = ?",
                (query_id, pid),
            ).fetchall()
            if not rows:
                raise UnknownQuery(f"unknown query {query_id!r}")
            *row, revoked, answered = rows[0]
            if revoked is not None:
                raise Revoked(f"participant {pid} was revoked; the answer is not stored")
            query = checked_query(tuple(row))
            duplicate = query.answer is not None
            if duplicate and query.answer != answer:
                raise AnswerConflict(
                    f"query {query_id} was already answered '{query.answer}'; the first answer is kept"
                )
            if not duplicate:
                now = time.time()
                outcome = outcome_of(answer, query.left_side)
                db.execute(
                    "INSERT INTO answers VALUES (?, ?, ?, ?, ?)", (query_id, pid, answer, outcome, now)
                )
                query, answered = Query(*row[:10], answer, outcome, now), answered + 1
            return Stored(query, duplicate, int(answered))

        return self.submit(store)

    def add_batch(
        self,
        pid: str,
        batch: int,
        rows: list[dict[str, Any]],
        checkpoint: tuple[int, str, bytes],
        expected: int,
    ) -> list[Query]:
        """Hand out a batch: its queries and the learner's checkpoint, in one transaction.

        Args:
            pid: the participant.
            batch: the batch number (0 for the first).
            rows: per query ``learner_id``, ``pool_index``, ``left_side`` and optionally
                ``repeat_of`` (a planted repeat, with ``learner_id`` -1).
            checkpoint: ``(answered, meta JSON, tensors)`` of the learner after choosing it.
            expected: the participant's number of queries (all answered) the batch follows.

        Raises:
            StaleBatch: the participant's queries changed meanwhile (another process, such as a
                terminal session beside the server, handed out a batch first); nothing is stored.
        """
        now = time.time()
        with self.transaction() as db:
            start = db.execute("SELECT COUNT(*) FROM queries WHERE participant = ?", (pid,)).fetchone()[0]
            answered = db.execute("SELECT COUNT(*) FROM answers WHERE participant = ?", (pid,)).fetchone()[0]
            if start != expected or answered != start:
                raise StaleBatch(
                    f"participant {pid} now has {start} queries ({answered} answered), not the {expected} "
                    "this batch was chosen after; another process handed out their next batch"
                )
            out = []
            for i, row in enumerate(rows):
                query = Query(
                    f"q{secrets.token_hex(8)}", pid, start + i, batch, int(row["learner_id"]),
                    int(row["pool_index"]), int(row["left_side"]), now, None, row.get("repeat_of"),
                )  # fmt: skip
                db.execute(
                    "INSERT INTO queries (id, participant, seq, batch, learner_id, pool_index, left_side, "
                    "created_at, shown_at, repeat_of) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    _query_row(query),
                )
                out.append(query)
            self._put_checkpoint(db, pid, batch, checkpoint, now)
        return out

    def put_checkpoint(self, pid: str, batch: int, checkpoint: tuple[int, str, bytes]) -> None:
        """Store a learner checkpoint on its own (the final one, after the last answer)."""
        with self.transaction() as db:
            self._put_checkpoint(db, pid, batch, checkpoint, time.time())

    @staticmethod
    def _put_checkpoint(db, pid: str, batch: int, checkpoint: tuple[int, str, bytes], now: float) -> None:
        answered, meta, tensors = checkpoint
        db.execute(
            "INSERT OR REPLACE INTO checkpoints VALUES (?, ?, ?, ?, ?, ?)",
            (pid, batch, answered, meta, sqlite3.Binary(tensors), now),
        )

    def latest_checkpoint(self, pid: str) -> tuple[int, int, str, bytes] | None:
        """``(batch, answered, meta JSON, tensors)`` of the participant's latest checkpoint."""
        rows = self.read(
            "SELECT batch, answered, meta, tensors FROM checkpoints WHERE participant = ? "
            "ORDER BY batch DESC LIMIT 1",
            (pid,),
        )
        return (int(rows[0][0]), int(rows[0][1]), rows[0][2], bytes(rows[0][3])) if rows else None

    def integrity_check(self) -> str:
        """``PRAGMA integrity_check``'s verdict: ``"ok"``, or one line naming the damaged tables."""
        return self.check() or "ok"


class _Write:
    """One write of a group commit (:meth:`Store.submit`): the operation and its future."""

    __slots__ = ("op", "synced", "future", "result", "error")

    def __init__(self, op, synced: bool):
        self.op, self.synced = op, synced
        self.future: concurrent.futures.Future = concurrent.futures.Future()
        self.result: Any = None
        self.error: Exception | None = None


def _is_damage(err: BaseException) -> bool:
    """Whether SQLite says the file is damaged or not a database (not a lock, not a constraint)."""
    if not isinstance(err, sqlite3.DatabaseError) or isinstance(err, sqlite3.IntegrityError):
        return False
    if type(err) is sqlite3.DatabaseError:
        return True
    text = str(err).lower()
    return any(w in text for w in ("malformed", "not a database", "corrupt", "readonly", "read-only"))


_ANSWERS = ("left", "right", "same")


def checked_query(row: tuple) -> Query:
    """A :class:`Query` of a row of ``_QUERY_COLUMNS``, its values checked.

    Raises:
        StudyError: a value the schema forbids (the file is damaged), naming the table.
    """
    q = Query(*row)

    def bad(table: str, what: str) -> StudyError:
        return StudyError(
            f"the study database is damaged: table {table} holds {what} for query {q.id!r}; "
            "restore it from a backup"
        )

    if not isinstance(q.id, str) or not isinstance(q.participant, str):
        raise bad("queries", "an id that is not text")
    for name in ("seq", "batch", "learner_id", "pool_index"):
        if type(getattr(q, name)) is not int:
            raise bad("queries", f"{name} {getattr(q, name)!r} (not an integer)")
    if q.seq < 0 or q.batch < 0 or q.pool_index < 0 or q.learner_id < -1:
        raise bad("queries", "a negative seq, batch, pool index or learner id")
    if q.left_side not in (0, 1) or type(q.left_side) is not int:
        raise bad("queries", f"left_side {q.left_side!r}")
    for name in ("created_at", "shown_at", "answered_at"):
        value = getattr(q, name)
        if value is not None and (not isinstance(value, (int, float)) or not math.isfinite(value)):
            raise bad("queries" if name != "answered_at" else "answers", f"{name} {value!r}")
    if q.answer is not None:
        if q.answer not in _ANSWERS:
            raise bad("answers", f"the answer {q.answer!r} (not left, right or same)")
        if q.outcome != outcome_of(q.answer, q.left_side) or type(q.outcome) is not int:
            raise bad("answers", f"outcome {q.outcome!r}, which disagrees with the answer {q.answer!r}")
    return q


def _query_row(q: Query) -> tuple:
    return (
        q.id,
        q.participant,
        q.seq,
        q.batch,
        q.learner_id,
        q.pool_index,
        q.left_side,
        q.created_at,
        q.shown_at,
        q.repeat_of,
    )
