"""Feature maps as modules: raw trajectories ``states [N, T, s]`` (+ actions) -> ``[N, d]``.

Hand-crafted features are parameter-free instances (:class:`TaskFeatures`); learned ones
(:class:`MLPFeatures`, :class:`ConvFeatures`, registered in :data:`FEATURE_NETS`) are trained
from preference answers (:mod:`torchpref.features.training`).
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from torchpref.errors import UnsupportedError, ValidationError
from torchpref.registry import Registry

if TYPE_CHECKING:
    from torchpref.envs import Task


def step_mask(lengths: Tensor | None, steps: int, rows: int, device) -> Tensor:
    """``[N, T]`` float mask: 1 for the first ``lengths[i]`` steps of row ``i`` (all 1 for None)."""
    if lengths is None:
        return torch.ones(rows, steps, device=device)
    t = torch.arange(steps, device=device)
    return (t[None, :] < lengths.to(device)[:, None]).float()


def _check_states(states: Tensor, actions: Tensor | None, lengths: Tensor | None) -> None:
    if states.dim() != 3:
        raise ValidationError(f"states must be [N, T, s], got shape {tuple(states.shape)}")
    if actions is not None and (actions.dim() != 3 or actions.shape[:2] != states.shape[:2]):
        raise ValidationError(
            f"actions must be [N, T, a] matching states {tuple(states.shape)}, got {tuple(actions.shape)}"
        )
    if lengths is not None and lengths.shape != (states.shape[0],):
        raise ValidationError(f"lengths must be [N] with N = {states.shape[0]}, got {tuple(lengths.shape)}")


class FeatureMap(nn.Module, ABC):
    """Base class: ``forward(states, actions=None, lengths=None) -> features [N, d]``.

    Args of ``forward``:
        states: ``[N, T, s]`` float recorded states (rows after ``lengths`` repeat the last one).
        actions: ``[N, T, a]`` float actions, or None for tasks that record none.
        lengths: ``[N]`` int64 recorded steps of each trajectory, or None (all ``T``).

    Returns ``[N, d]`` features in the states' dtype (learned maps: float32), on their device.
    """

    feature_dim: int

    @abstractmethod
    def forward(self, states: Tensor, actions: Tensor | None = None, lengths: Tensor | None = None) -> Tensor:
        """``[N, d]`` features of the trajectories."""


# ---- hand-crafted ---------------------------------------------------------------------------
def _driver(task, states, actions, lengths):
    return task.features_from_states(states)


def _lds(task, states, actions, lengths):
    return states[:, 0, :]


def _rollout(states, actions, lengths):
    from torchpref.envs import Rollout

    if lengths is None:
        lengths = torch.full((states.shape[0],), states.shape[1], dtype=torch.int64, device=states.device)
    return Rollout(states, lengths, actions)


def _mountain_car(task, states, actions, lengths):
    return task.features_from_states(_rollout(states, actions, lengths))


def _lunar_lander(task, states, actions, lengths):
    return task.features_from_states(_rollout(states, actions, lengths), task.horizon)


def _arm(task, states, actions, lengths):
    return task.features_from_path(states[..., 4:7])


_FROM_STATES: dict[str, Callable] = {
    "driver": _driver,
    "lds": _lds,
    "mountain_car": _mountain_car,
    "lunar_lander": _lunar_lander,
    "arm": _arm,
}


class TaskFeatures(FeatureMap):
    """A task's hand-crafted features as a parameter-free :class:`FeatureMap`.

    On a task's own rollouts it equals ``task.features(inputs)`` (Driver, LDS, MountainCar,
    LunarLander, Arm).

    Args:
        task: a ``torchpref.envs.Task`` whose features are computed from its recorded states.

    Raises:
        UnsupportedError: a task whose features are not a function of its recorded states here.

    >>> from torchpref import envs
    >>> task = envs.make("lds", dim=2)
    >>> x = torch.tensor([[0.5, -0.25]])
    >>> TaskFeatures(task)(task.rollout(x).states)
    tensor([[ 0.5000, -0.2500]])
    """

    def __init__(self, task: Task):
        super().__init__()
        if task.name not in _FROM_STATES:
            known = ", ".join(sorted(_FROM_STATES))
            raise UnsupportedError(
                f"task '{task.name}' has no feature map over recorded states; known: {known}"
            )
        self.task, self.feature_dim = task, task.feature_dim
        self._fn = _FROM_STATES[task.name]

    def forward(self, states: Tensor, actions: Tensor | None = None, lengths: Tensor | None = None) -> Tensor:
        """``[N, d]`` hand-crafted features of ``states [N, T, s]`` (dtype of the states)."""
        _check_states(states, actions, lengths)
        return self._fn(self.task, states, actions, lengths).to(states.dtype)


# ---- learned --------------------------------------------------------------------------------
class Normaliser(nn.Module):
    """Per-channel standardisation with statistics fixed at creation (buffers).

    Args:
        mean: ``[c]`` channel means.
        std: ``[c]`` channel standard deviations (clamped below at ``1e-6``).
    """

    def __init__(self, mean: Tensor, std: Tensor):
        super().__init__()
        self.register_buffer("mean", mean.detach().float().clone())
        self.register_buffer("std", std.detach().float().clamp_min(1e-6).clone())

    @classmethod
    def fit(cls, x: Tensor, mask: Tensor | None = None) -> Normaliser:
        """Statistics of ``x [N, T, c]`` over its recorded steps (``mask [N, T]``, None: all)."""
        x = x.double()
        m = torch.ones(x.shape[:2], dtype=x.dtype, device=x.device) if mask is None else mask.to(x)
        count = m.sum().clamp_min(1.0)
        mean = (x * m[..., None]).sum((0, 1)) / count
        var = (((x - mean) ** 2) * m[..., None]).sum((0, 1)) / count
        return cls(mean, var.sqrt())

    def forward(self, x: Tensor) -> Tensor:
        """``[..., c]`` standardised float32 copy of ``x [..., c]``."""
        return (x.float() - self.mean) / self.std


def _inputs(states: Tensor, actions: Tensor | None) -> Tensor:
    """``[N, T, s (+ a)]`` the per-step input of a learned map, float32."""
    return states.float() if actions is None else torch.cat([states.float(), actions.float()], -1)


class _LogisticTanh(torch.autograd.Function):
    """``tanh(x) = 2 sigmoid(2 x) - 1``, with tanh's own backward ``grad (1 - t^2)``."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        t = torch.sigmoid(x * 2).mul_(2).sub_(1)
        ctx.save_for_backward(t)
        return t

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (t,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, t)


