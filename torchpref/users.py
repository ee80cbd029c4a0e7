"""Users answer queries: ``+1`` when they prefer A, ``-1`` when they prefer B (``0``: about the same)."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .checks import as_float32, as_unit, check_matrix, check_positive
from .errors import UnknownNameError, ValidationError
from .registry import Registry

USERS: Registry[type[User]] = Registry("user")
KINDS = ("oracle", "softmax", "weak")  # the kinds of SimulatedUser


class User(ABC):
    """Something that answers a batch of queries: ``answer(psi [b, d]) -> answers [b]``.

    :meth:`torchpref.ActiveLearner.run` takes one; subclass it for a human interface or
    another simulation.
    """

    @abstractmethod
    def answer(self, psi: Tensor) -> Tensor:
        """Answers to ``b`` queries given their ``psi [b, d]``: int64 ``answers [b]`` in {+1, -1}.

        A user of weak preferences may also answer ``0`` (about the same).
        """


def random_w_true(dim: int, seed: int = 0) -> Tensor:
    """A direction drawn uniformly on the unit sphere from ``seed``: ``w [d]`` float32."""
    g = torch.Generator().manual_seed(int(seed) + 7_919)  # stream apart from the learner's
    return as_unit(torch.randn(dim, generator=g, dtype=torch.float64)).float()


def oracle_agreement(w_true: Tensor, psi: Tensor, beta: float | Tensor) -> Tensor:
    """How often a softmax user of rationality ``beta`` agrees with the oracle over ``psi``.

    The mean over the pool's pairs of ``sigmoid(beta |w . psi|)``, with ``w`` the unit
    ``w_true``: the share of its answers that match the sign of ``w . psi``.

    Args:
        w_true: ``[d]`` true weights (any non-zero length).
        psi: ``[K, d]`` feature differences.
        beta: a rationality, or ``[B]`` of them.

    Returns:
        A 0-d tensor, or ``[B]`` (float64).

    >>> oracle_agreement(torch.tensor([1.0, 0.0]), torch.tensor([[1.0, 0.0], [-2.0, 1.0]]), 1.0)
    tensor(0.8059, dtype=torch.float64)
    """
    w = as_unit(as_float32(w_true, "w_true"), "w_true").double()
    margin = (check_matrix(psi, "psi", cols=w.numel()).detach().cpu().double() @ w).abs()  # [K]
    beta = torch.as_tensor(beta, dtype=torch.float64)
    return torch.sigmoid(beta[..., None] * margin).mean(-1)


def beta_for_agreement(w_true: Tensor, psi: Tensor, agreement: float) -> float:
    """The softmax rationality at which a user agrees with the oracle on ``agreement`` of ``psi``.

    Solves :func:`oracle_agreement` ``= agreement`` by bisection in ``log beta`` (it rises
    monotonically from 0.5 at ``beta = 0`` towards 1), so that simulated users of one agreement
    are alike across tasks whose features have different scales.

    Args:
        w_true: ``[d]`` true weights.
        psi: ``[K, d]`` the pool's feature differences.
        agreement: in ``(0.5, 1)``.

    Raises:
        ValidationError: ``agreement`` outside ``(0.5, 1)``, or one the pool cannot reach (its
            pairs are ties under ``w_true``).

    >>> w, psi = torch.tensor([1.0, 0.0]), torch.tensor([[1.0, 0.0], [-2.0, 1.0]])
    >>> beta = beta_for_agreement(w, psi, 0.9)
    >>> round(float(oracle_agreement(w, psi, beta)), 6)
    0.9
    """
    if isinstance(agreement, bool) or not isinstance(agreement, (int, float)) or not 0.5 < agreement < 1:
        raise ValidationError(f"agreement must be a number in (0.5, 1), got {agreement!r}")
    low, high = -30.0, 30.0  # log beta
    if float(oracle_agreement(w_true, psi, math.exp(high))) < agreement:
        raise ValidationError(
            f"no rationality agrees with the oracle on {agreement} of these pairs: "
            "too many are ties under w_true"
        )
    for _ in range(100):
        mid = (low + high) / 2
        if float(oracle_agreement(w_true, psi, math.exp(mid))) < agreement:
            low = mid
        else:
            high = mid
    return math.exp((low + high) / 2)


class SimulatedUser(User):
    """A simulated human with true weights ``w_true``.

    ``w_true`` is normalised to unit length, so the noise is set by ``beta`` alone.

    Args:
        w_true: ``[d]`` true reward weights (any non-zero length).
        kind: ``"softmax"`` (Bradley-Terry: ``P(+1) = sigmoid(beta w . psi)``),
            ``"oracle"`` (always the sign of ``w . psi``; a tie answers +1) or ``"weak"``
            (weak preferences, :class:`~torchpref.likelihood.WeakPreference`: with
            ``Delta = beta w . psi``, ``P(+1) = sigmoid(Delta - delta)``,
            ``P(-1) = sigmoid(-Delta - delta)``, else ``0``, about the same).
        beta: rationality of the softmax or weak user.
        seed: seeds the user's own generator (its noise).
        delta: the weak user's tie threshold (``> 0``; ``None``: 1.0); only for ``"weak"``.

    Raises:
        ValueError: a ``w_true`` that is not a vector, is all zeros, or holds NaN, infinite or
            float32-overflowing values (e.g. ``1e39``); an unknown ``kind``; a non-positive beta
            or delta; a delta for a user that is not ``"weak"``.

    >>> user = SimulatedUser(torch.tensor([2.0, 0.0]), kind="oracle")
    >>> user.w_true
    tensor([1., 0.])
    >>> user.answer(torch.tensor([[0.5, 1.0], [-0.2, 3.0]]))  # psi [b, d] -> answers [b]
    tensor([ 1, -1])
    """

    def __init__(
        self,
        w_true: Tensor,
        kind: str = "softmax",
        beta: float = 1.0,
        seed: int | None = None,
        *,
        delta: float | None = None,
    ):
        w_true = as_float32(w_true, "w_true")
        if w_true.dim() != 1:
            raise ValidationError(f"w_true must be a vector, got shape {tuple(w_true.shape)}")
        if kind not in KINDS:
            raise UnknownNameError(f"unknown user '{kind}'; known: {', '.join(KINDS)}")
        check_positive(beta, "user beta")
        if delta is not None and kind != "weak":
            raise ValidationError(f"delta is the tie threshold of a weak user, not of a {kind!r} one")
        if kind == "weak":
            delta = 1.0 if delta is None else delta
            check_positive(delta, "user delta")
        self.w_true = as_unit(w_true, "w_true")
        self.kind, self.beta = kind, float(beta)
        self.delta = None if delta is None else float(delta)
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(int(seed))

    def state_dict(self) -> dict[str, Any]:
        """The user's state: tensors ``w_true [d]`` and ``generator`` (uint8), and ``kind``, ``beta``.

        A weak user's state also holds ``delta``.

        >>> user = SimulatedUser(torch.tensor([1.0, 0.0]), seed=3)
        >>> copy = SimulatedUser.from_state_dict(user.state_dict())
        >>> psi = torch.randn(8, 2, generator=torch.Generator().manual_seed(0))
        >>> bool(torch.equal(user.answer(psi), copy.answer(psi)))
        True
        """
        state = {
            "w_true": self.w_true.clone(),
            "generator": self.generator.get_state(),
            "kind": self.kind,
            "beta": self.beta,
        }
        if self.delta is not None:
            state["delta"] = self.delta
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Take the generator state :meth:`state_dict` returned, for a user of the same weights.

        Raises:
            ValidationError: the state is of a user with other weights, kind, beta or delta.
        """
        delta = state.get("delta")
        same = (
            state["kind"] == self.kind
            and float(state["beta"]) == self.beta
            and (None if delta is None else float(delta)) == self.delta
            and torch.equal(torch.as_tensor(state["w_true"], dtype=torch.float32), self.w_true)
        )
        if not same:
            raise ValidationError("the saved user has other weights, kind, beta or delta than this one")
        self.generator.set_state(state["generator"].to(torch.uint8))

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> SimulatedUser:
        """The user :meth:`state_dict` describes, its generator state included."""
        user = cls(state["w_true"], kind=state["kind"], beta=state["beta"], delta=state.get("delta"))
        # the saved weights are unit already; normalising them again may move the last bit
        user.w_true = torch.as_tensor(state["w_true"], dtype=torch.float32).clone()
        user.load_state_dict(state)
        return user

    @property
    def dim(self) -> int:
        """``d``, the length of ``w_true``."""
        return self.w_true.numel()

    def preference(self, psi: Tensor) -> Tensor:
        """The noiseless answer ``sign(w_true . psi)`` (ties +1): int64 ``answers [b]``."""
        check_matrix(psi, "psi", cols=self.dim)
        y = psi.to(self.w_true) @ self.w_true.to(psi.device)
        return torch.where(y >= 0, 1, -1).long()

    def answer(self, psi: Tensor) -> Tensor:
        """Answers to ``psi [b, d]``: int64 ``answers [b]`` in {+1, -1} (noisy for softmax).

        A weak user answers in {+1, -1, 0}: one uniform draw ``r`` per query gives ``+1`` when
        ``r < P(+1)``, ``-1`` when ``r < P(+1) + P(-1)``, else ``0``.

        >>> user = SimulatedUser(torch.tensor([1.0, 0.0]), kind="weak", beta=20.0, delta=5.0, seed=0)
        >>> user.answer(torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]]))
        tensor([ 1, -1,  0])
        """
        if self.kind == "oracle":
            return self.preference(psi)
        check_matrix(psi, "psi", cols=self.dim)
        Delta = self.beta * (psi.detach().cpu().float() @ self.w_true)
        if self.kind == "weak":
            p_a = torch.sigmoid(Delta - self.delta)
            p_b = torch.sigmoid(-Delta - self.delta)
            r = torch.rand(Delta.shape, generator=self.generator)
            out = torch.where(r < p_a, 1, torch.where(r < p_a + p_b, -1, 0))
            return out.long().to(psi.device)
        p = torch.sigmoid(Delta)
        u = torch.rand(p.shape, generator=self.generator)
        return torch.where(u < p, 1, -1).long().to(psi.device)


