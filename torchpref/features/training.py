"""Training learned feature maps from preference answers (Bradley-Terry) and self-supervision.

One ensemble member is a feature map ``f_theta`` plus a linear head ``w``: the reward of a
trajectory is ``r(xi) = w . f_theta(xi)`` and an answer ``I`` to a pair ``(A, B)`` has
``P(I) = sigmoid(I (r(A) - r(B)))``. Members differ by initialisation and by a bootstrap
resample of the answers; each stops early on its own held-out split of them.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchpref.parallel import run_tasks

from .maps import LearnedFeatures, step_mask
from .trajectories import TrajectoryBatch, TrajectorySource


@dataclass(frozen=True)
class TrainConfig:
    """How a member is fitted to the answers.

    Attributes:
        epochs: most full-batch Adam steps per update.
        lr: Adam's learning rate.
        weight_decay: L2 penalty on all parameters (keeps ``|w|`` finite on separable answers).
        holdout: share of the answers held out for early stopping (none below 5 answers).
        patience: steps without a better held-out loss before stopping.
        bootstrap: resample the training answers with replacement (per member).
        scale_lr: Adam's learning rate of the head's log-length (:class:`Member`).
    """

    epochs: int = 200
    lr: float = 1e-2
    weight_decay: float = 1e-3
    holdout: float = 0.2
    patience: int = 25
    bootstrap: bool = True
    scale_lr: float = 0.1


class Member(nn.Module):
    """A feature map and its reward head: ``r(xi) = w . f(xi)`` with ``w = exp(log_scale) v``.

    The head's length is a separate parameter in log space (trained at a higher rate, without
    weight decay): answers of a rational user need ``|w|`` in the tens when the features
    vary by tenths, which small Adam steps on ``v`` alone take thousands of steps to reach.

    Args:
        net: the learned :class:`~torchpref.features.maps.LearnedFeatures`.
    """

    def __init__(self, net: LearnedFeatures):
        super().__init__()
        self.net = net
        self.head = nn.Linear(net.feature_dim, 1, bias=False)
        self.log_scale = nn.Parameter(torch.zeros(()))

    @property
    def weight(self) -> Tensor:
        """``[d]`` the head's weights ``w`` (scale included), detached."""
        return (self.log_scale.exp() * self.head.weight[0]).detach()

    def reward(self, states: Tensor, actions: Tensor | None = None, lengths: Tensor | None = None) -> Tensor:
        """``[N]`` float32 rewards of the trajectories ``states [N, T, s]``."""
        return self.log_scale.exp() * self.head(self.net(states, actions, lengths))[:, 0]


def bradley_terry_loss(diff: Tensor, answers: Tensor, weights: Tensor | None = None) -> Tensor:
    """Mean ``-log sigmoid(I (r(A) - r(B)))`` over the non-tie answers.

    Args:
        diff: ``[n]`` reward differences ``r(A) - r(B)``.
        answers: ``[n]`` +1 / -1 (0: a tie, left out).
        weights: ``[n]`` float answer weights (a bootstrap's counts), or None (all 1).
    """
    keep = answers != 0
    if weights is not None:
        keep = keep & (weights > 0)
    if not bool(keep.any()):
        return diff.sum() * 0.0
    losses = F.softplus(-answers[keep].to(diff) * diff[keep])
    if weights is None:
        return losses.mean()
    w = weights[keep].to(diff)
    return (losses * w).sum() / w.sum()


