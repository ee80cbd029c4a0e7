"""One SQLite file shared by the threads and processes of a study: connections, transactions, writers.

Every connection runs in WAL mode with ``synchronous=FULL`` (a per-connection setting, so it
is set on each) and a busy timeout; transactions are explicit (``isolation_level=None`` and
``BEGIN IMMEDIATE``), so SQLite lets one writer in at a time and every answer is committed,
and on disk, before the server replies. WAL needs a local filesystem: do not put a study on
a network share.

Writers queue rather than poll: every write transaction first takes an exclusive ``flock`` on
``study.sqlite-lock`` (:data:`LOCK_SUFFIX`), which the kernel hands to the next writer of any
process the moment it is released (SQLite's busy timeout sleeps between attempts instead, up
to 100 ms at a time, and under a stream of short writes let some writers wait for seconds).
Within one process, answers and other small writes go through :meth:`Database.submit`: one
thread commits those queued meanwhile in one transaction (a group commit), so answers arriving
together share one sync to disk and each is acknowledged only once it is committed.

SQLite's word that the file is damaged, read-only or not a database becomes one
:class:`~torchpref.errors.StudyError` line naming the file and the way out. What the file holds
is :mod:`~torchpref.study.schema`'s; the statements of the study are
:class:`~torchpref.study.store.Store`'s, a :class:`Database`.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import fcntl
import os
import sqlite3
import threading
import urllib.parse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import StudyError

BUSY_TIMEOUT_MS = 30_000
COMMITTER_IDLE_S = 2.0  # a process's committing thread ends after this long without a write
LOCK_SUFFIX = "-lock"  # beside the database: the file whose flock queues its writers (Database._writer)


class Database:
    """The SQLite file at ``path``, one connection per thread, its writers queued.

    Args:
        path: the database file (:class:`~torchpref.study.store.Store` makes a new one, or checks
            that it exists).
        readonly: open it read-only: nothing is written, and a folder that cannot be written
            is read without making ``-wal`` or ``-shm`` files.
    """

    def __init__(self, path: Path, readonly: bool = False):
        self.path, self.readonly = Path(path), readonly
        self._local = threading.local()
        self._queued = threading.Condition()  # guards the three below (group commits, :meth:`submit`)
        self._queue: list[_Write] = []  # writes waiting for the next group commit
        self._committing = False  # whether this process's committing thread runs
        self._queue_pid = os.getpid()  # the process the queue belongs to (a fork starts its own)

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


class _Write:
    """One write of a group commit (:meth:`Database.submit`): the operation and its future."""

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
