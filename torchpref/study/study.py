"""A study folder: its database, its clips, its pool and each participant's learner.

``DIR/study.sqlite`` holds the configuration, the participants, every query handed out and
every answer; ``DIR/clips/`` holds the WebM clips by content hash. The pool stays where it was
built and is checked against the identity recorded at creation whenever the study opens it.
"""

from __future__ import annotations

import csv
import hashlib
import json
import random
import time
from pathlib import Path
from typing import Any

import torch

from ..errors import StudyError, TorchprefError, ValidationError
from .config import StudyConfig
from .store import DATABASE, Participant, Query, Store, hash_token, new_token

CLIPS = "clips"


def learner_checkpoint(learner) -> tuple[int, str, bytes]:
    """``(answered, meta JSON, safetensors bytes)`` of a learner's :meth:`state_dict`.

    The JSON carries the content digests of the tensors and of itself (under
    :data:`~torchpref.learner.files.DIGESTS_KEY`), which :meth:`Study.restore_learner` checks.
    """
    from safetensors.torch import save

    from ..learner.files import DIGESTS_KEY, content_digests

    state = learner.state_dict()
    tensors = {k: v.contiguous() for k, v in state.items() if isinstance(v, torch.Tensor)}
    meta = json.loads(json.dumps({k: v for k, v in state.items() if not isinstance(v, torch.Tensor)}))
    meta[DIGESTS_KEY] = content_digests(tensors, meta)
    return learner.num_answered, json.dumps(meta, allow_nan=True), save(tensors)


def left_side(seed: int, participant: int, seq: int) -> int:
    """Which side is shown on the left (0: A, 1: B), drawn per query from the study seed.

    The draw depends only on the seed and the query's place, so a restart shows the same.
    """
    return random.Random(f"{seed}/{participant}/{seq}").randrange(2)