def extend_roles(
    roles: tuple[Tensor, Tensor] | None, n: int, config: TrainConfig, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """Each answer's fixed role for one member, drawn once when the answer arrives.

    An answer is held out for early stopping with probability ``config.holdout``; a training
    answer's weight is a Poisson(1) bootstrap count (1 without ``config.bootstrap``). Keeping the
    roles fixed matters for warm starts: a fresh split each update would score a member on
    answers it was trained on before, and early stopping would keep its old parameters.

    Args:
        roles: ``(held [m] bool, weight [m] float32)`` of the first ``m <= n`` answers, or None.
        n: answers now.
        config: the fitting options.
        generator: the member's stream (CPU); only the ``n - m`` new answers draw from it.

    Returns:
        ``(held [n] bool, weight [n] float32)``.
    """
    held, weight = roles if roles is not None else (torch.zeros(0, dtype=torch.bool), torch.zeros(0))
    new = n - held.numel()
    if new > 0:
        held = torch.cat([held, torch.rand(new, generator=generator) < config.holdout])
        counts = torch.poisson(torch.ones(new), generator=generator) if config.bootstrap else torch.ones(new)
        weight = torch.cat([weight, counts])
    return held[:n], weight[:n]


def _role_indices(held: Tensor, weight: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Train indices, their weights and held-out indices; no held-out split below 5 answers."""
    n = held.numel()
    if n < 5 or bool(held.all()):
        held = torch.zeros_like(held)
    train = (~held).nonzero().reshape(-1)
    w = weight[train]
    if not bool((w > 0).any()):
        w = torch.ones_like(w)
    return train, w, held.nonzero().reshape(-1)


def train_member(
    member: Member,
    source: TrajectorySource,
    pairs: Tensor,
    answers: Tensor,
    config: TrainConfig,
    generator: torch.Generator,
    device: str | torch.device | None = None,
    roles: tuple[Tensor, Tensor] | None = None,
) -> dict[str, float]:
    """Fit ``member`` (warm: from its current parameters) to answered pairs.

    Args:
        member: the member to train in place.
        source: the pool's trajectories.
        pairs: ``[n, 2]`` int64 trajectory rows of the answered queries (A, B).
        answers: ``[n]`` +1 (A preferred) / -1 (B).
        config: the fitting options.
        generator: the member's split and bootstrap stream (CPU), used without ``roles``.
        device: where the trajectories are put (that of the member).
        roles: ``(held [n] bool, weight [n] float32)`` from :func:`extend_roles`: fixed
            held-out answers and bootstrap weights; None: a fresh draw of them from ``generator``.

    Returns:
        ``{"loss", "val_loss", "val_accuracy", "epochs"}`` at the kept (best held-out) step;
        ``val_*`` are NaN without a held-out split.
    """
    if roles is None:
        roles = extend_roles(None, answers.numel(), config, generator)
    train, weights, val = _role_indices(*roles)
    rows, inverse = torch.unique(pairs.cpu().reshape(-1), return_inverse=True)
    inverse = inverse.reshape(-1, 2)
    states, actions, lengths = source.take(rows, device)
    y = answers.cpu().to(torch.float32)
    dev = states.device
    ia, ib, yt = inverse[train, 0].to(dev), inverse[train, 1].to(dev), y[train].to(dev)
    va, vb, yv = inverse[val, 0].to(dev), inverse[val, 1].to(dev), y[val].to(dev)
    wt = weights.to(dev)
    rest = [p for name, p in member.named_parameters() if name != "log_scale"]
    opt = torch.optim.Adam(
        [
            {"params": rest, "weight_decay": config.weight_decay},
            {"params": [member.log_scale], "lr": config.scale_lr, "weight_decay": 0.0},
        ],
        lr=config.lr,
    )
    best, best_state, since, stats = math.inf, None, 0, {}
    member.train()
    for epoch in range(config.epochs):
        # one forward per step: the held-out score is that of the parameters before the step
        r = member.reward(states, actions, lengths)
        loss = bradley_terry_loss(r[ia] - r[ib], yt, wt)
        with torch.no_grad():
            if val.numel():
                dv = r[va] - r[vb]
                score = float(bradley_terry_loss(dv, yv))
                acc = float(((dv >= 0).float() * 2 - 1 == yv).float().mean())
            else:
                score, acc = float(loss.detach()), math.nan
        if score < best - 1e-6:
            best, since = score, 0
            best_state = copy.deepcopy(member.state_dict())
            stats = {"loss": float(loss.detach()), "val_loss": score if val.numel() else math.nan,
                     "val_accuracy": acc, "epochs": float(epoch)}  # fmt: skip
        else:
            since += 1
            if since >= config.patience:
                break
        opt.zero_grad()
        loss.backward()
        opt.step()
    if best_state is not None:
        member.load_state_dict(best_state)
    member.eval()
    return stats


def pretrain(
    net: LearnedFeatures,
    source: TrajectorySource,
    generator: torch.Generator,
    rows: int = 2048,
    epochs: int = 200,
    lr: float = 1e-2,
    device: str | torch.device | None = None,
) -> float:
    """Self-supervised pre-training on unlabelled trajectories: predict simple statistics.

    A linear decoder of ``f(xi)`` predicts the mean and the standard deviation over time of each
    normalised input channel and its final value, so the features start out summarising the
    trajectory. Trains ``net`` in place on ``rows`` random trajectories of ``source``.

    Returns:
        The final mean squared error.
    """
    pick = torch.randperm(len(source), generator=generator)[:rows]
    states, actions, lengths = source.take(pick, device)
    with torch.no_grad():
        x, mask = net.prepare_inputs(states, actions, lengths)
        m = mask[..., None]
        count = m.sum(1).clamp_min(1.0)
        mean = (x * m).sum(1) / count
        std = (((x - mean[:, None]) ** 2 * m).sum(1) / count).sqrt()
        last = x[torch.arange(x.shape[0], device=x.device), (lengths.to(x.device) - 1).clamp_min(0)]
        target = torch.cat([mean, std, last], -1)
        target = (target - target.mean(0)) / target.std(0).clamp_min(1e-6)
    with torch.random.fork_rng(devices=[]):  # the decoder's initialisation from `generator` too
        torch.manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
        decoder = nn.Linear(net.feature_dim, target.shape[1]).to(x.device)
    opt = torch.optim.Adam([*net.parameters(), *decoder.parameters()], lr=lr)
    loss = torch.zeros(())
    for _ in range(epochs):
        loss = F.mse_loss(decoder(net(states, actions, lengths)), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach())


# Trajectories per net call: small enough that the per-step activations ([rows x T, hidden])
# stay in the CPU's cache, which makes the forward two to three times faster than 8192 rows.
NET_ROWS = 1024


@torch.no_grad()
def embed_many(
    nets: list[nn.Module],
    source: TrajectorySource,
    device=None,
    chunk: int | None = None,
    workers: int | None = None,
) -> Tensor:
    """``[E, N, d]`` float32 features of ``source`` under each of E nets, in one pass over the chunks.

    Each chunk of trajectories is simulated (or read) once and fed to every net; on the CPU the
    nets run side by side on ``workers`` threads (:func:`torchpref.parallel.run_tasks`).
    """
    for net in nets:
        net.eval()
    parts = []
    for _, batch in source.chunks(device, chunk):
        n = batch[0].shape[0]
        step = NET_ROWS if batch[0].device.type == "cpu" else max(n, 1)
        starts = range(0, n, step)
        tasks = [functools.partial(_embed_rows, net, batch, i, step) for net in nets for i in starts]
        done = run_tasks(tasks, workers, batch[0].device)
        k = len(starts)
        parts.append(torch.stack([torch.cat(done[e * k : (e + 1) * k]) for e in range(len(nets))]))
    return torch.cat(parts, 1)


def _embed_rows(net: nn.Module, batch: TrajectoryBatch, start: int, rows: int) -> Tensor:
    """``[rows, d]`` features of the batch's trajectories ``start : start + rows``."""
    states, actions, lengths = batch
    part = slice(start, start + rows)
    with torch.no_grad():  # grad mode is per thread: a worker's is on
        return net(states[part], None if actions is None else actions[part], lengths[part]).float()


def embed(
    net: nn.Module,
    source: TrajectorySource,
    device=None,
    chunk: int | None = None,
    workers: int | None = None,
) -> Tensor:
    """``[N, d]`` float32 features of all of ``source``'s trajectories, chunk by chunk on ``device``."""
    return embed_many([net], source, device, chunk, workers)[0]


__all__ = [
    "Member",
    "TrainConfig",
    "bradley_terry_loss",
    "embed",
    "embed_many",
    "extend_roles",
    "pretrain",
    "step_mask",
    "train_member",
]
