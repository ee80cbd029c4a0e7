"""Training learned feature maps from preference answers (Bradley-Terry) and self-supervision.

One ensemble member is a feature map ``f_theta`` plus a linear head ``w``: the reward of a
trajectory is ``r(xi) = w . f_theta(xi)`` and an answer ``I`` to a pair ``(A, B)`` has
``P(I) = sigmoid(I (r(A) - r(B)))``.

By default every member is trained on every answer (:func:`train_member`): members differ by
their initialisation and by the order in which their K folds take the answers; the number of
Adam steps is chosen by K-fold cross-validation on the answers (at least ``min_steps``), then
the member is refitted on all of them from its initialisation, and its head is fitted exactly
(a convex L2-penalised logistic regression) on the features the net then gives.
``TrainConfig(holdout=0.2, bootstrap=True, folds=0, exact_head=False)`` (:meth:`TrainConfig.legacy`)
is the earlier scheme: a Poisson(1) bootstrap of the answers and early stopping on a held-out
fifth of them, warm-started from the previous fit.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchpref.adam import Adam
from torchpref.parallel import run_tasks

from .maps import LearnedFeatures, step_mask
from .trajectories import TrajectoryBatch, TrajectorySource


@dataclass(frozen=True)
class TrainConfig:
    """How a member is fitted to the answers.

    Attributes:
        epochs: most full-batch Adam steps per update.
        lr: Adam's learning rate.
        weight_decay: L2 penalty on the net's parameters (Adam's weight decay).
        holdout: share of the answers held out for early stopping (none below 5 answers);
            0 (the default): every answer trains every member.
        patience: steps without a better held-out loss before stopping (with ``holdout``; in
            the K-fold choice, a fold stops after this many steps without a better score).
        bootstrap: weight the training answers by a Poisson(1) count per member and answer.
        scale_lr: Adam's learning rate of the head's log-length (:class:`Member`).
        folds: K of the K-fold choice of the number of steps (``holdout = 0`` only; 0: always
            ``epochs`` steps).
        min_steps: fewest Adam steps of a refit.
        exact_head: after the steps, fit the head exactly on the fixed features (``holdout = 0``).
        head_decay: precision of the Gaussian prior on the head's weights, relative to the
            features' spread (an L2 penalty ``head_decay m_j / 2 w_j^2`` added to the summed
            loss, with ``m_j`` the mean square of feature j's differences over the answered
            pairs: a prior standard deviation of ``1 / sqrt(head_decay)`` on each feature's
            reward term); with residual features, that of the task features' weights.
        learned_decay: with residual features, the precision on the learned part's weights
            (tighter: the learner falls back to the task features when the learned part is
            of no use).
        reselect: the number of steps is chosen again once the answers have grown by this factor.
        shared_folds: in an ensemble (:func:`~torchpref.learner.ensemble.train_members`), the
            number of steps is chosen once for all the members: one K-fold split of the
            answers, member ``e`` fits fold ``e mod K`` from its own initialisation (``K`` fits
            in all when there are fewer members), and every member takes the steps of the mean
            curve. False: each member makes its own K-fold choice (K fits per member).
    """

    epochs: int = 150
    lr: float = 1e-2
    weight_decay: float = 1e-3
    holdout: float = 0.0
    patience: int = 25
    bootstrap: bool = False
    scale_lr: float = 0.1
    folds: int = 3
    min_steps: int = 20
    exact_head: bool = True
    head_decay: float = 0.1
    learned_decay: float = 1.0
    reselect: float = 1.5
    shared_folds: bool = True

    @classmethod
    def legacy(cls) -> TrainConfig:
        """The earlier default: bootstrap, a held-out fifth and early stopping, warm starts."""
        return cls(epochs=200, holdout=0.2, bootstrap=True, folds=0, min_steps=0, exact_head=False)

    @classmethod
    def from_saved(cls, saved: dict) -> TrainConfig:
        """The config a saved learner file names; fields it predates take their earlier meaning."""
        before = {"epochs": 200, "folds": 0, "min_steps": 0, "exact_head": False}
        if "shared_folds" not in saved:  # files saved before it made each member's own choice
            before["shared_folds"] = False
        return cls(**{**before, **saved})

    @classmethod
    def from_text(cls, text: str) -> TrainConfig:
        """The config of a learner spec's ``train`` text: ``"legacy"`` and/or ``key=value`` fields.

        The text is checked by :func:`torchpref.spec_rules.check_train`; fields it leaves out
        are those of the preset (:meth:`legacy`) or of the default.

        >>> TrainConfig.from_text("legacy,epochs=300").epochs, TrainConfig.from_text("lr=0.05").folds
        (300, 3)
        """
        from ..spec_rules import TRAIN_PRESETS, check_train, parse_options

        preset, options = parse_options(check_train(text), "train", TRAIN_PRESETS)
        return dataclasses.replace(cls.legacy() if preset == "legacy" else cls(), **options)

    def text(self) -> str | None:
        """This config as a learner spec's ``train`` text: the fields unlike the default's (None: none).

        >>> TrainConfig.legacy().text()
        'bootstrap=true,epochs=200,exact_head=false,folds=0,holdout=0.2,min_steps=0'
        """
        from ..spec_rules import options_text

        default = TrainConfig()
        changed = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if getattr(self, f.name) != getattr(default, f.name)
        }
        return options_text(None, changed)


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
    initial: dict[str, Tensor] | None = None,
    steps: int | None = None,
) -> dict[str, float]:
    """Fit ``member`` to answered pairs.

    With ``config.holdout = 0`` (the default) every answer trains the member: the number of
    Adam steps is ``steps`` if given, else chosen by ``config.folds``-fold cross-validation
    (the folds drawn from ``generator``, each fit from ``initial``); the member is then refitted
    on all the answers from ``initial`` (its current parameters if None) for that many steps,
    and its head is fitted exactly on the fixed features (``config.exact_head``).
    With ``config.holdout > 0`` it is the earlier scheme: warm-started from its current
    parameters, early stopping on its held-out answers (``roles``).

    Args:
        member: the member to train in place.
        source: the pool's trajectories.
        pairs: ``[n, 2]`` int64 trajectory rows of the answered queries (A, B).
        answers: ``[n]`` +1 (A preferred) / -1 (B).
        config: the fitting options.
        generator: the member's stream (CPU): folds, or split and bootstrap without ``roles``.
        device: where the trajectories are put (that of the member).
        roles: ``(held [n] bool, weight [n] float32)`` from :func:`extend_roles`: fixed
            held-out answers and bootstrap weights; None: a fresh draw of them from ``generator``.
        initial: the member's initial ``state_dict`` (fits start from it).
        steps: the number of Adam steps to take (None: chosen by cross-validation).

    Returns:
        ``{"loss", "val_loss", "val_accuracy", "epochs"}``: the final training loss, the
        held-out (or cross-validated) loss and accuracy, and the steps taken; ``val_*`` are NaN
        without held-out answers.
    """
    if config.holdout > 0:
        return _train_early_stopping(member, source, pairs, answers, config, generator, device, roles)
    fit = _prepare(member, source, pairs, answers, config, generator, device, roles)
    start = copy.deepcopy(member.state_dict() if initial is None else initial)
    stats = {"val_loss": math.nan, "val_accuracy": math.nan}
    n = answers.numel()
    if not fit.trainable:
        steps = 0
    elif steps is None:
        if config.folds >= 2 and n >= 2 * config.folds:
            order = torch.randperm(n, generator=generator)
            curves = []
            for k in range(config.folds):
                member.load_state_dict(start)
                curves.append((k, *_fold_fit(member, fit, order, k, config)))
            steps, stats = choose_steps(curves, config)
        else:
            steps = config.min_steps
    member.load_state_dict(start)
    return _refit(member, fit, config, int(steps), stats)


@dataclass
class _Fit:
    """One member's answered data, on the member's device (:func:`_prepare`)."""

    batch: tuple  # (states, actions, lengths) of the answered trajectories
    data: tuple  # (ia [n], ib [n], y [n] float32, weight [n]) rows of A and B, answers, weights
    decay: Tensor  # [d] the head's prior precisions
    trainable: bool


def _prepare(member, source, pairs, answers, config, generator, device, roles) -> _Fit:
    """The answered trajectories and answers as :func:`_adam` takes them."""
    if roles is None:
        roles = extend_roles(None, answers.numel(), config, generator)
    weight = roles[1] if config.bootstrap else torch.ones(answers.numel())
    rows, inverse = torch.unique(pairs.cpu().reshape(-1), return_inverse=True)
    inverse = inverse.reshape(-1, 2)
    states, actions, lengths = source.take(rows, device)
    dev = states.device
    y = answers.cpu().to(torch.float32).to(dev)
    data = (inverse[:, 0].to(dev), inverse[:, 1].to(dev), y, weight.to(dev))
    trainable = any(p.requires_grad for p in member.net.parameters())
    return _Fit((states, actions, lengths), data, head_decays(member, config).to(dev), trainable)


def _fold_fit(member: Member, fit: _Fit, order: Tensor, k: int, config: TrainConfig) -> tuple[Tensor, Tensor]:
    """Fit ``member`` (from its current parameters) on all folds but ``k`` of ``order``.

    Returns the held-out loss and accuracy on fold ``k`` (answers ``order[k::folds]``) after
    0, ``CHECK_EVERY``, ... steps (:func:`_adam`).
    """
    dev = fit.data[0].device
    n = fit.data[0].numel()
    val = order.to(dev)[k :: config.folds]
    train = torch.ones(n, dtype=torch.bool, device=dev)
    train[val] = False
    return _adam(member, fit.batch, fit.data, train, config, config.epochs, fit.decay, val)


def choose_steps(
    curves: list[tuple[int, Tensor, Tensor]], config: TrainConfig
) -> tuple[int, dict[str, float]]:
    """The number of Adam steps from K-fold curves: the lowest mean held-out loss, at least ``min_steps``.

    Args:
        curves: ``(fold, loss [c], accuracy [c])`` of each fold fit, scored after 0,
            ``CHECK_EVERY``, ... steps; a fit that stopped early stays at its last value. Fits of
            the same fold (from different initialisations) are averaged first, then the folds.
        config: the fitting options.

    Returns:
        ``(steps, {"val_loss", "val_accuracy"})``, the mean held-out values at those steps.
    """
    points = config.epochs // CHECK_EVERY + 1

    def pad(c: Tensor) -> Tensor:
        return torch.cat([c, c[-1:].expand(points - c.numel())])

    folds = sorted({k for k, _, _ in curves})
    loss = torch.stack([torch.stack([pad(c) for k, c, _ in curves if k == j]).mean(0) for j in folds]).mean(0)
    acc = torch.stack([torch.stack([pad(a) for k, _, a in curves if k == j]).mean(0) for j in folds]).mean(0)
    best = int(loss.argmin())
    steps = max(best * CHECK_EVERY, config.min_steps)
    at = min(steps // CHECK_EVERY, loss.numel() - 1)
    return steps, {"val_loss": float(loss[at]), "val_accuracy": float(acc[at])}


def _refit(member: Member, fit: _Fit, config: TrainConfig, steps: int, stats: dict) -> dict[str, float]:
    """``steps`` Adam steps on every answer from the current parameters, then the exact head."""
    states, actions, lengths = fit.batch
    ia, ib, y, weight = fit.data
    every = torch.ones(ia.numel(), dtype=torch.bool, device=ia.device)
    _adam(member, fit.batch, fit.data, every, config, int(steps), fit.decay, None)
    if config.exact_head:
        with torch.no_grad():
            f = member.net(states, actions, lengths)
        x = f[ia] - f[ib]
        fit_head(member, x, y, weight, fit.decay * relative(x[(y != 0) & (weight > 0)]))
    with torch.no_grad():
        r = member.reward(states, actions, lengths)
        loss = float(bradley_terry_loss(r[ia] - r[ib], y, weight))
    member.eval()
    return {"loss": loss, **stats, "epochs": float(steps)}


def fold_curves(
    member: Member,
    source: TrajectorySource,
    pairs: Tensor,
    answers: Tensor,
    config: TrainConfig,
    order: Tensor,
    folds: list[int],
    device: str | torch.device | None = None,
    initial: dict[str, Tensor] | None = None,
    roles: tuple[Tensor, Tensor] | None = None,
) -> list[tuple[int, Tensor, Tensor]]:
    """Fold fits of the K-fold choice of the number of steps, one after the other, in place.

    Each fit starts from ``initial`` and leaves ``member`` where it ended (a refit starts again
    from the initialisation).

    Args:
        member: the member fitted.
        source: the (answered) trajectories.
        pairs: ``[n, 2]`` int64 trajectory rows of the answered queries (A, B).
        answers: ``[n]`` +1 / -1.
        config: the fitting options (``holdout = 0``).
        order: ``[n]`` int64 a permutation of the answers: fold ``k`` is ``order[k::config.folds]``.
        folds: the folds held out, one fit each.
        device: where the trajectories are put.
        initial: the fits' initial ``state_dict`` (None: the member's current parameters).
        roles: the member's ``(held [n], weight [n])`` (:func:`extend_roles`; the weights count
            with ``config.bootstrap``), or None (every answer weight 1).

    Returns:
        ``(fold, loss [c], accuracy [c])`` per fit, for :func:`choose_steps`.
    """
    start = copy.deepcopy(member.state_dict() if initial is None else initial)
    n = answers.numel()
    if roles is None:
        roles = (torch.zeros(n, dtype=torch.bool), torch.ones(n))
    fit = _prepare(member, source, pairs, answers, config, None, device, roles)
    out = []
    for k in folds:
        member.load_state_dict(start)
        out.append((k, *_fold_fit(member, fit, order, k, config)))
    return out


def relative(x: Tensor) -> Tensor:
    """``[d]`` the mean square of each feature difference in ``x [n, d]`` (1 where ``n = 0``).

    The head's prior precisions are ``decay`` times these: a prior on how much each feature's
    term varies the reward, whatever the features' units.
    """
    if x.shape[0] == 0:
        return torch.ones(x.shape[1], dtype=x.dtype, device=x.device)
    return x.pow(2).mean(0).clamp_min(1e-12)


# the K-fold curves are scored every this many steps (each point fits the head exactly)
CHECK_EVERY = 10


def head_decays(member: Member, config: TrainConfig) -> Tensor:
    """``[d]`` the prior precision on each head weight: ``learned_decay`` on a residual map's learned part."""
    d = member.net.feature_dim
    task_dim = int(getattr(member.net, "task_dim", d))
    decay = torch.full((d,), float(config.head_decay))
    decay[task_dim:] = float(config.learned_decay)
    return decay


