"""A round's posterior draws and scoring as Ray tasks on an existing cluster.

With ``torchpref study serve --ray-address ADDR`` the round worker tells each due learner its
new answers as usual, then sends the learners' states (:func:`learner_checkpoint`, a few tens
of KB each) to Ray in at most as many tasks as the cluster has CPUs. Each task restores its
learners (:func:`load_checkpoint`, digests checked), asks their next batches together
(:func:`~torchpref.learner.batched.ask_together`: the posteriors drawn and the pool scored)
and returns each batch with the learner's state after it; the worker restores the learners
from those states and stores the batches as it would its own. A learner's random streams
travel in its state, so every participant gets the very queries the local path gives.

A task opens the study's pool by its path: the cluster's nodes must see the pool folder at the
same path (the machine itself, or a shared filesystem). Each Ray worker process keeps the pools
it loaded.
"""

from __future__ import annotations

from typing import Any

_OPENED: dict[tuple[str, str], tuple[Any, Any]] = {}  # (config JSON, device) -> (config, pool)


def _opened(config_json: str, device: str):
    key = (config_json, device)
    if key not in _OPENED:
        from ..pool import QueryPool
        from .config import StudyConfig

        config = StudyConfig.from_json(config_json)
        _OPENED[key] = (config, QueryPool.load(config.pool))
    return _OPENED[key]


def ask_remote(config_json: str, device: str, states: list[tuple[int, str, str, bytes]], sizes: list[int]):
    """The Ray task: restore the learners, ask their next batches together, return them.

    Args:
        config_json: the study's configuration (:meth:`StudyConfig.to_json`).
        device: where the learners compute.
        states: per learner ``(seed, where, meta JSON, safetensors bytes)``.
        sizes: the batch size each learner owes.

    Returns:
        Per learner ``(learner ids, pool indices, (answered, meta JSON, safetensors bytes))``:
        the batch and the learner's state after asking it.
    """
    import torch

    from ..learner.batched import ask_together
    from .study import learner_checkpoint, load_checkpoint, seeded_learner

    torch.set_num_threads(1)
    config, pool = _opened(config_json, device)
    learners = [
        load_checkpoint(seeded_learner(config, pool, seed, device), meta, tensors, where)
        for seed, where, meta, tensors in states
    ]
    batches = ask_together(learners, sizes, config.population_scoring())
    return [
        (batch.ids.tolist(), batch.indices.tolist(), learner_checkpoint(learner))
        for learner, batch in zip(learners, batches)
    ]


def ask_on_ray(study, participants, learners, sizes, address: str, tasks: int | None = None):
    """The next batches of ``learners`` (told every answer), asked as Ray tasks.

    Args:
        study: the open study.
        participants: each learner's participant.
        learners: the learners, told their answers.
        sizes: the batch size each owes.
        address: the Ray cluster (``host:port`` of its head).
        tasks: the most tasks of one round (default: the cluster's CPUs).

    Returns:
        Per learner ``(learner ids, pool indices, learner)``: the batch and the learner in its
        state after asking it (restored from the task's state, digests checked).
    """
    from ..workers import run_ray
    from .study import learner_checkpoint

    if tasks is None:
        tasks = _cluster_cpus(address)
    n = len(learners)
    tasks = max(1, min(tasks, n))
    bounds = [round(i * n / tasks) for i in range(tasks + 1)]
    config_json, device = study.config.to_json(), str(study.device)
    calls = []
    for lo, hi in zip(bounds, bounds[1:]):
        states = []
        for participant, learner in zip(participants[lo:hi], learners[lo:hi]):
            _, meta, tensors = learner_checkpoint(learner)
            states.append((participant.seed, f"the learner state of {participant.id}", meta, tensors))
        calls.append((config_json, device, states, list(sizes[lo:hi])))
    results: dict[int, list] = {}
    run_ray(ask_remote, calls, tasks, results.__setitem__, address=address)
    out = []
    for i, (lo, hi) in enumerate(zip(bounds, bounds[1:])):
        for participant, (ids, indices, (_, meta, tensors)) in zip(participants[lo:hi], results[i]):
            out.append((ids, indices, study.restore_learner(participant, meta, tensors)))
    return out


def _cluster_cpus(address: str) -> int:
    import ray

    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


__all__ = ["ask_on_ray", "ask_remote"]