def load_true_features(path: str) -> Callable[..., Tensor]:
    """The function ``module:function`` names: ``f_true(states, actions, lengths) -> [N, d']``.

    Raises:
        ValidationError: not of the form ``module:function``, a module that does not import,
            no such function in it, or not callable (one line naming which).

    >>> load_true_features("torchpref.reproduce.neural_features:lane_position").__name__
    'lane_position'
    """
    import importlib

    module_name, _, name = str(path).partition(":")
    if not module_name or not name:
        raise ValidationError(f"true features must be given as module:function, got {path!r}")
    try:
        module = importlib.import_module(module_name)
    except Exception as err:  # any failure to import is the user's module's
        raise ValidationError(
            f"true features: cannot import {module_name!r} ({type(err).__name__}: {err})"
        ) from None
    fn = getattr(module, name, None)
    if fn is None or not callable(fn):
        raise ValidationError(f"true features: module {module_name!r} has no function {name!r}")
    return fn


def true_features_of(fn: Callable[..., Tensor], source: Any) -> Tensor:
    """``[N, d']`` float32 ``fn`` over every trajectory of ``source`` (a ``TrajectorySource``).

    Raises:
        ValidationError: ``fn`` does not return a finite ``[n, d']`` tensor for a chunk of ``n``.
    """
    parts = []
    for _, (states, actions, lengths) in source.chunks("cpu"):
        out = fn(states, actions, lengths)
        if not isinstance(out, Tensor) or out.dim() != 2 or out.shape[0] != states.shape[0]:
            shape = tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__
            raise ValidationError(
                f"true features must return a [N, d'] tensor for N = {states.shape[0]} trajectories, "
                f"got {shape}"
            )
        if not bool(torch.isfinite(out).all()):
            raise ValidationError("true features returned NaN or infinite values")
        parts.append(out.detach().float().cpu())
    return torch.cat(parts)


