"""A round's posterior draws and scoring on an existing Ray cluster, the learners kept there.

With ``torchpref study serve --ray-address ADDR`` the round worker starts one Ray actor per CPU
free on the cluster (:class:`RoundShard`), each holding the learners of a share of the
participants (:class:`RayRounds`, which also decides how many shards a round uses). A
participant's learner lives in one shard from their first batch on, so a round sends each due
participant's shard only the answers that participant gave since their last batch; the shard
tells its learner those answers, asks the next batches of all its due learners together
(:func:`~torchpref.learner.batched.ask_together`: the posteriors drawn and the pool scored) and
returns each batch with the learner's state after it
(:func:`~torchpref.study.study.learner_checkpoint`). The worker stores those very states with
the batches, and loads them into its own copy of each learner (digests checked), which it keeps
as the local path does: for telling answers, a study's last checkpoint, and whenever a shard
must be sent a whole state.

A participant's first batch is drawn at random (there is no posterior to draw, no pool to
score), so the worker draws it itself; the learner goes to a shard with the second. A whole
state (instead of the new answers) goes to a shard then, for a learner that the worker
restored or rebuilt (after a restart, a failed round, a batch refused as stale), for one that
a round moves to another shard, and when a shard was lost (a new actor then takes its place).
A learner's random streams live in the learner, so every participant gets the very queries and
states the local path gives.

While the cluster has no free CPU for a shard (at the start, or for a lost shard's
replacement), no shard is started, since one would wait for its CPU for ever: :class:`NoFreeCPU`
says so, and the scheduler runs the rounds in the worker meanwhile (the very same batches).

A shard opens the study's pool by its path: the cluster's nodes must see the pool folder at the
same path (the machine itself, or a shared filesystem).
"""

from __future__ import annotations

import hashlib
import math
import time
from typing import Any

from ..errors import TorchprefError

_OPENED: dict[tuple[str, str], tuple[Any, Any]] = {}  # (config JSON, device) -> (config, pool)
TOLD, STATE = "told", "state"  # what a request sends: the new answers, or a whole state
MISS = "miss"  # a shard's reply for a learner it does not hold in the state named
PER_SHARD = 16
"""Participants per shard before a round uses one more, until the shards' own times say: a
shard's posterior draw has a fixed cost (its sampler's steps) of about as much as this many
participants' part of a round (measured here: 0.2 to 0.35 s fixed, 9 to 22 ms a participant)."""


RELEASE_S = 10.0
"""How long a lost shard's replacement waits for Ray to show its CPUs free again (seconds)."""


class NoFreeCPU(TorchprefError, RuntimeError):
    """The Ray cluster has too few free CPUs for the round shards (its message names them)."""


def _opened(config_json: str, device: str):
    key = (config_json, device)
    if key not in _OPENED:
        from ..pool import QueryPool
        from .config import StudyConfig

        config = StudyConfig.from_json(config_json)
        _OPENED[key] = (config, QueryPool.load(config.pool))
    return _OPENED[key]


def state_key(meta: str) -> str:
    """The name of a learner state: SHA-256 of its checkpoint JSON (which holds its tensors' digests)."""
    return hashlib.sha256(meta.encode()).hexdigest()


