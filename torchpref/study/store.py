"""The study database: SQLite, where the answer log is the truth.

:class:`Store` is the study's use of it: every statement that reads or writes a participant,
a query, an answer, a batch, a learner checkpoint, a clip id or a ``meta`` value, each write
in one transaction. Under it, :mod:`~torchpref.study.database` opens the file (WAL, synced
commits, writers queued on ``study.sqlite-lock``, answers group-committed) and
:mod:`~torchpref.study.schema` says what the file holds (its tables, their upgrades, the rows
as :class:`Participant` and :class:`Query`); their public names are importable from here too.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import os
import secrets
import sqlite3
import time
from pathlib import Path
from typing import Any

from ..errors import StudyError
from .database import BUSY_TIMEOUT_MS, COMMITTER_IDLE_S, LOCK_SUFFIX, Database
from .schema import (
    MIGRATIONS,
    QUERY_COLUMNS,
    SCHEMA,
    SCHEMA_VERSION,
    Participant,
    Query,
    Stored,
    checked_query,
    outcome_of,
    query_row,
    upgrade,
)

__all__ = [
    "BUSY_TIMEOUT_MS", "COMMITTER_IDLE_S", "DATABASE", "LOCK_SUFFIX", "MIGRATIONS", "ROUND_STATE",
    "SCHEMA_VERSION", "AnswerConflict", "Participant", "Query", "Revoked", "StaleBatch", "Store",
    "Stored", "UnknownQuery", "checked_query", "hash_token", "new_token", "outcome_of",
]  # fmt: skip

DATABASE = "study.sqlite"
ROUND_STATE = "round_state"  # the meta key under which the round worker publishes its state


def hash_token(token: str) -> str:
    """The SHA-256 hex digest under which a token is stored (tokens themselves never are)."""
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    """A fresh secret token: 256 bits from :mod:`secrets`, URL-safe."""
    return secrets.token_urlsafe(32)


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


class Store(Database):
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

    >>> import tempfile
    >>> folder = tempfile.TemporaryDirectory()
    >>> store = Store(Path(folder.name) / "study.sqlite", create=True)
    >>> participant, token = store.add_participant("P1", seed_of=lambda number: 100 + number)
    >>> participant.number, participant.seed, store.participant_by_token(token) == participant
    (1, 101, True)
    >>> row = {"learner_id": 0, "pool_index": 7, "left_side": 1}  # B of pool query 7 shown left
    >>> [query] = store.add_batch(participant.id, 0, [row], (0, "{}", b""), expected=0)
    >>> stored = store.record_answer(participant.id, query.id, "left")
    >>> stored.query.outcome, stored.answered, store.counts(participant.id)
    (-1, 1, (1, 1))
    >>> store.record_answer(participant.id, query.id, "left").duplicate
    True
    >>> folder.cleanup()
    """

    def __init__(self, path: str | Path, create: bool = False, readonly: bool = False):
        path = Path(path)
        if create and path.exists():
            raise StudyError(f"a study database already exists at {path}")
        if not create and not path.is_file():
            raise StudyError(f"no study at {path.parent} (no {path.name}); create one first")
        super().__init__(path, readonly=readonly and not create)
        if create:
            os.close(os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))  # WAL files follow
            version = f"INSERT INTO meta VALUES ('schema_version', '{SCHEMA_VERSION}');"
            self.connection().executescript("BEGIN IMMEDIATE;" + SCHEMA + version + "COMMIT;")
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
            try:
                with self.transaction() as db:
                    upgrade(db, self.path)
            except sqlite3.DatabaseError as err:
                raise StudyError(f"{self.path} is not a readable study database ({err})") from err

    def full_counts(self, table: str) -> dict[str, int]:
        """Rows per participant of ``table`` (``"answers"`` or ``"queries"``), read without its indexes.

        What an index says can be checked against it (a damaged index counts otherwise).
        """
        if table not in ("answers", "queries"):
            raise ValueError(f"full_counts counts answers or queries, not {table!r}")
        return dict(self.read(f"SELECT participant, COUNT(*) FROM {table} NOT INDEXED GROUP BY participant"))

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
            f"SELECT {QUERY_COLUMNS} FROM queries q LEFT JOIN answers a ON a.query = q.id {where} "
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
            f"SELECT {QUERY_COLUMNS} FROM queries q LEFT JOIN answers a ON a.query = q.id "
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
                f"SELECT {QUERY_COLUMNS}, p.revoked_at, "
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
        with self.transaction() as db:
            return self._add_batch(db, pid, batch, rows, checkpoint, expected, time.time())

    def _add_batch(
        self, db, pid: str, batch: int, rows, checkpoint, expected: int, now: float
    ) -> list[Query]:
        """:meth:`add_batch`'s statements, in the transaction ``db`` (nothing written when stale)."""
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
                query_row(query),
            )
            out.append(query)
        self._put_checkpoint(db, pid, batch, checkpoint, now)
        return out

    def add_batches(
        self, batches: list[tuple[str, int, list[dict[str, Any]], tuple[int, str, bytes], int]]
    ) -> list[list[Query] | StaleBatch]:
        """Hand out several participants' batches (each :meth:`add_batch`'s arguments) in one transaction.

        One commit (one sync to disk) for them all, as a round stores its batches; a stale one
        (see :meth:`add_batch`) is left out and the others are stored.

        Returns:
            Per batch, its queries, or the :class:`StaleBatch` that says why it was left out.
        """
        now, out = time.time(), []
        with self.transaction() as db:
            for pid, batch, rows, checkpoint, expected in batches:
                try:
                    out.append(self._add_batch(db, pid, batch, rows, checkpoint, expected, now))
                except StaleBatch as stale:
                    out.append(stale)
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