class TrueFeaturesUser(SimulatedUser):
    """A simulated user whose reward is ``w_true . f_true(xi)`` over features of its own.

    The learner sees the pool's features; this user answers each query of a batch with its
    true feature difference, looked up by the query's pool index (``answer_batch``, which the
    learners' loop calls).

    Args:
        w_true: ``[d']`` true weights over the true features.
        psi_true: ``[K, d']`` the true feature differences of the pool's K queries.
        kind: the answer model, as :class:`SimulatedUser`.
        beta: the user's rationality, as :class:`SimulatedUser`.
        seed: its answers' seed, as :class:`SimulatedUser`.
        delta: the tie threshold of weak answers, as :class:`SimulatedUser`.

    Raises:
        ValidationError: ``psi_true`` of another width than ``w_true``.

    >>> psi_true = torch.tensor([[1.0, -2.0], [0.0, 3.0]])
    >>> user = TrueFeaturesUser(torch.tensor([0.0, 1.0]), psi_true, kind="oracle")
    >>> from types import SimpleNamespace
    >>> user.answer_batch(SimpleNamespace(indices=torch.tensor([1, 0])))
    tensor([ 1, -1])
    """

    def __init__(
        self,
        w_true: Tensor,
        psi_true: Tensor,
        kind: str = "softmax",
        beta: float = 1.0,
        seed: int | None = None,
        *,
        delta: float | None = None,
    ):
        super().__init__(w_true, kind=kind, beta=beta, seed=seed, delta=delta)
        self.psi_true = check_matrix(as_float32(psi_true, "psi_true"), "psi_true", cols=self.dim)

    def answer_batch(self, batch: Any) -> Tensor:
        """Answers to a batch (``batch.indices [b]``: pool indices), with the true features."""
        idx = torch.as_tensor(batch.indices).long().cpu()
        return self.answer(self.psi_true[idx])


