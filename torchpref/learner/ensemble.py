"""The ensemble's parts that need no learner: members and their training, held-out pairs, scales, scores."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..features.maps import ResidualFeatures, make_feature_net
from ..features.training import Member, TrainConfig, choose_steps, extend_roles, fold_curves, train_member
from ..features.trajectories import TrajectorySource
from ..parallel import run_tasks

if TYPE_CHECKING:
    from ..envs import Task


@dataclass(frozen=True)
class HeldOut:
    """Held-out pairs (not in the pool) to measure the learned reward on.

    Attributes:
        source: their trajectories; pair ``h`` is rows ``(2 h, 2 h + 1)``.
        psi: ``[H, d]`` the pairs' true feature differences (the task's features).
        phi: ``[2 H, d]`` each trajectory's true features (for rank correlation).
    """

    source: TrajectorySource
    psi: Tensor
    phi: Tensor

    @classmethod
    def sample(cls, task: Task, size: int, seed: int, chunk: int = 8192, true_features=None) -> HeldOut:
        """``size`` independent pairs of ``task`` drawn from ``seed``.

        ``true_features``: a function ``(states, actions, lengths) -> [N, d']`` whose values
        replace the task's features in ``psi`` and ``phi`` (None: the task's features).
        """
        g = torch.Generator().manual_seed(int(seed))
        inputs = task.sample_inputs(2 * size, generator=g)
        pairs = torch.arange(2 * size).reshape(size, 2)
        source = TrajectorySource(inputs, pairs, task, chunk=chunk)
        if true_features is None:
            phi = task.features(inputs).float()
        else:
            phi = torch.cat([true_features(*batch).float() for _, batch in source.chunks("cpu")])
        return cls(source, phi[0::2] - phi[1::2], phi)


def seeded_member(net_name, in_dim, dim, normaliser, options, seed, residual=None) -> Member:
    """A fresh ensemble member: the named feature net initialised from ``seed``.

    ``residual = (task_map, mean, std)`` puts it beside the standardised task features
    (:class:`~torchpref.features.maps.ResidualFeatures`).
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = make_feature_net(net_name, in_dim, dim, normaliser=normaliser, **options)
        if residual is not None:
            net = ResidualFeatures(residual[0], net, residual[1], residual[2])
        return Member(net)


def train_members(
    members: list[Member],
    answered: TrajectorySource,
    pairs: Tensor,
    answers: Tensor,
    config: TrainConfig,
    device: str | torch.device,
    workers: int | None,
    *,
    streams: list[torch.Generator],
    roles: list,
    initial: list[dict[str, Tensor]],
    steps: list[int | None],
    steps_n: list[int],
    cv_stats: list[dict[str, float]],
) -> list[dict[str, float]]:
    """Fit every member to the answers so far, side by side on the worker threads.

    Each member is trained by :func:`~torchpref.features.training.train_member` (single-threaded,
    so results do not depend on ``workers``). With every answer training every member
    (``config.holdout = 0``), the number of steps is chosen again by K-fold only when there are
    none yet or the answers have grown by ``config.reselect`` since ``steps_n[e]``; otherwise
    member e is refitted for ``steps[e]`` steps from ``initial[e]``. With
    ``config.shared_folds`` (the default) the choice is made once for the ensemble: one K-fold
    split of the answers (drawn from ``streams[0]``), fold ``j mod K`` fitted by member
    ``j mod E`` from its initialisation for ``j < max(E, K)``, all side by side, and every
    member refitted for the steps of the mean curve (:func:`~torchpref.features.training.choose_steps`);
    otherwise each member makes its own K-fold choice. The lists after ``workers`` are the
    learner's per-member state, updated in place.

    Args:
        members: the E members, trained in place.
        answered: the answered queries' trajectories.
        pairs: ``[n, 2]`` int64 rows of ``answered`` of each answered query (A, B).
        answers: ``[n]`` +1 / -1.
        config: the fitting options.
        device: where the members compute.
        workers: threads.
        streams: each member's training stream (folds; split and bootstrap).
        roles: each member's fixed held-out answers and weights (:func:`extend_roles`), or None.
        initial: each member's initial ``state_dict`` (refits start from it).
        steps: each member's chosen number of Adam steps (None: not chosen yet).
        steps_n: the answers there were when each member's steps were chosen.
        cv_stats: each member's cross-validated loss and accuracy at that choice.

    Returns:
        Each member's training statistics (those of :func:`train_member`).
    """
    n = answers.numel()
    for e, g in enumerate(streams):
        roles[e] = extend_roles(roles[e], n, config, g)
    every = config.holdout == 0
    choose = [every and (s is None or n >= config.reselect * max(m, 1)) for s, m in zip(steps, steps_n)]
    shared = None  # (steps, cross-validated stats) chosen once for every member
    trainable = any(p.requires_grad for p in members[0].net.parameters())
    if every and config.shared_folds and any(choose) and trainable:
        choose = [True] * len(members)
        shared = (config.min_steps, {"val_loss": math.nan, "val_accuracy": math.nan})
        k = config.folds
        if k >= 2 and n >= 2 * k:
            order = torch.randperm(n, generator=streams[0])  # one split for the whole ensemble
            fits, count = [], max(len(members), k)  # fold j mod k by member j mod E, for j < count
            for e, m in enumerate(members):
                folds = [j % k for j in range(e, count, len(members))]
                args = (m, answered, pairs, answers, config, order, folds, device, initial[e], roles[e])
                fits.append(functools.partial(fold_curves, *args))
            shared = choose_steps([c for done in run_tasks(fits, workers, device) for c in done], config)
    calls = []
    for e, (member, g) in enumerate(zip(members, streams)):
        if shared is not None:
            extra = {"initial": initial[e], "steps": shared[0]}
        else:
            extra = {"initial": initial[e], "steps": None if choose[e] else steps[e]} if every else {}
        calls.append(
            functools.partial(
                train_member, member, answered, pairs, answers, config, g, device, roles[e], **extra
            )
        )
    stats = run_tasks(calls, workers, device)
    if shared is not None:
        for row in stats:
            row.update(shared[1])
    if every:
        for e, row in enumerate(stats):
            steps[e] = int(row["epochs"])
            if choose[e]:
                steps_n[e] = n
                cv_stats[e] = {k: row[k] for k in ("val_loss", "val_accuracy")}
            else:
                row.update(cv_stats[e])
    return stats