class Study:
    """An existing study folder.

    Args:
        directory: the folder ``torchpref study create`` made.
        device: where participants' learners compute.
        readonly: open the database read-only (``status``, ``export`` and ``report`` do), so
            that a study in a read-only folder can be inspected.

    Raises:
        StudyError: no study there, one whose creation did not finish, a damaged database or
            configuration, or a pool that changed.
    """

    def __init__(self, directory: str | Path, device: str | torch.device = "cpu", readonly: bool = False):
        self.directory = Path(directory)
        self.store = Store(self.directory / DATABASE, readonly=readonly)
        if self.store.get_meta("complete") != "1":
            raise StudyError(
                f"the study in {self.directory} was not fully created (interrupted?); run the same "
                "torchpref study create again to finish it, or delete the folder"
            )
        text = self.store.get_meta("config") or "{}"
        digest = self.store.get_meta("config_sha256")
        if digest is not None and digest != hashlib.sha256(text.encode()).hexdigest():
            raise StudyError(
                f"the study database in {self.directory} is damaged: table meta holds a configuration "
                "that does not match its SHA-256 (edited or damaged); restore it from a backup"
            )
        self.config = StudyConfig.from_json(text)
        self.device = torch.device(device)
        self._pool = None
        self._task = None

    # ---- creation --------------------------------------------------------------------------
    @classmethod
    def create(
        cls, directory: str | Path, config: StudyConfig, *, workers: int | None = None, progress: bool = True
    ) -> tuple[Study, str]:
        """Make a study folder: check the configuration, render the clips, write the database.

        Returns:
            The study and its admin token (shown once; only its hash is stored).

        Raises:
            StudyError: a study already exists in ``directory``.
            ValidationError, UnsupportedError, PoolError: a configuration that cannot run.
        """
        directory = Path(directory)
        unfinished = _unfinished(directory, config)
        pool = _load_pool(config.pool, None)
        _check_fits(config, pool)
        seeded_learner(config, pool, config.seed, "cpu")  # refuses an impossible combination now
        task = pool_task(config, pool)
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        directory.chmod(0o700)  # the answers are the participants' own: the owner alone reads them
        if unfinished:  # the same create, interrupted: start it again (clips already made are kept)
            (directory / DATABASE).unlink()
            for extra in ("-wal", "-shm"):
                (directory / (DATABASE + extra)).unlink(missing_ok=True)
        store = Store(directory / DATABASE, create=True)
        admin = new_token()
        with store.transaction() as db:
            store.set_meta(db, "config", config.to_json())
            store.set_meta(db, "config_sha256", hashlib.sha256(config.to_json().encode()).hexdigest())
            store.set_meta(db, "admin_token_hash", hash_token(admin))
            store.set_meta(db, "created_at", repr(time.time()))
        if config.clips and pool.pairs is not None:
            from .clips import ClipStore, render_clips, trajectory_inputs

            ids = render_clips(
                task, trajectory_inputs(pool), ClipStore(directory / CLIPS),
                max_frames=config.frames, fps=config.fps, workers=workers, progress=progress,
            )  # fmt: skip
            store.set_clips(dict(enumerate(ids)))
        with store.transaction() as db:
            store.set_meta(db, "complete", "1")
        store.close()
        return cls(directory), admin

    # ---- parts -----------------------------------------------------------------------------
    @property
    def pool(self):
        """The study's pool (loaded and verified once)."""
        if self._pool is None:
            pool = _load_pool(self.config.pool, self.config.pool_identity)
            try:
                _check_fits(self.config, pool)  # a stored configuration the pool cannot serve
            except ValidationError as err:
                raise StudyError(f"the study's stored configuration is damaged (table meta): {err}") from err
            self._pool = pool
        return self._pool

    @property
    def task(self):
        """The pool's task (to render clips on demand), or None without clips."""
        if self._task is None and self.config.clips:
            self._task = pool_task(self.config, self.pool)
        return self._task

    def clip_store(self):
        """The clip folder."""
        from .clips import ClipStore

        return ClipStore(self.directory / CLIPS)

    def make_learner(self, participant: Participant):
        """A fresh learner for ``participant`` (seeded with their seed)."""
        return seeded_learner(self.config, self.pool, participant.seed, self.device)

    def restore_learner(self, participant: Participant, meta: str, tensors: bytes):
        """The learner of a checkpoint :func:`learner_checkpoint` wrote, its digests checked.

        Raises:
            StudyError: a checkpoint without digests (an older torchpref wrote it), or one that
                cannot be read. ValidationError: one whose content does not match its digests.
        """
        where = f"the learner checkpoint of {participant.id}"
        return load_checkpoint(self.make_learner(participant), meta, tensors, where)

    def learner_for(self, participant: Participant, learning: list[Query]) -> tuple[Any, str | None]:
        """The participant's learner after the answers of ``learning``, and why it was rebuilt.

        It is restored from the latest checkpoint when that checkpoint is sound and agrees with
        the answer log (it knows the answers before its batch and waits for exactly the queries
        of its batch); otherwise (damaged, unreadable, from another version, or missing) it is
        rebuilt by replaying the log from the start with the participant's seed
        (:meth:`replay_learner`). The answers after the checkpoint are left for the caller.

        Args:
            participant: the participant.
            learning: their learning queries (planted repeats left out), in order.

        Returns:
            The learner and the reason it was rebuilt (None when the checkpoint was used,
            else one line saying why it was not).

        Raises:
            StudyError: the log does not replay (see :meth:`replay_learner`).
        """
        if not learning:
            return self.make_learner(participant), None
        saved = self.store.latest_checkpoint(participant.id)
        try:
            if saved is None:
                raise StudyError(f"participant {participant.id} has queries but no learner checkpoint")
            batch, answered, meta, tensors = saved
            learner = self.restore_learner(participant, meta, tensors)
            told, pending = learning[: learner.num_answered], learning[learner.num_answered :]
            if (
                learner.num_answered != answered
                or any(q.batch >= batch for q in told)
                or sorted(learner.pending_ids) != sorted(q.learner_id for q in pending)
            ):
                raise StudyError(
                    f"the learner checkpoint of {participant.id} (batch {batch}) disagrees with the "
                    "answer log"
                )
            return learner, None
        except Exception as err:  # a checkpoint is a cache: whatever is wrong with it, use the log
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            if not isinstance(err, TorchprefError):
                reason = f"{type(err).__name__}: {reason}"
        return self.replay_learner(participant, learning), reason

    def replay_learner(self, participant: Participant, learning: list[Query]):
        """The participant's learner rebuilt from the answer log alone.

        A fresh learner with the participant's seed asks each batch again (as the scheduler
        did, through :func:`~torchpref.population.ask_together`) and is told its answers; each
        batch it asks must be the one the log holds. The last batch may be unanswered (the
        learner then waits for it).

        Raises:
            StudyError: a batch differs from the log (the study's pool or torchpref changed).
        """
        from ..learner.batched import ask_together

        learner = self.make_learner(participant)
        batches: dict[int, list[Query]] = {}
        for q in learning:
            batches.setdefault(q.batch, []).append(q)
        for number, group in sorted(batches.items()):
            if learner.num_pending:
                raise StudyError(
                    f"the answer log of {participant.id} does not replay: batch {number} follows an "
                    "unanswered one"
                )
            batch = ask_together([learner], [len(group)], self.config.population_scoring())[0]
            if batch.ids.tolist() != [q.learner_id for q in group] or batch.indices.tolist() != [
                q.pool_index for q in group
            ]:
                raise StudyError(
                    f"the answer log of {participant.id} does not replay: batch {number} comes out "
                    "otherwise (the study's pool or torchpref version changed?)"
                )
            if all(q.answer is not None for q in group):
                learner.tell([q.learner_id for q in group], [q.outcome for q in group])
        return learner

    def trajectories(self, pool_index: int) -> tuple[int, int]:
        """The trajectory ids of both sides of a pool query (clips are kept per trajectory)."""
        from .clips import pair_trajectories

        return pair_trajectories(self.pool, pool_index)

    # ---- participants ----------------------------------------------------------------------
    def add_participant(self, name: str | None = None, public_url: str | None = None) -> dict[str, str]:
        """A new participant: ``{"participant": id, "token": token, "url": link}``."""
        if name is not None and (not isinstance(name, str) or len(name) > 200):
            raise ValidationError("a participant name must be a string of at most 200 characters")
        participant, token = self.store.add_participant(name, self.config.participant_seed)
        base = (public_url or self.config.public_url).rstrip("/")
        return {"participant": participant.id, "token": token, "url": f"{base}/?token={token}"}

    def check_admin(self, token: str) -> bool:
        """Whether ``token`` is the study's admin token."""
        return hash_token(token) == self.store.get_meta("admin_token_hash")

    def status(self) -> dict[str, Any]:
        """Per participant: answered, asked, total, revoked, last answer time."""
        total = self.config.total
        rows = []
        progress = self.store.progress()
        self._check_counts(progress)
        for p, answered, asked, last in progress:
            rows.append(
                {
                    "participant": p.id,
                    "name": p.name,
                    "seed": p.seed,
                    "answered": answered,
                    "asked": asked,
                    "total": total,
                    "done": answered >= total,
                    "revoked": p.revoked,
                    "last_answer_at": last,
                }
            )
        return {
            "study": str(self.directory),
            "schema_version": self.store.schema_version(),
            "task": self.config.task,
            "method": self.config.method,
            "queries": total,
            "batch_size": self.config.batch_size,
            "weak": self.config.weak,
            "participants": rows,
            "answers": sum(r["answered"] for r in rows),
        }

    def _check_counts(self, progress) -> None:
        """Refuse counts through the indexes that disagree with the tables read in full."""
        for table in ("answers", "queries"):
            full = self.store.full_counts(table)
            column = 1 if table == "answers" else 2
            for row in progress:
                if row[column] != full.get(row[0].id, 0):
                    raise StudyError(
                        f"the study database in {self.directory} is damaged: an index of table {table} "
                        f"counts {row[column]} rows of {row[0].id}, the table {full.get(row[0].id, 0)}; "
                        f"restore it from a backup (torchpref study status {self.directory} --check)"
                    )

    def check(self) -> dict[str, Any]:
        """The full check of the database: ``PRAGMA integrity_check`` and every row read back.

        Returns:
            ``{"integrity_check": "ok" or one line, "problems": [one line each]}``.
        """
        problems = []
        verdict = self.store.integrity_check()
        if verdict != "ok":
            problems.append(verdict)
        for step in (self.status, self.answer_rows):
            try:
                step()
            except StudyError as err:
                problems.append(str(err))
        return {"integrity_check": verdict, "problems": problems, "ok": not problems}

    # ---- export ----------------------------------------------------------------------------
    def answer_rows(self) -> list[dict[str, Any]]:
        """Every answer with its query, pool index, trajectories, side shown left and features.

        Raises:
            StudyError: a stored value this study cannot hold (the database is damaged).
        """
        pool = self.pool
        names = feature_names(self.config, pool)
        out = []
        for q in self.store.queries():
            if q.answer is None:
                continue
            if q.answer not in self.config.answers or not q.pool_index < len(pool):
                what = (
                    f"table answers holds the answer {q.answer!r}, which this study does not take,"
                    if q.answer not in self.config.answers
                    else f"table queries holds pool index {q.pool_index} (the pool has {len(pool)})"
                )
                raise StudyError(
                    f"the study database in {self.directory} is damaged: {what} for query {q.id!r}; "
                    "restore it from a backup"
                )
            traj_a, traj_b = self.trajectories(q.pool_index)
            fa, fb = pool.features[q.pool_index].tolist()
            out.append(
                {
                    "participant": q.participant,
                    "query": q.id,
                    "answer": q.answer,
                    "outcome": q.outcome,
                    "preferred": {1: "A", -1: "B", 0: "same"}[q.outcome],
                    "pool_index": q.pool_index,
                    "trajectory_a": traj_a,
                    "trajectory_b": traj_b,
                    "left": "A" if q.left_side == 0 else "B",
                    "seq": q.seq,
                    "repeat_of": q.repeat_of,
                    "batch": q.batch,
                    "features_a": dict(zip(names, fa)),
                    "features_b": dict(zip(names, fb)),
                    "asked_at": q.created_at,
                    "shown_at": q.shown_at,
                    "answered_at": q.answered_at,
                }
            )
        return out

    def export(self, out: str | Path) -> int:
        """Write every answer to ``out`` (``.json``: ``{"config", "answers"}``; ``.csv``: one row each).

        Returns:
            The number of answers written.
        """
        from ..pool import versions

        out = Path(out)
        rows = self.answer_rows()
        if out.suffix.lower() == ".csv":
            _write_csv(out, rows)
        elif out.suffix.lower() == ".json":
            doc = {
                "config": json.loads(self.config.to_json()),
                "seed": self.config.seed,
                "versions": versions(),
                "participants": self.status()["participants"],
                "answers": rows,
            }
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(doc, indent=1))
        else:
            raise ValidationError(f"export writes .json or .csv, not {out.name!r}")
        return len(rows)