def _adam(member, batch, data, train, config, steps, decay, val):
    """``steps`` full-batch Adam steps on the ``train`` answers; the held-out curve on ``val``.

    The loss is the summed Bradley-Terry loss plus ``decay / 2 |w|^2`` on the head, divided by
    the number of training answers. Returns the held-out loss and accuracy on ``val`` after
    0, ``CHECK_EVERY``, ``2 CHECK_EVERY``, ... steps, each with the head fitted exactly on the
    training answers at that point (empty without ``val``).
    """
    states, actions, lengths = batch
    ia, ib, y, weight = data
    rest = [p for name, p in member.named_parameters() if name not in ("log_scale", "head.weight")]
    groups = [
        {"params": [member.head.weight], "weight_decay": 0.0},
        {"params": [member.log_scale], "lr": config.scale_lr, "weight_decay": 0.0},
    ]
    if rest:
        groups.append({"params": rest, "weight_decay": config.weight_decay})
    opt = Adam(groups, lr=config.lr)
    keep = train & (y != 0) & (weight > 0)
    ta, tb, ty, tw = ia[keep], ib[keep], y[keep], weight[keep]
    total = tw.sum().clamp_min(1.0)
    losses, accs = [], []
    patience = max(1, math.ceil(config.patience / CHECK_EVERY))
    # between the checks, a fold's steps need the trajectories of its training answers only
    part = None
    if val is not None:
        used, inverse = torch.unique(torch.cat([ta, tb]), return_inverse=True)
        if used.numel() < states.shape[0]:
            rows = (states[used], None if actions is None else actions[used], lengths[used])
            part = (rows, inverse[: ta.numel()], inverse[ta.numel() :])
    member.train()
    for step in range(steps + 1):
        check = val is not None and step % CHECK_EVERY == 0
        if part is None or check:
            f = member.net(states, actions, lengths)
            x = f[ta] - f[tb]
        else:
            g = member.net(*part[0])
            x = g[part[1]] - g[part[2]]
        w = member.log_scale.exp() * member.head.weight[0]
        lam = decay * relative(x.detach())
        if check:
            with torch.no_grad():  # the held-out score of these features with the exact head
                fd = f.detach()
                head = exact_head(x.detach(), ty, tw, lam).to(fd)
                dv = (fd[ia[val]] - fd[ib[val]]) @ head
                losses.append(float(bradley_terry_loss(dv, y[val])))
                accs.append(float(((dv >= 0).float() * 2 - 1 == y[val]).float().mean()))
            if len(losses) - 1 - min(range(len(losses)), key=losses.__getitem__) >= patience:
                break  # no better held-out loss for `patience` checks: the rest of the curve is flat
        if step == steps:
            break
        loss = ((F.softplus(-ty * (x @ w)) * tw).sum() + 0.5 * (lam * w * w).sum()) / total
        opt.zero_grad()
        loss.backward()
        opt.step()
    member.eval()
    return torch.tensor(losses), torch.tensor(accs)