class Tanh(nn.Module):
    """The hyperbolic tangent computed as ``2 sigmoid(2 x) - 1`` (the learned maps' activation).

    The same function as :class:`torch.nn.Tanh` (to float32 rounding: within ``1e-7`` of it),
    about three times faster on the CPU, where torch's ``tanh`` kernel is several times slower
    than its ``sigmoid``; most of the time of embedding a pool is spent in the activations.

    >>> x = torch.linspace(-5, 5, 11)
    >>> bool((Tanh()(x) - torch.tanh(x)).abs().max() < 1e-6)
    True
    """

    def forward(self, x: Tensor) -> Tensor:
        """``tanh(x)``, elementwise."""
        if torch.is_grad_enabled() and x.requires_grad:
            return _LogisticTanh.apply(x)
        return torch.sigmoid(x * 2).mul_(2).sub_(1)


# per-thread scratch buffers of the gradient-free MLP forward (at most _BUFFER_FLOATS floats each)
_BUFFERS = threading.local()
_BUFFER_FLOATS = 1 << 22


def _buffer(slot: int, shape: tuple[int, int], device) -> Tensor:
    """A ``shape`` float32 scratch tensor: a reused per-thread buffer when small, else a fresh one."""
    numel = shape[0] * shape[1]
    if numel > _BUFFER_FLOATS:
        return torch.empty(shape, device=device)
    cache = getattr(_BUFFERS, "tensors", None)
    if cache is None:
        cache = _BUFFERS.tensors = {}
    key = (slot, str(device))
    buf = cache.get(key)
    if buf is None or buf.numel() < numel:
        buf = cache[key] = torch.empty(max(numel, 1 << 16), device=device)
    return buf[:numel].view(shape)


class LearnedFeatures(FeatureMap):
    """A learned map's shared parts: the input normaliser and the input width check.

    Args:
        in_dim: ``s`` (+ ``a``): state width, plus action width when actions are given.
        feature_dim: ``d``, learned features.
        normaliser: fixed input statistics (:meth:`Normaliser.fit` on the pool's trajectories);
            None: identity.
    """

    def __init__(self, in_dim: int, feature_dim: int, normaliser: Normaliser | None = None):
        super().__init__()
        self.in_dim, self.feature_dim = int(in_dim), int(feature_dim)
        if normaliser is None:
            normaliser = Normaliser(torch.zeros(in_dim), torch.ones(in_dim))
        if normaliser.mean.numel() != in_dim:
            raise ValidationError(
                f"normaliser has {normaliser.mean.numel()} channels, the map takes {in_dim}"
            )
        self.normaliser = normaliser

    def prepare_inputs(self, states, actions, lengths) -> tuple[Tensor, Tensor]:
        """The normalised per-step inputs ``[N, T, in_dim]`` and their float step mask ``[N, T]``."""
        _check_states(states, actions, lengths)
        x = _inputs(states, actions)
        if x.shape[-1] != self.in_dim:
            raise ValidationError(f"the map takes {self.in_dim} channels per step, got {x.shape[-1]}")
        mask = step_mask(lengths, x.shape[1], x.shape[0], x.device)
        return self.normaliser(x), mask


