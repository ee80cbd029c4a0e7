"""What the study database holds: its tables, their upgrades and their rows as Python values.

Tables (schema version :data:`SCHEMA_VERSION`):

- ``meta``: the schema version, the configuration (JSON), the admin token's hash and what
  the round worker last published (``round_state``);
- ``participants``: id, number, name, the token's SHA-256, seed, revocation time;
- ``trajectories``: each pool trajectory's clip id (the SHA-256 of its WebM file);
- ``queries``: every query handed out, with its opaque id, the participant, its place in the
  participant's sequence, the pool index, which side was shown left, when it was shown, and
  for a planted repeat the query it repeats (``learner_id`` -1: never told to the learner);
- ``answers``: append-only (triggers refuse updates and deletes), one per query;
- ``checkpoints``: each participant's learner state after each batch was chosen.

A row read back is checked against the values the schema allows (:func:`checked_query`), since
a damaged file does not enforce its ``CHECK`` constraints. The statements that read and write
these tables are :class:`~torchpref.study.store.Store`'s.
"""

from __future__ import annotations

import math
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from ..errors import StudyError

SCHEMA_VERSION = 3

# The tables of a new database.
SCHEMA = """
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


def upgrade(db: sqlite3.Connection, path: Path) -> None:
    """Migrate the database ``db`` (the file at ``path``) to :data:`SCHEMA_VERSION`, inside its transaction.

    Raises:
        StudyError: a newer torchpref wrote it, or it is not a torchpref study database.
    """
    row = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
    version = int(row[0]) if row else 0
    if version > SCHEMA_VERSION:
        raise StudyError(
            f"{path} was written by a newer torchpref (schema {version}; this one "
            f"reads up to {SCHEMA_VERSION}); upgrade torchpref"
        )
    if version < 1:
        raise StudyError(f"{path} is not a torchpref study database")
    while version < SCHEMA_VERSION:
        for statement in MIGRATIONS[version]:
            db.execute(statement)
        version += 1
    db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(version),))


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


QUERY_COLUMNS = (  # a query and its answer, as checked_query reads them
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


ANSWERS = ("left", "right", "same")


def checked_query(row: tuple) -> Query:
    """A :class:`Query` of a row of ``QUERY_COLUMNS``, its values checked.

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
        if q.answer not in ANSWERS:
            raise bad("answers", f"the answer {q.answer!r} (not left, right or same)")
        if q.outcome != outcome_of(q.answer, q.left_side) or type(q.outcome) is not int:
            raise bad("answers", f"outcome {q.outcome!r}, which disagrees with the answer {q.answer!r}")
    return q


def query_row(q: Query) -> tuple:
    """The values of ``q`` in the order of the ``queries`` table's columns (no answer)."""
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