@torch.no_grad()
def fit_head(
    member: Member, x: Tensor, y: Tensor, weight: Tensor, decay: Tensor, iterations: int = 50
) -> None:
    """Set ``member``'s head to the exact minimiser on fixed features (:func:`exact_head`).

    Args:
        member: its head (length and direction) is replaced.
        x: ``[n, d]`` feature differences ``f(A) - f(B)``.
        y: ``[n]`` answers +1 / -1 (0: left out).
        weight: ``[n]`` answer weights.
        decay: ``[d]`` prior precisions (positive).
        iterations: most Newton steps.
    """
    w = exact_head(x, y, weight, decay, member.weight.to(x.device), iterations)
    norm = float(w.norm())
    if norm > 0:
        member.log_scale.copy_(torch.tensor(math.log(norm)))
        member.head.weight.copy_((w / norm).float()[None].to(member.head.weight))


@torch.no_grad()
def exact_head(
    x: Tensor, y: Tensor, weight: Tensor, decay: Tensor, start: Tensor | None = None, iterations: int = 50
) -> Tensor:
    """``[d]`` float64 minimiser of ``sum_i weight_i softplus(-y_i w . x_i) + decay / 2 |w|^2``.

    The penalised logistic regression is convex; damped Newton steps from ``start`` (zeros).

    Args:
        x: ``[n, d]`` feature differences.
        y: ``[n]`` answers +1 / -1 (0: left out).
        weight: ``[n]`` answer weights.
        decay: ``[d]`` prior precisions (positive).
        start: ``[d]`` the first guess.
        iterations: most Newton steps.
    """
    keep = (y != 0) & (weight > 0)
    x, y, c = x[keep].double(), y[keep].double(), weight[keep].double()
    lam = decay.to(x).clamp_min(1e-8)
    w = torch.zeros(x.shape[1], dtype=x.dtype, device=x.device) if start is None else start.to(x).clone()

    def objective(w):
        return (c * F.softplus(-y * (x @ w))).sum() + 0.5 * (lam * w * w).sum()

    value = objective(w)
    for _ in range(iterations):
        s = torch.sigmoid(-y * (x @ w))  # d/dm softplus(-y m) = -y s
        grad = -(x * (c * y * s)[:, None]).sum(0) + lam * w
        hess = (x * (c * s * (1 - s))[:, None]).T @ x + torch.diag(lam)
        step = torch.linalg.solve(hess, grad)
        t = 1.0
        while t > 1e-4:
            candidate = objective(w - t * step)
            if candidate <= value:
                break
            t /= 2
        if t <= 1e-4:
            break
        w, gain = w - t * step, float(value - candidate)
        value = candidate
        if gain < 1e-10 * max(1.0, float(value)):
            break
    return w


def _train_early_stopping(
    member: Member,
    source: TrajectorySource,
    pairs: Tensor,
    answers: Tensor,
    config: TrainConfig,
    generator: torch.Generator,
    device: str | torch.device | None = None,
    roles: tuple[Tensor, Tensor] | None = None,
) -> dict[str, float]:
    """The earlier scheme (``holdout > 0``): bootstrap weights, early stopping, warm start."""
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
    opt = Adam(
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
    opt = Adam([*net.parameters(), *decoder.parameters()], lr=lr)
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
    "Adam",
    "Member",
    "TrainConfig",
    "bradley_terry_loss",
    "choose_steps",
    "embed",
    "embed_many",
    "extend_roles",
    "exact_head",
    "fit_head",
    "fold_curves",
    "head_decays",
    "pretrain",
    "step_mask",
    "train_member",
]