class RoundShard:
    """The learners of a share of the participants, on a Ray worker (one actor per shard).

    Each participant's learner object here is built once from their seed; a state sent whole
    is loaded into it (a learner's :meth:`load_state_dict` replaces all of its state).

    Args:
        config_json: the study's configuration (:meth:`StudyConfig.to_json`).
        device: where the learners compute.
    """

    def __init__(self, config_json: str, device: str):
        import torch

        from ..learner.batched import ask_together
        from .study import seeded_learner

        torch.set_num_threads(1)
        self.config, self.pool = _opened(config_json, device)
        self.device = device
        self.learners: dict[str, Any] = {}  # participant -> their learner object here
        self.keys: dict[str, str] = {}  # participant -> the state key their learner is in
        # warm up before the first round: the pool's first learner and its first batch
        self._probe = seeded_learner(self.config, self.pool, 0, device)
        (batch,) = ask_together([self._probe], [1], self.config.population)
        self._probe.tell(batch.ids, [1])

    def prime(self) -> None:
        """Warm up a posterior draw and scoring (their first calls in a process are the slowest).

        Sent after the first round (whose batches are drawn at random and need neither), so that
        the shard's first real draw is as quick as the rest.
        """
        from ..learner.batched import ask_together

        if self._probe is not None:
            ask_together([self._probe], [1], self.config.population)
            self._probe = None

    def _learner(self, pid: str, seed: int):
        from .study import seeded_learner

        if pid not in self.learners:
            self.learners[pid] = seeded_learner(self.config, self.pool, seed, self.device)
        return self.learners[pid]

    def ask(self, requests: list[tuple], drop: list[str] = ()) -> tuple[list, dict[str, float]]:
        """Tell each request's learner its new answers and ask the next batches together.

        Args:
            requests: per learner ``(participant, seed, kind, payload, b)``: kind :data:`TOLD`
                (payload ``(state key, learner ids, outcomes)``: the answers to tell the
                learner held here in that state) or :data:`STATE` (payload ``(meta JSON,
                safetensors bytes)``: the learner's whole state, answers told, loaded into the
                participant's learner here, built from their seed the first time); ``b`` the
                batch size owed.
            drop: participants whose learners are no longer needed here.

        Returns:
            Per request :data:`MISS` (a :data:`TOLD` one whose learner is not held here in
            that state: nothing was done for it) or ``(learner ids, pool indices, (answered,
            meta JSON, safetensors bytes))``, the batch and the learner's state after it; and
            the seconds spent here (``tell``: telling or loading the learners, ``ask``,
            ``checkpoint``).
        """
        from ..learner.batched import ask_together
        from .study import learner_checkpoint, load_checkpoint

        for pid in drop:
            self.learners.pop(pid, None)
            self.keys.pop(pid, None)
        out: list = [MISS] * len(requests)
        chosen, learners, sizes = [], [], []
        began = time.perf_counter()
        try:
            for i, (pid, seed, kind, payload, b) in enumerate(requests):
                if kind == TOLD:
                    key, ids, outcomes = payload
                    if self.keys.get(pid) != key:
                        continue
                    learner = self.learners[pid]
                    del self.keys[pid]  # named again only in the state after this batch
                    if ids:
                        learner.tell(ids, outcomes)
                else:
                    self.keys.pop(pid, None)
                    learner = self._learner(pid, seed)
                    load_checkpoint(learner, payload[0], payload[1], f"the learner state of {pid}")
                chosen.append(i)
                learners.append(learner)
                sizes.append(b)
            told = time.perf_counter()
            batches = ask_together(learners, sizes, self.config.population_scoring()) if learners else []
        except Exception:
            for i in chosen:  # told or loaded, not asked: none of them is in a state named any more
                self.keys.pop(requests[i][0], None)
            raise
        asked = time.perf_counter()
        for i, learner, batch in zip(chosen, learners, batches):
            checkpoint = learner_checkpoint(learner)
            self.keys[requests[i][0]] = state_key(checkpoint[1])
            out[i] = (batch.ids.tolist(), batch.indices.tolist(), checkpoint)
        times = {"tell": told - began, "ask": asked - told, "checkpoint": time.perf_counter() - asked}
        return out, times


