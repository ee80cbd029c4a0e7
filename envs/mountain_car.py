"""MountainCar: Gymnasium's MountainCarContinuous-v0, as a batched torch twin or the real environment.

``make_mountain_car(backend="torch")`` gives the twin (vectorised over N, differentiable where
the dynamics are); ``backend="gymnasium"`` steps the real environment one input at a time.
Both record the same states and compute the same features; see ``docs/tasks.md``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from torchpref.errors import MissingDependencyError, UnknownNameError

from .base import Rollout, Task

GYM_ID = "MountainCarContinuous-v0"
HORIZON = 900
INTERVALS = 12
# Gymnasium's constants (gymnasium/envs/classic_control/continuous_mountain_car.py).
MIN_POSITION, MAX_POSITION = -1.2, 0.6
MAX_SPEED = 0.07
GOAL_POSITION, GOAL_VELOCITY = 0.45, 0.0
POWER = 0.0015
GRAVITY = 0.0025
BACKENDS = ("gymnasium", "torch")


def _gymnasium():
    try:
        import gymnasium
    except ImportError:
        raise MissingDependencyError(
            'MountainCar\'s gymnasium backend needs gymnasium; install it with: pip install "torchpref[envs]"'
        ) from None
    return gymnasium


def mountain_car_step(position: Tensor, velocity: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """One step of MountainCarContinuous's dynamics in plain (smooth) arithmetic, batched.

    Args:
        position: ``[N]`` positions.
        velocity: ``[N]`` velocities.
        action: ``[N]`` forces (clipped to ``[-1, 1]`` as the environment does).

    Returns:
        ``(position, velocity, terminated)``, each ``N`` in the dtype of ``position``;
        ``terminated`` is a bool tensor (position >= 0.45 and velocity >= 0).
    """
    force = action.clamp(-1.0, 1.0)
    velocity = (velocity + force * POWER - GRAVITY * torch.cos(3.0 * position)).clamp(-MAX_SPEED, MAX_SPEED)
    position = (position + velocity).clamp(MIN_POSITION, MAX_POSITION)
    velocity = torch.where((position == MIN_POSITION) & (velocity < 0), 0.0, velocity)
    return position, velocity, (position >= GOAL_POSITION) & (velocity >= GOAL_VELOCITY)


# Gymnasium keeps its state in a float32 array, and numpy (NEP 50) turns every Python float
# that meets a float32 number into float32: the products, sums and comparisons below are the
# float32 ones, with these float32 constants.
def _f32(value: float) -> float:
    return float(np.float32(value))


POWER_F32, MAX_SPEED_F32, GOAL_F32 = _f32(POWER), _f32(MAX_SPEED), _f32(GOAL_POSITION)
MIN_POSITION_F32, MAX_POSITION_F32 = _f32(MIN_POSITION), _f32(MAX_POSITION)


def gymnasium_step(
    position: Tensor, velocity: Tensor, push: Tensor, first: bool = False
) -> tuple[Tensor, Tensor, Tensor]:
    """One step with Gymnasium's own float32 arithmetic, bit for bit, batched.

    Args:
        position: ``[N]`` positions, float32 (float64 on the ``first`` step).
        velocity: ``[N]`` velocities, same dtype.
        push: ``[N]`` float32 ``clip(action, -1, 1) * power``.
        first: the state was just written from the inputs in float64, so Gymnasium computes
            this step in float64 (only the force term is float32) and stores the result.

    Returns:
        ``(position, velocity, terminated)``: float32 ``N``, float32 ``N``, bool ``N``. The
        casts pass gradients straight through, so autograd differentiates the unrounded step.
    """
    if first:
        accel = (push - (GRAVITY * torch.cos(3.0 * position)).float()).to(position.dtype)
        velocity = (velocity + accel).clamp(-MAX_SPEED, MAX_SPEED)
        position = (position + velocity).clamp(MIN_POSITION, MAX_POSITION)
        velocity = torch.where((position == MIN_POSITION) & (velocity < 0), 0.0, velocity)
        terminated = (position >= GOAL_POSITION) & (velocity >= GOAL_VELOCITY)
        return position.float(), velocity.float(), terminated
    # math.cos of the float32 angle runs in double; the product with 0.0025 too.
    accel = push - (GRAVITY * torch.cos((3.0 * position).double())).float()
    velocity = (velocity + accel).clamp(-MAX_SPEED_F32, MAX_SPEED_F32)
    position = (position + velocity).clamp(MIN_POSITION_F32, MAX_POSITION_F32)
    velocity = torch.where((position == MIN_POSITION_F32) & (velocity < 0), 0.0, velocity)
    return position, velocity, (position >= GOAL_F32) & (velocity >= GOAL_VELOCITY)


class MountainCar(Task):
    """A car in a valley, pushed by piecewise-constant forces.

    Input ``z = 14``: initial ``[position in [-0.6, -0.4], velocity in [-0.01, 0.01]]``, then 12
    interval forces in ``[-1, 1]``, each held for 75 of the ``T = 900`` steps. Recorded states
    (``S = 2``): ``[position, velocity]`` after each step; a rollout ends when the environment
    terminates (position >= 0.45 with velocity >= 0), later rows repeat the last state.

    Use :func:`make_mountain_car` to build one.
    """

    name = "mountain_car"
    feature_names = ("max_position", "min_position", "total_displacement")
    version = 1
    horizon = HORIZON
    backend = ""

    def __init__(self) -> None:
        super().__init__(
            [-0.6, -0.01], [-0.4, 0.01], [-1.0] * INTERVALS, [1.0] * INTERVALS,
            nominal_state=[-0.5, 0.0], backend=self.backend,
        )  # fmt: skip

    def _features(self, inputs: Tensor) -> Tensor:
        return self.features_from_states(self._rollout_float64(inputs))

    def _rollout(self, inputs: Tensor) -> Rollout:
        out = self._rollout_float64(inputs)
        return Rollout(out.states.to(inputs.dtype), out.lengths)

    def _rollout_float64(self, inputs: Tensor) -> Rollout:
        raise NotImplementedError

    @staticmethod
    def features_from_states(rollout: Rollout) -> Tensor:
        """The three features from recorded states.

        Args:
            rollout: ``states`` ``[N, T, 2]`` (rows after ``lengths`` repeat the last state).

        Returns:
            ``[N, 3]``: max position, min position, sum of ``|dx|`` between consecutive recorded
            states; dtype of the states.
        """
        position = rollout.states[..., 0]
        displacement = (position[:, 1:] - position[:, :-1]).abs().sum(1)
        return torch.stack([position.max(1).values, position.min(1).values, displacement], dim=1)

    # ---- rendering ---------------------------------------------------------------------
    def render(self, inputs: Tensor, max_frames: int = 60) -> np.ndarray:
        """Frames of one trajectory from Gymnasium's own ``rgb_array`` renderer (a replay).

        Args:
            inputs: ``[z]`` one input.
            max_frames: most frames (initial state and recorded states, evenly subsampled).

        Returns:
            ``[F, 400, 600, 3]`` uint8 frames.
        """
        from .render import replay_frames

        return replay_frames(
            self, inputs, lambda: _gymnasium().make(GYM_ID, render_mode="rgb_array"), run_episode, max_frames
        )


def run_episode(env, row: np.ndarray, frames: list | None = None, keep: set[int] | None = None) -> np.ndarray:
    """Step ``env`` through one input; ``T' x 2`` float64 recorded states (``T' <= T``).

    With ``frames``, ``env.render()`` is appended for the state indices in ``keep`` (index 0 is
    the initial state, index ``t`` the state after step ``t``).
    """
    per_interval = HORIZON // INTERVALS
    env.reset(seed=0)
    env.unwrapped.state = np.array(row[:2], dtype=np.float64)
    if frames is not None and 0 in keep:
        frames.append(env.render())
    states = []
    for t in range(HORIZON):
        action = np.array([row[2 + t // per_interval]], dtype=np.float32)
        obs, _, terminated, truncated, _ = env.step(action)
        states.append(obs)
        if frames is not None and t + 1 in keep:
            frames.append(env.render())
        if terminated or truncated:
            break
    return np.asarray(states, dtype=np.float64)


class MountainCarTorch(MountainCar):
    """The batched torch twin of MountainCarContinuous-v0.

    It repeats Gymnasium's float32 arithmetic (:func:`gymnasium_step`), so its states and
    features equal the ``gymnasium`` backend's bit for bit. Autograd sees the casts as
    identities and returns the gradient of the smooth dynamics (:func:`mountain_car_step`) along
    that trajectory: the clamps (force, speed, walls) and the left-wall velocity reset pass zero
    gradient while active, and where an episode stops is a discrete event with no gradient.
    ``features`` keeps running max / min / displacement instead of all ``[N, T]`` states.
    """

    differentiable = True
    cheap_gradients = False  # autograd through 999 tiny steps: ~100 s a query; the surrogate ~1 s
    backend = "torch"
    exact = True  # False: the smooth float64 dynamics (for finite-difference checks)

    def _steps(self, inputs: Tensor):
        """Yield ``(position, velocity, terminated)`` of every step for all N (never stopping)."""
        x = inputs.to(torch.float64)
        position, velocity = x[:, 0], x[:, 1]
        per_interval = HORIZON // INTERVALS
        if self.exact:
            pushes = x[:, 2:].float().clamp(-1.0, 1.0) * POWER_F32
            for t in range(HORIZON):
                position, velocity, terminated = gymnasium_step(
                    position, velocity, pushes[:, t // per_interval], first=t == 0
                )
                yield position, velocity, terminated
        else:
            for t in range(HORIZON):
                position, velocity, terminated = mountain_car_step(
                    position, velocity, x[:, 2 + t // per_interval]
                )
                yield position, velocity, terminated

    def _rollout_float64(self, inputs: Tensor) -> Rollout:
        n, device = inputs.shape[0], inputs.device
        alive = torch.ones(n, dtype=torch.bool, device=device)
        lengths = torch.zeros(n, dtype=torch.int64, device=device)
        positions, velocities = [], []
        for p, v, terminated in self._steps(inputs):
            if positions:  # after the end, repeat the last recorded state
                p, v = torch.where(alive, p, positions[-1]), torch.where(alive, v, velocities[-1])
            positions.append(p)
            velocities.append(v)
            lengths += alive
            alive = alive & ~terminated
        states = torch.stack([torch.stack(positions, 1), torch.stack(velocities, 1)], dim=2)
        return Rollout(states.to(torch.float64), lengths)

    def _features(self, inputs: Tensor) -> Tensor:
        n, device = inputs.shape[0], inputs.device
        alive = torch.ones(n, dtype=torch.bool, device=device)
        previous = high = low = displacement = None
        for p, _, terminated in self._steps(inputs):
            p = p.to(torch.float64)
            if previous is None:
                high, low, displacement = p, p, torch.zeros_like(p)
            else:
                p = torch.where(alive, p, previous)
                high, low = torch.maximum(high, p), torch.minimum(low, p)
                displacement = displacement + (p - previous).abs()
            previous = p
            alive = alive & ~terminated
        return torch.stack([high, low, displacement], dim=1)


class MountainCarGym(MountainCar):
    """The real Gymnasium MountainCarContinuous-v0, stepped one input at a time (not differentiable).

    The initial state is written to ``env.unwrapped.state`` after ``reset(seed=0)``; one
    environment is created lazily per task object.
    """

    pool_chunk = 500

    differentiable = False
    backend = "gymnasium"

    def __init__(self) -> None:
        super().__init__()
        self._env = None

    def _environment(self):
        if self._env is None:
            self._env = _gymnasium().make(GYM_ID)
        return self._env

    def _rollout_float64(self, inputs: Tensor) -> Rollout:
        env = self._environment()
        rows = inputs.detach().cpu().double().numpy()
        states = np.empty((rows.shape[0], HORIZON, 2), dtype=np.float64)
        lengths = np.empty(rows.shape[0], dtype=np.int64)
        for i, row in enumerate(rows):
            recorded = run_episode(env, row)
            lengths[i] = recorded.shape[0]
            states[i, : lengths[i]] = recorded
            states[i, lengths[i] :] = recorded[-1]
        return Rollout(
            torch.from_numpy(states).to(inputs.device), torch.from_numpy(lengths).to(inputs.device)
        )

    def _features_and_rollout(self, inputs: Tensor) -> tuple[Tensor, Rollout]:
        out = self._rollout_float64(inputs)
        return self.features_from_states(out), Rollout(out.states.to(inputs.dtype), out.lengths)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_env"] = None  # environments are rebuilt in each process
        return state


def make_mountain_car(backend: str = "torch") -> MountainCar:
    """Build the MountainCar task.

    Args:
        backend: ``"torch"`` (batched twin, differentiable) or ``"gymnasium"`` (the real
            environment).

    Raises:
        ValueError: for an unknown backend, listing the known ones.
    """
    classes = {"torch": MountainCarTorch, "gymnasium": MountainCarGym}
    if backend not in classes:
        raise UnknownNameError(f"unknown mountain_car backend {backend!r}; known: {', '.join(BACKENDS)}")
    return classes[backend]()
