"""The ensemble's parts that need no learner: members, held-out pairs, disagreement, ranks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..features.maps import ResidualFeatures, make_feature_net
from ..features.training import Member
from ..features.trajectories import TrajectorySource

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
    from ..parallel import run_tasks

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
    "ensemble_disagreement",
    "ensemble_information_gain",
    "seeded_member",
    "spearman",
]