class MLPFeatures(LearnedFeatures):
    """A per-step MLP averaged over the recorded steps: ``f(xi) = mean_t g(s_t, a_t)``.

    The hand-crafted features of Driver (and many tasks) have this form, means over time of
    functions of one step's state.

    Args:
        in_dim: channels per step (``s``, plus ``a`` with actions).
        feature_dim: ``d``.
        hidden: width of the hidden layers.
        layers: hidden layers.
        normaliser: fixed input statistics.

    >>> net = MLPFeatures(8, 4)
    >>> net(torch.zeros(3, 50, 8), lengths=torch.tensor([50, 10, 1])).shape
    torch.Size([3, 4])
    """

    def __init__(
        self,
        in_dim: int,
        feature_dim: int,
        hidden: int = 32,
        layers: int = 2,
        normaliser: Normaliser | None = None,
    ):
        super().__init__(in_dim, feature_dim, normaliser)
        mods: list[nn.Module] = []
        width = in_dim
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), Tanh()]
            width = hidden
        mods.append(nn.Linear(width, feature_dim))
        self.net = nn.Sequential(*mods)

    def forward(self, states: Tensor, actions: Tensor | None = None, lengths: Tensor | None = None) -> Tensor:
        """``[N, d]`` float32 features of ``states [N, T, s]`` (masked mean over time)."""
        if not torch.is_grad_enabled() and len(self.net) > 1:
            return self._forward_folded(states, actions, lengths)
        x, mask = self.prepare_inputs(states, actions, lengths)
        h = self.net[:-1](x)  # [N, T, hidden]: the last layer is linear, so it goes after the mean
        if lengths is None or bool((lengths == x.shape[1]).all()):
            mean = h.mean(1)
        else:
            mean = (h * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp_min(1.0)
        return self.net[-1](mean)

    def _forward_folded(self, states: Tensor, actions: Tensor | None, lengths: Tensor | None) -> Tensor:
        """The same function without gradients, with the elementwise work folded into the layers.

        With ``tanh(z) = 2 sigmoid(2 z) - 1``, the normaliser, the factors 2 and the shifts are
        folded into the layers' weights and biases, so that a step's work is the matrix products
        and one sigmoid per unit; the per-step activations go into per-thread buffers reused
        from call to call (fresh ones cost page faults). Equal to the layered forward to
        float32 rounding.
        """
        _check_states(states, actions, lengths)
        x = _inputs(states, actions)
        if x.shape[-1] != self.in_dim:
            raise ValidationError(f"the map takes {self.in_dim} channels per step, got {x.shape[-1]}")
        n, t = x.shape[:2]
        linears = [m for m in self.net if isinstance(m, nn.Linear)]
        first, last = linears[0], linears[-1]
        scale = 1 / self.normaliser.std
        weight = 2 * first.weight * scale
        bias = 2 * (first.bias - first.weight @ (self.normaliser.mean * scale))
        h = x.reshape(n * t, -1)
        for i, layer in enumerate(linears[:-1]):
            if i > 0:  # the input is s = (t + 1) / 2
                weight, bias = 4 * layer.weight, 2 * (layer.bias - layer.weight.sum(1))
            out = _buffer(i % 2, (n * t, layer.out_features), h.device)
            h = torch.sigmoid(torch.addmm(bias, h, weight.T, out=out), out=out)
        h = h.view(n, t, -1)
        if lengths is None or bool((lengths == t).all()):
            mean = h.mean(1)
        else:
            mask = step_mask(lengths, t, n, h.device)
            mean = (h * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp_min(1.0)
        return torch.addmm(last.bias - last.weight.sum(1), mean, 2 * last.weight.T)


class ConvFeatures(LearnedFeatures):
    """1-D convolutions over time, then a masked mean and max over the steps, then a linear map.

    Args:
        in_dim: channels per step.
        feature_dim: ``d``.
        hidden: convolution channels.
        kernel: kernel size (odd; padding keeps ``T``).
        layers: convolution layers.
        normaliser: fixed input statistics.

    >>> ConvFeatures(2, 3)(torch.zeros(4, 20, 2)).shape
    torch.Size([4, 3])
    """

    def __init__(
        self,
        in_dim: int,
        feature_dim: int,
        hidden: int = 32,
        kernel: int = 5,
        layers: int = 2,
        normaliser: Normaliser | None = None,
    ):
        super().__init__(in_dim, feature_dim, normaliser)
        mods: list[nn.Module] = []
        width = in_dim
        for _ in range(layers):
            mods += [nn.Conv1d(width, hidden, kernel, padding=kernel // 2), Tanh()]
            width = hidden
        self.conv = nn.Sequential(*mods)
        self.head = nn.Linear(2 * hidden, feature_dim)

    def forward(self, states: Tensor, actions: Tensor | None = None, lengths: Tensor | None = None) -> Tensor:
        """``[N, d]`` float32 features of ``states [N, T, s]``."""
        x, mask = self.prepare_inputs(states, actions, lengths)
        h = self.conv((x * mask[..., None]).transpose(1, 2)).transpose(1, 2)  # [N, T, hidden]
        mean = (h * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp_min(1.0)
        peak = h.masked_fill(mask[..., None] == 0, -torch.inf).amax(1)
        return self.head(torch.cat([mean, peak], -1))


class ResidualFeatures(FeatureMap):
    """Hand-crafted features repaired by a small learned part: ``psi = [standardised phi, g(xi)]``.

    ``forward`` gives ``[N, d_task + k]``: the task's features standardised with fixed
    statistics, then the ``k`` outputs of the learned map ``g``. A reward head over it with a
    tighter prior on the last ``k`` weights falls back to the hand-crafted reward when ``g``
    is of no use.

    Args:
        task_map: the hand-crafted map (a :class:`TaskFeatures`).
        learned: the learned part ``g`` (``k = learned.feature_dim`` outputs).
        mean: ``[d_task]`` means of the task's features (over the pool's trajectories).
        std: ``[d_task]`` their standard deviations (clamped below at ``1e-6``).

    >>> from torchpref import envs
    >>> task = envs.make("lds", dim=2)
    >>> net = ResidualFeatures(TaskFeatures(task), MLPFeatures(2, 1), torch.zeros(2), torch.ones(2))
    >>> net(task.rollout(torch.tensor([[0.5, -0.25]])).states).shape, net.task_dim
    (torch.Size([1, 3]), 2)
    """

    def __init__(self, task_map: FeatureMap, learned: LearnedFeatures, mean: Tensor, std: Tensor):
        super().__init__()
        self.task_map, self.learned = task_map, learned
        self.task_dim = int(task_map.feature_dim)
        self.feature_dim = self.task_dim + int(learned.feature_dim)
        self.register_buffer("mean", mean.detach().float().clone())
        self.register_buffer("std", std.detach().float().clamp_min(1e-6).clone())

    def prepare_inputs(self, states, actions, lengths) -> tuple[Tensor, Tensor]:
        """The learned part's normalised inputs and step mask (see :class:`LearnedFeatures`)."""
        return self.learned.prepare_inputs(states, actions, lengths)

    def task_features(self, states: Tensor, actions: Tensor | None = None, lengths=None) -> Tensor:
        """``[N, d_task]`` the standardised hand-crafted features, float32."""
        return (self.task_map(states, actions, lengths).float() - self.mean) / self.std

    def forward(self, states: Tensor, actions: Tensor | None = None, lengths: Tensor | None = None) -> Tensor:
        """``[N, d_task + k]`` float32: standardised task features, then the learned part."""
        phi = self.task_features(states, actions, lengths)
        return torch.cat([phi, self.learned(states, actions, lengths)], -1)


FEATURE_NETS: Registry[type[LearnedFeatures]] = Registry("feature net")
FEATURE_NETS.add("mlp", MLPFeatures)
FEATURE_NETS.add("conv", ConvFeatures)


def make_feature_net(
    name: str, in_dim: int, feature_dim: int, normaliser: Normaliser | None = None, **options
):
    """A learned feature map by registry name (``"mlp"``, ``"conv"``).

    >>> make_feature_net("mlp", 8, 4).feature_dim
    4
    >>> make_feature_net("gru", 8, 4)
    Traceback (most recent call last):
    ...
    torchpref.errors.UnknownNameError: unknown feature net 'gru'; known: conv, mlp
    """
    return FEATURE_NETS.get(name)(in_dim, feature_dim, normaliser=normaliser, **options)