def column_scales(diff: Tensor, learned: int, ratio: float) -> Tensor:
    """``[E, d]`` how each member's psi columns are scaled for the sampler's unit-ball prior.

    All 1, except for residual features' last ``learned`` (learned) columns: scaled to
    ``ratio`` (``sqrt(head_decay / learned_decay)``) times the task columns' mean
    root-mean-square over the pool's pairs, so that the posterior has the tighter prior on the
    learned part that training has.

    Args:
        diff: ``[E, K, d]`` each member's feature differences over the pool's pairs.
        learned: columns of the learned part (0: none, all 1).
        ratio: the learned part's prior standard deviation relative to the task features'.
    """
    col = torch.ones(diff.shape[0], diff.shape[2], device=diff.device)
    if learned:
        dt = diff.shape[2] - learned
        rms = diff.pow(2).mean(1).sqrt().clamp_min(1e-12)  # [E, d]
        col[:, dt:] = ratio * rms[:, :dt].mean(1, keepdim=True) / rms[:, dt:]
    return col


def reward_spread(f: Tensor, w: Tensor, learned: int = 0) -> tuple[Tensor, float | None]:
    """Each member's reward spread over trajectories, and the learned part's share of its variance.

    The spread is the common scale of the members' rewards. With residual features (``learned``
    learned columns last), the share is ``Var(w_g . g) / (Var(w_phi . phi) + Var(w_g . g))``
    averaged over the members.

    Args:
        f: ``[E, N, d]`` each member's features of N trajectories.
        w: ``[E, d]`` each member's head.
        learned: columns of the learned part (0: none, share None).

    Returns:
        ``(std [E], share)``.
    """
    r = torch.einsum("end,ed->en", f, w)
    std = r.std(1).clamp_min(1e-12)
    if not learned:
        return std, None
    dt = f.shape[2] - learned
    task = torch.einsum("end,ed->en", f[..., :dt], w[:, :dt]).var(1)
    part = torch.einsum("end,ed->en", f[..., dt:], w[:, dt:]).var(1)
    return std, float((part / (task + part).clamp_min(1e-12)).mean())


def binary_entropy(p: Tensor) -> Tensor:
    """Binary entropy (nats) of ``p``, elementwise."""
    q = p.double().clamp(1e-12, 1 - 1e-12)
    return -(q * q.log() + (1 - q) * (1 - q).log())