def _unfinished(directory: Path, config: StudyConfig) -> bool:
    """Whether ``directory`` holds this very study's interrupted creation (else refuse a study there).

    Raises:
        StudyError: a finished study, or the interrupted creation of another configuration.
    """
    if not (directory / DATABASE).exists():
        return False
    try:
        store = Store(directory / DATABASE)
        complete, text = store.get_meta("complete"), store.get_meta("config")
        store.close()
    except StudyError:
        complete, text = None, None
    if complete == "1":
        raise StudyError(f"{directory} already holds a study; choose another folder")
    if text is None or json.loads(text) != json.loads(config.to_json()):
        raise StudyError(
            f"{directory} holds a study whose creation was interrupted, with another configuration; "
            "delete the folder to create this one there, or rerun the interrupted command"
        )
    return True


def _write_csv(out: Path, rows: list[dict[str, Any]]) -> None:
    flat = []
    for row in rows:
        r = {k: v for k, v in row.items() if not isinstance(v, dict)}
        for side in ("a", "b"):
            r.update({f"{side}_{k}": v for k, v in row[f"features_{side}"].items()})
        flat.append(r)
    out.parent.mkdir(parents=True, exist_ok=True)
    columns = list(flat[0]) if flat else ["participant", "query", "answer"]
    with out.open("w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows(flat)


def feature_names(config: StudyConfig, pool) -> list[str]:
    names = (pool.spec or {}).get("feature_names") if pool.has_task else None
    return list(names) if names else [f"f{i}" for i in range(pool.dim)]


def _load_pool(path: str, identity: dict[str, Any] | None):
    from ..pool import QueryPool, spec_identity

    pool = QueryPool.load(path)
    if identity is not None and (
        spec_identity(identity["spec"]) != spec_identity(pool.spec) or identity["size"] != len(pool)
    ):
        raise StudyError(
            f"the pool in {path} is not the one this study was created with (another task spec or size); "
            "restore the original pool"
        )
    return pool


def pool_identity(pool) -> dict[str, Any]:
    """What a study records of its pool: the task spec and the size."""
    return {"spec": pool.spec, "size": len(pool)}


def _check_fits(config: StudyConfig, pool) -> None:
    if pool.inputs is None and config.clips:
        raise ValidationError(
            f"the pool in {config.pool} holds features only, so its queries cannot be shown as clips"
        )
    if config.batch_size > len(pool):
        raise ValidationError(
            f"batch size {config.batch_size} is larger than the pool ({len(pool)} queries); lower it"
        )
    if config.queries > len(pool):
        raise ValidationError(
            f"{config.queries} queries per participant is more than the pool holds ({len(pool)}); "
            "lower the number of queries or build a bigger pool"
        )
    if pool.task_name != config.task:
        raise ValidationError(
            f"task '{config.task}' conflicts with the pool in {config.pool} (task '{pool.task_name}')"
        )


def pool_task(config: StudyConfig, pool):
    from .. import envs

    if not pool.has_task:
        raise ValidationError(
            f"the pool in {config.pool} has no task, so its trajectories cannot be rendered"
        )
    if envs.is_import_path(pool.task_name):
        return envs.load_task(pool.task_name)
    return pool.make_task("render clips")


def seeded_learner(config: StudyConfig, pool, seed: int, device):
    """A fresh learner of the study's configuration on ``pool``, seeded with ``seed``."""
    from ..learner import make_learner

    return make_learner(config.learner_spec(), pool, seed=seed, device=device)


def load_checkpoint(learner, meta: str, tensors: bytes, where: str):
    """Load a checkpoint :func:`learner_checkpoint` wrote into the fresh ``learner``, digests checked.

    Args:
        learner: a fresh learner of the participant (:func:`seeded_learner`).
        meta: the checkpoint's JSON.
        tensors: its safetensors bytes.
        where: what the checkpoint is, for errors (``"the learner checkpoint of p1-..."``).

    Returns:
        ``learner``, in the checkpoint's state.

    Raises:
        StudyError: a checkpoint without digests (an older torchpref wrote it), or one that
            cannot be read. ValidationError: one whose content does not match its digests.
    """
    from safetensors.torch import load

    from ..learner.files import DIGESTS_KEY, check_digests

    try:
        state: dict[str, Any] = json.loads(meta)
        digests = state.pop(DIGESTS_KEY, None) if isinstance(state, dict) else None
        weights = load(tensors)
    except Exception as err:  # JSON, UTF-8 or safetensors errors of a damaged blob
        raise StudyError(f"{where} is unreadable ({type(err).__name__}: {err})") from err
    if digests is None:
        raise StudyError(f"{where} has no content digests (an older torchpref wrote it)")
    check_digests(digests, weights, state, where)
    learner.load_state_dict({**state, **weights})
    return learner


__all__ = [
    "Query", "Study", "StudyConfig", "learner_checkpoint", "left_side", "load_checkpoint", "pool_identity",
    "seeded_learner",
]  # fmt: skip