class RayRounds:
    """The round worker's side of the shards: which learner lives where, and what each holds.

    A round of ``n`` participants uses ``ceil(n / per_shard)`` shards (at most all of them):
    a shard's draw costs about as much for one participant as for tens, so a small round goes
    to one shard, the one that holds most of its participants' learners, and the others' are
    sent to it whole (each shard keeps its learner objects, so that costs a state's load, not a
    learner's build); a large round is shared out evenly. Unless ``per_shard`` is given, it is
    the shards' measured fixed time over their time per participant (a least-squares fit of
    their recent calls, :class:`~torchpref.study.scheduler.RoundTimes`), :data:`PER_SHARD`
    before that fit has two sizes of call to go on.

    Args:
        study: the open study.
        address: the Ray cluster (``host:port`` of its head).
        shards: how many shards (default: the cluster's free CPUs over ``cpus``).
        cpus: the CPUs each shard (a Ray actor) holds.
        per_shard: participants per shard before a round uses one more (None: measured).
        times: where the shards' call times go and are fitted (a
            :class:`~torchpref.study.scheduler.RoundTimes`; None: :data:`PER_SHARD` throughout).

    Raises:
        NoFreeCPU: the cluster has fewer free CPUs than the shards need (``shards * cpus``,
            or ``cpus`` for one), rather than start shards that would wait for them; from
            :meth:`ask` likewise when a lost shard's CPU was taken before its replacement.
    """

    def __init__(
        self,
        study,
        address: str,
        shards: int | None = None,
        cpus: float = 1.0,
        per_shard: int | None = None,
        times=None,
    ):
        import ray

        from ..workers import join_ray

        join_ray(address)  # this process's SIGTERM and Ctrl-C handlers kept: see join_ray
        self.study = study
        self.config_json, self.device = study.config.to_json(), str(study.device)
        self.population = study.config.population_scoring()
        self.address, self.cpus = address, cpus
        free = ray.available_resources().get("CPU", 0.0)  # another job's tasks may hold some
        if shards is None:
            shards = int(free // cpus)
        self._check_free(max(shards, 1), free)
        self.fixed_per_shard = None if per_shard is None else max(1, int(per_shard))
        self.shard_times = times  # the shards' calls: participants, seconds
        self._actor = ray.remote(num_cpus=cpus)(RoundShard)
        self.shards = [self._new_shard() for _ in range(max(1, shards))]  # they open the pool meanwhile
        self.home: dict[str, int] = {}  # participant -> the shard whose learner is their latest
        self.resident: dict[str, tuple[str, Any]] = {}  # participant -> (state key, our learner)
        self.drops: dict[int, list[str]] = {}  # shard -> participants to forget at its next call
        self.replaced = 0  # shards lost and started again
        self.moved = 0  # learners sent whole to another shard than their latest's
        self.sent = {TOLD: 0, STATE: 0}  # requests sent, by kind
        self.local = 0  # first batches drawn here (at random: no posterior, no scoring)
        self.misses = 0  # TOLD requests a shard could not serve (sent again whole)
        self.last: dict[str, float | int] = {}  # where the last ask's time went
        self._primed: set[int] = set()  # shards sent their warm-up draw

    @property
    def per_shard(self) -> float:
        """Participants per shard before a round uses one more (see the class)."""
        if self.fixed_per_shard is not None:
            return self.fixed_per_shard
        fit = None if self.shard_times is None else self.shard_times.fit()
        if fit is None or fit[0] <= 0 or fit[1] <= 0:
            return PER_SHARD
        return max(1.0, fit[0] / fit[1])

    def _new_shard(self):
        return self._actor.remote(self.config_json, self.device)

    def route(self, pids: list[str]) -> dict[str, int]:
        """The shard each of a round's participants goes to (new ones get their home here).

        ``k = ceil(n / per_shard)`` shards, those holding most of the round's learners; each
        takes at most ``ceil(n / k)``, keeping the learners it holds first.
        """
        n, count = len(pids), [0] * len(self.shards)
        k = max(1, min(len(self.shards), math.ceil(n / self.per_shard)))
        for pid in pids:
            if pid in self.home:
                count[self.home[pid]] += 1
        chosen = sorted(range(len(self.shards)), key=lambda s: (-count[s], s))[:k]
        target, load = -(-n // k), dict.fromkeys(chosen, 0)
        out, rest = {}, []
        for pid in pids:
            shard = self.home.get(pid)
            if shard in load and load[shard] < target:
                out[pid] = shard
                load[shard] += 1
            else:
                rest.append(pid)
        for pid in rest:
            out[pid] = min(chosen, key=lambda s: (load[s], s))
            load[out[pid]] += 1
            self.home.setdefault(pid, out[pid])
        return out

    def forget(self, pid: str) -> None:
        """The participant's learner is no longer needed on the cluster (they are done)."""
        self.resident.pop(pid, None)
        if self.home.pop(pid, None) is not None:
            for shard in range(len(self.shards)):  # any shard may hold an older learner of theirs
                self.drops.setdefault(shard, []).append(pid)

    def _request(self, participant, learner, told, b: int, shard: int, whole: bool = False) -> tuple:
        from .study import learner_checkpoint

        resident = self.resident.get(participant.id)
        if (
            not whole
            and resident is not None
            and resident[1] is learner
            and self.home[participant.id] == shard
        ):
            ids = [q.learner_id for q in told]
            return (participant.id, participant.seed, TOLD, (resident[0], ids, [q.outcome for q in told]), b)
        if self.home.get(participant.id, shard) != shard:
            self.moved += 1
        _, meta, tensors = learner_checkpoint(learner)
        return (participant.id, participant.seed, STATE, (meta, tensors), b)

    def ask(self, participants, learners, sizes, told) -> list[tuple[list[int], list[int], Any, tuple]]:
        """The next batches of ``learners`` (each told its answers, ``told[i]`` the latest), on the shards.

        Args:
            participants: each learner's participant.
            learners: the worker's learners, told every answer.
            sizes: the batch size each owes.
            told: the queries whose answers each learner was told for this batch.

        Returns:
            Per learner ``(learner ids, pool indices, learner, checkpoint)``: the batch, the
            worker's learner loaded with the state after it (digests checked) and that state
            (:func:`~torchpref.study.study.learner_checkpoint`'s triple). A first batch is
            drawn here (at random: there is nothing for a shard to draw or score), its
            checkpoint None (it is taken when the batch is stored).
        """
        import ray

        from ..learner.batched import ask_together
        from .study import load_checkpoint

        n = len(learners)
        results: list = [None] * n
        clock = time.perf_counter
        parts = ("local", "send", "wait", "load", "shard_tell", "shard_ask", "shard_checkpoint")
        spent = dict.fromkeys(parts, 0.0)
        first = {i for i in range(n) if learners[i].num_answered == 0 and learners[i].num_pending == 0}
        if first:  # a first batch is drawn at random: no posterior to draw, no pool to score
            began = clock()
            order = sorted(first)
            batches = ask_together([learners[i] for i in order], [sizes[i] for i in order], self.population)
            for i, batch in zip(order, batches):
                results[i] = (batch.ids.tolist(), batch.indices.tolist(), None)
            self.local += len(order)
            spent["local"] = clock() - began
        todo = [i for i in range(n) if i not in first]
        route = self.route([participants[i].id for i in todo])
        whole: set[int] = set()
        attempt, calls = 0, {}
        while todo:
            if attempt == 3:
                raise RuntimeError(f"the Ray shards did not take the batches of {len(todo)} participants")
            attempt += 1
            began = clock()
            groups: dict[int, list[int]] = {}
            for i in todo:
                groups.setdefault(route[participants[i].id], []).append(i)
            calls = {}
            for shard, group in groups.items():
                requests = [
                    self._request(participants[i], learners[i], told[i], sizes[i], shard, i in whole)
                    for i in group
                ]
                for request in requests:
                    self.sent[request[2]] += 1
                calls[shard] = self.shards[shard].ask.remote(requests, self.drops.pop(shard, []))
            sent = clock()
            spent["send"] += sent - began
            todo = []
            for shard, ref in calls.items():
                try:
                    replies, times = ray.get(ref)
                    if self.shard_times is not None:
                        self.shard_times.add(len(groups[shard]), sum(times.values()))
                    for k, v in times.items():
                        spent[f"shard_{k}"] = max(spent[f"shard_{k}"], v)  # the slowest shard's
                except ray.exceptions.RayActorError:  # the shard is gone: a new one, sent whole states
                    if attempt == 3:
                        raise
                    self._replace(shard)
                    todo += groups[shard]
                    whole.update(groups[shard])
                    continue
                for i, reply in zip(groups[shard], replies):
                    if reply == MISS:  # not held as we thought: send the whole state
                        self.misses += 1
                        todo.append(i)
                        whole.add(i)
                    else:
                        results[i] = reply
            spent["wait"] += clock() - sent
        began = clock()
        out = []
        for participant, learner, (ids, indices, checkpoint) in zip(participants, learners, results):
            if checkpoint is not None:
                _, meta, tensors = checkpoint
                load_checkpoint(learner, meta, tensors, f"the learner state of {participant.id}")
                self.resident[participant.id] = (state_key(meta), learner)
                self.home[participant.id] = route[participant.id]
            out.append((ids, indices, learner, checkpoint))
        spent["load"] = clock() - began
        for shard, actor in enumerate(self.shards):  # after the first round, before the next
            if shard not in self._primed:
                actor.prime.remote()
                self._primed.add(shard)
        self.last = {**spent, "shards_used": len(calls), "attempts": attempt}
        return out

    def close(self) -> None:
        """Stop the shards (their learners go with them); the cluster itself keeps running."""
        import contextlib

        import ray

        for actor in self.shards:
            with contextlib.suppress(Exception):
                ray.kill(actor, no_restart=True)
        self.shards, self.home, self.resident, self.drops, self._primed = [], {}, {}, {}, set()

    def _check_free(self, shards: int, free: float) -> None:
        """Raise :class:`NoFreeCPU` unless ``free`` CPUs hold ``shards`` shards.

        An actor without its CPUs would wait for them for ever, and the round with it.
        """
        import ray

        if shards * self.cpus <= free:
            return
        total = ray.cluster_resources().get("CPU", 0.0)
        nodes = sum(1 for node in ray.nodes() if node.get("Alive"))
        raise NoFreeCPU(
            f"the Ray cluster at {self.address} has no free CPU for the round shards ({shards} of "
            f"{self.cpus:g} CPU each): {free:g} of its {total:g} CPUs free, {nodes} node{'s' * (nodes != 1)}"
        )

    def _replace(self, shard: int) -> None:
        import contextlib

        import ray

        with contextlib.suppress(Exception):  # gone already, as a rule
            ray.kill(self.shards[shard], no_restart=True)
        deadline = time.monotonic() + RELEASE_S  # Ray gives a dead actor's CPUs back a moment later
        while (free := ray.available_resources().get("CPU", 0.0)) < self.cpus and time.monotonic() < deadline:
            time.sleep(0.05)
        self._check_free(1, free)  # else another job took its CPU: a new shard would wait for ever
        self.shards[shard] = self._new_shard()
        self._primed.discard(shard)
        self.replaced += 1
        self.drops.pop(shard, None)
        for pid in [p for p, s in self.home.items() if s == shard]:
            self.resident.pop(pid, None)


__all__ = ["MISS", "STATE", "TOLD", "NoFreeCPU", "RayRounds", "RoundShard", "state_key"]