def ensemble_disagreement(psi_members: Tensor, samples: Tensor, beta: float, chunk: int = 8192) -> Tensor:
    """``[K]`` how much the members disagree on ``P(A over B)``: ``H[E_e pbar_e] - E_e H[pbar_e]``.

    ``pbar_e = E_w sigmoid(beta w . psi_e)`` over member e's samples. Added to the mean of the
    members' own information gains it gives the ensemble's information gain
    ``H[E_e E_w p] - E_e E_w H[p]``.

    Args:
        psi_members: ``[E, K, d]`` each member's psi.
        samples: ``[E, M, d]`` each member's weight samples.
        beta: the rationality.
        chunk: rows scored at once.
    """
    out = []
    for start in range(0, psi_members.shape[1], chunk):
        part = psi_members[:, start : start + chunk]
        pbar = torch.sigmoid(beta * torch.einsum("ekd,emd->ekm", part, samples.to(part))).mean(-1)  # [E, k]
        out.append(binary_entropy(pbar.mean(0)) - binary_entropy(pbar).mean(0))
    return torch.cat(out).to(psi_members.dtype)


def ensemble_information_gain(
    psi_members: Tensor,
    samples: Tensor,
    beta: float,
    disagreement: bool = True,
    chunk: int = 1024,
    workers: int | None = None,
) -> Tensor:
    """``[K]`` information gain about the answer under the softmax model, in one pass over the samples.

    With ``disagreement``, the ensemble's own information gain ``H[E_e pbar_e] - E_e E_w H[p]``
    (``p = sigmoid(beta w . psi_e)``, ``pbar_e = E_w p`` over member e's samples): the mean of
    the members' own information gains plus :func:`ensemble_disagreement`. Without it, the mean
    of the members' own gains ``E_e (H[pbar_e] - E_w H[p])``. Both come from the same two sums
    per member and query, ``sum_w p`` and ``sum_w H[p]``, so the members' products
    ``beta w . psi_e`` are formed once.

    Args:
        psi_members: ``[E, K, d]`` float each member's psi.
        samples: ``[E, M, d]`` each member's weight samples.
        beta: the rationality.
        disagreement: add the members' disagreement (the ensemble's information gain).
        chunk: rows scored at once.
        workers: threads (chunks run side by side, each single-threaded).
    """
    E, K, _ = psi_members.shape
    weights = (beta * samples.to(psi_members)).transpose(1, 2).contiguous()  # [E, d, M]
    M = weights.shape[2]

    def part(start: int) -> Tensor:
        rows = psi_members[:, start : start + chunk]
        y = torch.empty(rows.shape[1], M, dtype=rows.dtype, device=rows.device)
        u = torch.empty_like(y)
        stats = torch.empty(2, E, rows.shape[1], dtype=torch.float64, device=rows.device)
        for e in range(E):
            torch.matmul(rows[e], weights[e], out=y)
            stats[0, e] = torch.sigmoid(y, out=u).sum(-1)
            # H(sigmoid(y)) = |y| s - log(1 - s) with s = sigmoid(-|y|) <= 1/2 (no cancellation)
            torch.sigmoid(y.abs_().neg_(), out=u)
            entropy = torch.mul(y, u).sum(-1).neg_()  # y holds -|y| here
            stats[1, e] = entropy.sub_(u.neg_().log1p_().sum(-1))
        return stats

    with torch.no_grad():
        stats = torch.cat(
            run_tasks([lambda s=s: part(s) for s in range(0, K, chunk)], workers, psi_members.device), -1
        )
    pbar = stats[0] / M  # [E, K]
    conditional = (stats[1] / M).mean(0)
    first = binary_entropy(pbar.mean(0)) if disagreement else binary_entropy(pbar).mean(0)
    return (first - conditional).to(psi_members.dtype)


def spearman(a: Tensor, b: Tensor) -> float:
    """Spearman rank correlation of two ``[n]`` vectors (no tie correction)."""
    ra = a.argsort().argsort().double()
    rb = b.argsort().argsort().double()
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra @ rb) / (ra.norm() * rb.norm()).clamp_min(1e-12))


__all__ = [
    "HeldOut",
    "binary_entropy",
    "column_scales",
    "ensemble_disagreement",
    "ensemble_information_gain",
    "reward_spread",
    "seeded_member",
    "spearman",
    "train_members",
]
