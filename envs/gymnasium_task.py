"""Any Gymnasium environment as a task: piecewise-constant controls in, user-defined features out.

``GymnasiumTask(env, features, horizon, segments)`` steps the real environment one input at a
time (not differentiable). See ``docs/own_task.md`` for a walk-through.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchpref.errors import MissingDependencyError, TorchprefTypeError, ValidationError

from .base import Rollout, Task


def _gymnasium():
    from .mujoco_util import ensure_gl_backend

    ensure_gl_backend()  # before a MuJoCo environment imports mujoco: headless rendering
    try:
        import gymnasium
    except ImportError:
        raise MissingDependencyError(
            'GymnasiumTask needs gymnasium; install it with: pip install "torchpref[envs]"'
        ) from None
    return gymnasium


def qualified_name(obj: Any) -> str:
    """``module.QualName`` of a function or class, or of an object's class (an ``nn.Module``).

    >>> qualified_name(qualified_name)
    'torchpref.envs.gymnasium_task.qualified_name'
    """
    target = obj if inspect.isfunction(obj) or inspect.isclass(obj) or inspect.ismethod(obj) else type(obj)
    return f"{target.__module__}.{target.__qualname__}"


def _takes_lengths(features: Callable) -> bool:
    """Whether ``features`` takes ``(states, actions, lengths)`` (else ``(states, actions)``)."""
    target = features.forward if isinstance(features, torch.nn.Module) else features
    try:
        params = inspect.signature(target).parameters.values()
    except (TypeError, ValueError):  # no signature: assume the full one
        return True
    if any(p.kind is p.VAR_POSITIONAL for p in params):
        return True
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if len(positional) < 2:
        raise TorchprefTypeError(
            "features must take (states, actions, lengths) or (states, actions); "
            f"{qualified_name(features)} takes {len(positional)} positional argument(s)"
        )
    return len(positional) >= 3


class GymnasiumTask(Task):
    """A Gymnasium environment driven by piecewise-constant controls, with features you write.

    One input is ``[initial state (optional, s), segment 1 action (a), ..., segment S action
    (a)]``: step ``t`` of the ``horizon`` applies the action of segment ``t * S // horizon``
    (``S = segments``), so ``z = s + S * a`` and the control bounds are the action box repeated.
    Without ``state_low/high`` each episode starts from ``env.reset(seed=reset_seed)`` (the same
    start for every input); with them the initial state is part of the input and
    ``set_state(env, x)`` writes it after the reset (Gymnasium has no API for it).

    The recorded ``Rollout`` has ``states [N, T, s_obs]`` (the observation after each step),
    ``actions [N, T, a]`` and ``lengths [N]``, ``T = horizon``. An episode that terminates at step
    ``t < T`` has ``lengths = t``; later rows repeat its last observation and hold zero actions.
    Truncation is not termination: an environment built from an id gets ``horizon`` as its time
    limit, and a factory's environment must not truncate before it.

    ``features(states, actions, lengths) -> [N, d]`` (a callable or an ``nn.Module``) gets those
    float64 CPU tensors; a function of ``(states, actions)`` alone is accepted for tasks that
    never terminate early (an episode that does is an error).

    A pool is refused when the env id, its options, the horizon, the segments, the reset seed,
    the initial-state setting, the feature function's qualified name or ``features_version``
    change (``spec()``); bump ``features_version`` when you edit the feature function's body.

    >>> import torch
    >>> def features(states, actions, lengths):  # mean position, mean |force|
    ...     return torch.stack([states[..., 0].mean(1), actions.abs().mean((1, 2))], 1)
    >>> task = GymnasiumTask("MountainCarContinuous-v0", features, horizon=20, segments=2,
    ...                      feature_names=["position", "effort"])
    >>> task.input_dim, task.feature_dim
    (2, 2)
    >>> task.features(torch.tensor([[1.0, -1.0]])).shape
    torch.Size([1, 2])
    """

    differentiable = False
    pool_chunk = 500

    def __init__(
        self,
        env: str | Callable[..., Any],
        features: Callable[..., Tensor],
        horizon: int,
        segments: int,
        *,
        feature_names: list[str] | tuple[str, ...] | None = None,
        features_version: str = "1",
        state_low=None,
        state_high=None,
        set_state: Callable[[Any, np.ndarray], None] | None = None,
        reset_seed: int = 0,
        env_kwargs: dict[str, Any] | None = None,
        name: str | None = None,
    ) -> None:
        """Wrap ``env``.

        Args:
            env: a registered Gymnasium id (``"InvertedPendulum-v5"``) or a factory
                ``(render_mode=None) -> gymnasium.Env``.
            features: ``(states [N, T, s], actions [N, T, a], lengths [N]) -> [N, d]`` or
                ``(states, actions) -> [N, d]``; a function or an ``nn.Module``.
            horizon: ``T``, steps per episode (the time limit).
            segments: ``S``, piecewise-constant control segments per trajectory (``<= T``).
            feature_names: ``d`` names (default: ``features.feature_names`` if it has them,
                else ``feature_0 ...`` from one probe episode).
            features_version: recorded in pool manifests; bump it when the features change.
            state_low: with ``state_high``, bounds of a given initial state (needs ``set_state``).
            state_high: see ``state_low``.
            set_state: ``(env, x)`` writes initial state ``x`` (float64 numpy) after the reset.
            reset_seed: seed of every ``env.reset``.
            env_kwargs: keyword arguments for ``gymnasium.make`` (ids only).
            name: the task's name (default: the env id).

        Raises:
            ValidationError: a bad horizon or segment count, an action space that is not a
                bounded ``Box``, state bounds without ``set_state``, or bad feature names.
        """
        gym = _gymnasium()
        for value, what in ((horizon, "horizon"), (segments, "segments")):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValidationError(f"{what} must be a positive integer, got {value!r}")
        if segments > horizon:
            raise ValidationError(f"segments ({segments}) must not exceed the horizon ({horizon})")
        if (state_low is None) != (state_high is None):
            raise ValidationError("give both state_low and state_high, or neither")
        if state_low is not None and set_state is None:
            raise ValidationError(
                "a given initial state needs set_state(env, x): Gymnasium has no API to set a state"
            )
        if not callable(features):
            raise TorchprefTypeError(f"features must be callable, got {type(features).__name__}")
        self.env_source, self.env_kwargs = env, dict(env_kwargs or {})
        if not isinstance(env, str) and self.env_kwargs:
            raise ValidationError("env_kwargs applies to Gymnasium ids; pass the options to your factory")
        self.horizon, self.segments, self.reset_seed = horizon, segments, int(reset_seed)
        self.feature_fn, self.set_state = features, set_state
        self._takes_lengths = _takes_lengths(features)
        self._env = None
        probe = self._make_env()
        try:
            space = probe.action_space
            if not isinstance(space, gym.spaces.Box):
                raise ValidationError(
                    f"GymnasiumTask needs a Box action space (continuous controls), got {space}"
                )
            low, high = space.low.astype(np.float64).ravel(), space.high.astype(np.float64).ravel()
            if not (np.isfinite(low).all() and np.isfinite(high).all()):
                raise ValidationError(f"the action space {space} is unbounded; wrap the env to bound it")
            self.action_shape, self.action_dtype = space.shape, space.dtype
            env_id = probe.spec.id if probe.spec is not None else qualified_name(env)
        finally:
            probe.close()
        given = state_low is not None
        super().__init__(
            [] if not given else state_low,
            [] if not given else state_high,
            np.tile(low, segments),
            np.tile(high, segments),
            nominal_state=None if not given else (np.asarray(state_low, float) + state_high) / 2,
            env=env_id,
            env_kwargs=self.env_kwargs,
            horizon=horizon,
            segments=segments,
            reset_seed=self.reset_seed,
            initial_state="given" if given else "reset",
            set_state=None if set_state is None else qualified_name(set_state),
            features=qualified_name(features),
        )
        self.name = name or env_id
        self.version = str(features_version)
        self.action_dim = low.size
        if feature_names is None:
            feature_names = getattr(features, "feature_names", None)
        if feature_names is None:
            mid = (sum(self.bounds()) / 2)[None]
            feature_names = [f"feature_{i}" for i in range(self._features(mid).shape[1])]
        self.feature_names = tuple(str(n) for n in feature_names)
        if not self.feature_names or len(set(self.feature_names)) != len(self.feature_names):
            raise ValidationError(f"feature_names must be distinct and non-empty, got {feature_names!r}")

    # ---- the environment ---------------------------------------------------------------
    def _make_env(self, render_mode: str | None = None):
        if isinstance(self.env_source, str):
            return _gymnasium().make(
                self.env_source, max_episode_steps=self.horizon, render_mode=render_mode, **self.env_kwargs
            )
        return self.env_source(render_mode=render_mode) if render_mode else self.env_source()

    def _environment(self):
        if self._env is None:
            self._env = self._make_env()
        return self._env

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_env"] = None  # environments are rebuilt in each process
        return state

    def run_episode(self, env, row: np.ndarray, frames: list | None = None, keep: set[int] | None = None):
        """Step ``env`` through one input.

        Args:
            env: an environment made like the task's.
            row: ``[z]`` float64 input.
            frames: if given, ``env.render()`` is appended for the state indices in ``keep``
                (0: the initial state, ``t``: after step ``t``).
            keep: see ``frames``.

        Returns:
            ``(observations [T', s_obs], actions [T', a])`` float64, ``T' <= T`` steps.

        Raises:
            ValidationError: the environment truncated the episode before the horizon.
        """
        s = self.state_dim
        controls = row[s:].reshape(self.segments, self.action_dim)
        env.reset(seed=self.reset_seed)
        if s:
            self.set_state(env, np.array(row[:s], dtype=np.float64))
        if frames is not None and 0 in keep:
            frames.append(env.render())
        observations, actions = [], []
        for t in range(self.horizon):
            action = controls[t * self.segments // self.horizon]
            step = action.astype(self.action_dtype).reshape(self.action_shape)
            obs, _, terminated, truncated, _ = env.step(step)
            observations.append(np.asarray(obs, dtype=np.float64).ravel())
            actions.append(action)
            if frames is not None and t + 1 in keep:
                frames.append(env.render())
            if terminated:
                break
            if truncated and t + 1 < self.horizon:
                raise ValidationError(
                    f"{self.name} truncated the episode after {t + 1} steps, before the horizon "
                    f"({self.horizon}); give the environment a time limit of at least the horizon"
                )
        return np.stack(observations), np.stack(actions)

    # ---- simulation --------------------------------------------------------------------
    def _rollout(self, inputs: Tensor) -> Rollout:
        env = self._environment()
        rows = inputs.detach().cpu().double().numpy()
        states, actions, lengths = None, None, np.empty(rows.shape[0], dtype=np.int64)
        for i, row in enumerate(rows):
            obs, act = self.run_episode(env, row)
            if states is None:
                states = np.empty((rows.shape[0], self.horizon, obs.shape[1]), dtype=np.float64)
                actions = np.zeros((rows.shape[0], self.horizon, self.action_dim), dtype=np.float64)
            lengths[i] = obs.shape[0]
            states[i, : lengths[i]], states[i, lengths[i] :] = obs, obs[-1]
            actions[i, : lengths[i]] = act
        device = inputs.device
        return Rollout(
            torch.from_numpy(states).to(device),
            torch.from_numpy(lengths).to(device),
            actions=torch.from_numpy(actions).to(device),
        )

    def _features(self, inputs: Tensor) -> Tensor:
        return self._features_of(self._rollout(inputs), inputs)

    def _features_and_rollout(self, inputs: Tensor) -> tuple[Tensor, Rollout]:
        r = self._rollout(inputs)
        return self._features_of(r, inputs), r

    def _features_of(self, r: Rollout, inputs: Tensor) -> Tensor:
        states, actions, lengths = r.states.cpu(), r.actions.cpu(), r.lengths.cpu()
        if self._takes_lengths:
            out = self.feature_fn(states, actions, lengths)
        else:
            early = (lengths < self.horizon).nonzero()
            if len(early):
                i = int(early[0])
                raise ValidationError(
                    f"{self.name}: trajectory {i} terminated after {int(lengths[i])} of {self.horizon} "
                    f"steps, but {qualified_name(self.feature_fn)} takes no lengths; "
                    "give it a third argument, lengths [N]"
                )
            out = self.feature_fn(states, actions)
        if not isinstance(out, Tensor) or out.dim() != 2 or out.shape[0] != inputs.shape[0]:
            got = tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__
            raise ValidationError(
                f"{qualified_name(self.feature_fn)} must return a tensor of shape "
                f"({inputs.shape[0]}, d), got {got}"
            )
        if self.feature_names and out.shape[1] != len(self.feature_names):
            raise ValidationError(
                f"{qualified_name(self.feature_fn)} returned {out.shape[1]} features, "
                f"but the task names {len(self.feature_names)}"
            )
        return out.detach().to(inputs.device)

    # ---- rendering ---------------------------------------------------------------------
    def render(self, inputs: Tensor, max_frames: int = 60) -> np.ndarray:
        """Frames of one trajectory from the environment's ``rgb_array`` renderer (a replay).

        Args:
            inputs: ``[z]`` one input.
            max_frames: most frames (initial state and recorded states, evenly subsampled).

        Returns:
            ``[F, H, W, 3]`` uint8 frames.
        """
        from .render import replay_frames

        return replay_frames(self, inputs, lambda: self._make_env("rgb_array"), self.run_episode, max_frames)