USERS.add("softmax", SimulatedUser)
USERS.add("oracle", SimulatedUser)
USERS.add("weak", SimulatedUser)


class TerminalUser(User):
    """A person answering at the keyboard: ``answer(psi [b, d]) -> answers [b]`` int64.

    Each query of a batch is shown and asked in turn: ``1`` (or ``left``) prefers the left
    side, A (answer ``+1``), ``2`` (``right``) prefers B (``-1``) and, for a user made with
    ``weak=True``, ``3`` (``same``) answers ``0``, about the same. Anything else asks again;
    ``q`` raises ``KeyboardInterrupt`` and the end of input ``EOFError``, so the batch is
    left unanswered (:meth:`~torchpref.ActiveLearner.run` stops; its queries stay pending).

    :meth:`~torchpref.ActiveLearner.run` hands over ``psi`` alone, so to show more than the
    feature differences the user needs the learner's ``pool``: it finds each query's row by its
    ``psi`` and prints both sides' features, or with a ``task`` renders both sides next to each
    other (``task.render``, :func:`torchpref.envs.render.side_by_side`) into a clip file in
    ``folder`` and prints its path. A query that is not in the pool (synthesised) shows its psi.

    Args:
        task: renders the two sides (needs ``pool``, whose inputs it replays).
        pool: the :class:`~torchpref.QueryPool` the learner asks from.
        weak: accept ``3`` (about the same, answer ``0``); for a learner with
            ``likelihood="weak"``.
        folder: where the clips go (default: a new temporary folder).
        max_frames: at most this many frames per side.
        fps: the clips' frame rate.
        suffix: ``".gif"`` (Pillow) or ``".mp4"`` (imageio-ffmpeg).
        input_fn: reads one line after a prompt (default ``input``).
        output: where queries and prompts are printed (default ``sys.stdout``).

    >>> answers = iter(["2", "maybe", "1"])
    >>> import io; user = TerminalUser(input_fn=lambda prompt: next(answers), output=io.StringIO())
    >>> user.answer(torch.tensor([[0.5, 1.0], [-0.2, 3.0]]))  # psi [b, d] -> answers [b]
    tensor([-1,  1])
    """

    def __init__(
        self,
        task: Any = None,
        pool: Any = None,
        *,
        weak: bool = False,
        folder: Any = None,
        max_frames: int = 60,
        fps: float = 15.0,
        suffix: str = ".gif",
        input_fn: Any = input,
        output: Any = None,
    ):
        if task is not None and (pool is None or pool.inputs is None):
            raise ValidationError("TerminalUser renders a task's queries from their pool inputs: pass pool=")
        if suffix not in (".gif", ".mp4"):
            raise ValidationError(f"clips are .gif or .mp4, not {suffix!r}")
        check_positive(max_frames, "max_frames")
        check_positive(fps, "fps")
        self.task, self.pool, self.weak = task, pool, bool(weak)
        self.folder, self.max_frames, self.fps, self.suffix = folder, int(max_frames), float(fps), suffix
        self.input_fn, self.output = input_fn, output
        self.asked = 0  # queries shown so far (numbers the clip files)

    def _say(self, text: str = "") -> None:
        import sys

        print(text, file=sys.stdout if self.output is None else self.output, flush=True)

    def _pool_index(self, row: Tensor) -> int | None:
        if self.pool is None or row.numel() != self.pool.dim:
            return None
        hits = (self.pool.psi == row.to(self.pool.psi)).all(1).nonzero()
        return int(hits[0, 0]) if hits.numel() else None

    def _clip(self, index: int):
        import tempfile
        from pathlib import Path

        from .envs.render import side_by_side, write_clip

        if self.folder is None:
            self.folder = tempfile.mkdtemp(prefix="torchpref-terminal-user-")
        a, b = self.pool.inputs[index].cpu()
        frames = side_by_side(
            self.task.render(a, max_frames=self.max_frames),
            self.task.render(b, max_frames=self.max_frames),
            labels=("1: left", "2: right"),
        )
        return write_clip(frames, Path(self.folder) / f"query{self.asked}{self.suffix}", fps=self.fps)

    def _show(self, row: Tensor) -> None:
        index = self._pool_index(row)
        if index is not None and self.task is not None:
            self._say(f"  clip (left: 1, right: 2): {self._clip(index)}")
        elif index is not None:
            a, b = self.pool.features[index].tolist()
            for i, (x, y) in enumerate(zip(a, b)):
                self._say(f"  feature {i}:  left {x:>10.4g}   right {y:>10.4g}")
        else:
            self._say(f"  psi = features(left) - features(right): {[round(v, 4) for v in row.tolist()]}")

    def _ask(self) -> int:
        choices = {"1": 1, "left": 1, "2": -1, "right": -1}
        if self.weak:
            choices.update({"3": 0, "same": 0})
        prompt = "Which is better? [1/left, 2/right" + (", 3/same" if self.weak else "") + ", q quit] "
        while True:
            text = str(self.input_fn(prompt)).strip().lower()
            if text in ("q", "quit"):
                raise KeyboardInterrupt("stopped at the keyboard")
            if text in choices:
                return choices[text]
            self._say(f"please type {'1, 2 or 3' if self.weak else '1 or 2'} (or q to stop), not {text!r}")

    def answer(self, psi: Tensor) -> Tensor:
        """Ask each of ``psi [b, d]``'s queries at the keyboard: int64 ``answers [b]`` on psi's device.

        The answers are in {+1, -1} (and ``0`` for a ``weak`` user).
        """
        check_matrix(psi, "psi")
        rows = psi.detach().cpu().float()
        out = []
        for i, row in enumerate(rows):
            self.asked += 1
            self._say(f"query {self.asked} ({i + 1} of {len(rows)} in this batch)")
            self._show(row)
            out.append(self._ask())
        return torch.tensor(out, dtype=torch.int64, device=psi.device)
