"""Non-batch active querying: synthesise one query by continuous optimisation of an objective.

The paper's baseline (Sadigh et al. 2017; Biyik & Sadigh 2018) maximises the volume-removal
objective over both trajectories' full inputs with L-BFGS and finite-difference gradients. Here a
query is an ``nn.Module`` whose parameters are the two inputs, and differentiable tasks give the
exact gradient through autograd.

Two gradient paths, one interface (:func:`synthesize_query`):

- ``"autograd"`` (differentiable tasks): all ``S`` starts form one ``[S, 2, z]`` parameter of a
  :class:`QueryModule`, and a batched L-BFGS (:func:`maximise_lbfgs`) runs every start as its own
  problem (own history, line search and stopping test) with one batched features call per
  evaluation, exact gradients from autograd. The box is handled
  by a smooth reparameterisation, ``x = low + (high - low) * sigmoid(theta)``, so every iterate is
  inside the bounds; starts are mapped back with the logit after moving them a relative
  ``margin`` inside the box. Points the optimiser leaves within a relative ``1e-3`` of a bound are
  also tried snapped onto it (the sigmoid only reaches a bound in the limit).
- ``"finite_difference"`` (black-box tasks, or forced for comparison): SciPy's ``L-BFGS-B`` with
  its own forward-difference gradient and true box constraints, one start after another, as in
  the paper's code, with caps (starts, iterations, evaluations) so a query takes bounded time.
  The search runs in unit-box coordinates ``(x - low) / (high - low)``, so ``fd_step`` is a
  fraction of each input's range.

Both paths maximise the same penalised value and choose among the same candidates: every start
as given and every optimised start. The result is therefore never worse than the best start, in
particular the best pool query for the same samples. A query whose sides coincide
(``|psi| < min_separation``) is penalised during the search and never returned: the softmax
volume removal reaches its maximum 0.5 at ``psi = 0``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from .checks import check_finite, check_integer
from .errors import UnknownNameError, UnsupportedError, ValidationError
from .finite_differences import FiniteDifferenceTask
from .maximise import from_unit, maximise_finite_difference, maximise_lbfgs, to_unit
from .surrogate import SurrogateTask, surrogate_for

if TYPE_CHECKING:
    from .envs import Task
    from .objectives import Objective
    from .pool import QueryPool

GRADIENTS = ("autograd", "finite_difference", "surrogate")
PENALTY = 1.0  # size of the separation penalty; objective values are O(1) (VR <= 0.5, IG <= ln 2)
SNAP = 1e-3  # relative distance to a bound under which a coordinate is also tried on the bound


@dataclass(frozen=True)
class SynthesisResult:
    """One synthesised query and how it was found.

    Attributes:
        inputs: ``[2, z]`` the query's two inputs (A, B), inside the task's bounds.
        psi: ``[d]`` feature difference ``phi(A) - phi(B)``.
        value: objective value at the result.
        pool_value: the best pool start's value (``-inf`` without a pool).
        iterations: L-BFGS iterations (of the one batched run for autograd; summed over the
            per-start runs for finite differences).
        evaluations: objective evaluations (batched evaluations of all starts for autograd;
            single-query evaluations, finite-difference ones included, otherwise).
        status: ``"converged"``, ``"max_iter"`` (a cap was reached) or ``"abnormal"`` (the line
            search failed).
        seconds: wall-clock time of the whole call.
        gradient: ``"autograd"`` or ``"finite_difference"``.
        starts: number of starts (random plus pool).
        source: where the result comes from: ``"optimised"``, or ``"pool"`` / ``"random"`` when an
            unchanged start was best.
    """

    inputs: Tensor
    psi: Tensor
    value: float
    pool_value: float
    iterations: int
    evaluations: int
    status: str
    seconds: float
    gradient: str
    starts: int
    source: str


# ---- the box map ---------------------------------------------------------------------------
def snap_to_bounds(x: Tensor, low: Tensor, high: Tensor, rel_tol: float = SNAP) -> Tensor:
    """``x`` with every coordinate within ``rel_tol * (high - low)`` of a bound moved onto it."""
    tol = rel_tol * (high - low)
    x = torch.where(x - low <= tol, low.expand_as(x), x)
    return torch.where(high - x <= tol, high.expand_as(x), x)


class BoxInputs(nn.Module):
    """``S`` points in the box ``[low, high]^n`` through ``low + (high - low) * sigmoid(theta)``.

    Args:
        init: ``[S, n]`` starting points inside the box.
        low: ``[n]`` lower bounds.
        high: ``[n]`` upper bounds.
        margin: starts are first moved a relative ``margin`` inside the box, where the logit is
            finite and the sigmoid's slope is not vanishingly small.
    """

    def __init__(self, init: Tensor, low: Tensor, high: Tensor, margin: float = 1e-4):
        super().__init__()
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        u = to_unit(init, low, high).clamp(margin, 1 - margin)
        self.theta = nn.Parameter(torch.logit(u))

    def map(self, theta: Tensor) -> Tensor:
        """``S' x n`` points in the box for ``S' x n`` unconstrained ``theta``."""
        return from_unit(torch.sigmoid(theta), self.low, self.high)

    def forward(self) -> Tensor:
        """``[S, n]`` points, inside the box."""
        return self.map(self.theta)


def query_values(task: Task, objective: Objective, inputs: Tensor) -> tuple[Tensor, Tensor]:
    """Objective values of ``S`` queries from one batched features call.

    Args:
        task: the task.
        objective: maps ``[S, d]`` feature differences to ``S`` values.
        inputs: ``[S, 2, z]`` both sides' inputs.

    Returns:
        ``(values [S], psi [S, d])``.
    """
    S, _, z = inputs.shape
    phi = task.features(inputs.reshape(2 * S, z)).reshape(S, 2, -1)
    psi = phi[:, 0] - phi[:, 1]
    return objective(psi), psi


def separation_penalty(psi: Tensor, min_separation: float) -> Tensor:
    """``PENALTY * relu(1 - |psi|^2 / min_separation^2)`` per row of ``psi [S, d]``.

    Smooth where ``psi`` is far from zero, and 0 from ``|psi| = min_separation`` on.
    """
    if min_separation <= 0:
        return psi.new_zeros(psi.shape[0])
    return PENALTY * torch.relu(1 - psi.pow(2).sum(-1) / min_separation**2)


class QueryModule(nn.Module):
    """``S`` candidate queries as one module; ``forward() -> S`` penalised objective values.

    The parameter is an ``[S, 2, z]`` tensor in the unconstrained space of :class:`BoxInputs`:
    each side has its own initial state and controls.

    Args:
        task: the task (differentiable for gradients to flow).
        objective: maps ``[S, d]`` to ``S`` values.
        init: ``[S, 2, z]`` starting queries inside the bounds.
        low: ``[z]`` lower bounds of one input.
        high: ``[z]`` upper bounds of one input.
        min_separation: queries with ``|psi|`` below it are penalised.
    """

    def __init__(
        self,
        task: Task,
        objective: Objective,
        init: Tensor,
        low: Tensor,
        high: Tensor,
        min_separation: float,
    ):
        super().__init__()
        S, _, z = init.shape
        self.task, self.objective, self.z = task, objective, z
        self.min_separation = float(min_separation)
        self.box = BoxInputs(init.reshape(S, 2 * z), low.repeat(2), high.repeat(2))

    def inputs(self) -> Tensor:
        """``[S, 2, z]`` the current queries."""
        return self.box().reshape(-1, 2, self.z)

    def values(self, theta: Tensor) -> Tensor:
        """``S'`` penalised values at ``S' x 2z`` unconstrained parameters (any subset of starts)."""
        values, psi = query_values(self.task, self.objective, self.box.map(theta).reshape(-1, 2, self.z))
        return values - separation_penalty(psi, self.min_separation)

    def forward(self) -> Tensor:
        """Penalised objective values ``[S]`` of the current queries."""
        return self.values(self.box.theta)


# ---- the search for one query --------------------------------------------------------------
def synthesize_query(
    task: Task,
    objective: Objective,
    *,
    pool: QueryPool | None = None,
    exclude: Tensor | None = None,
    num_starts: int | None = None,
    pool_starts: int | None = None,
    max_iter: int | None = None,
    generator: torch.Generator | None = None,
    min_separation: float = 1e-3,
    gradient: str = "auto",
    polish: int | None = None,
    max_evals: int | None = None,
    fd_step: float = 1e-6,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device | None = None,
) -> SynthesisResult:
    """Synthesise the query that maximises ``objective`` over both sides' full inputs.

    Args:
        task: a ``torchpref.envs.Task``.
        objective: an objective over the current posterior samples (``psi [N, d] -> [N]``,
            e.g. ``VolumeRemoval`` in either likelihood form or ``InformationGain``).
        pool: optional; anything with ``.inputs`` (``[K, 2, z]``) and ``.psi`` (``[K, d]``). Its
            ``pool_starts`` best queries under ``objective`` join the starts, so the result is
            never worse than the pool's best (separated) query.
        exclude: optional ``K`` bool, True for pool queries that may not be starts (e.g. those
            already asked).
        num_starts: random starts, drawn uniformly in the bounds (default 8 with autograd,
            2 with finite differences).
        pool_starts: pool starts (default 4 with autograd, 1 with finite differences; clamped
            to K).
        max_iter: L-BFGS iterations (default 50 with autograd, 20 with finite differences; per
            start for finite differences).
        generator: draws the random starts (CPU); ``None`` uses a fresh ``torch.Generator()``
            (its fixed default seed), so calls are deterministic either way.
        min_separation: queries with ``|psi| < min_separation`` (A and B coincide) are
            penalised during the search and never returned; 0 turns the guard off.
        gradient: ``"auto"`` (autograd where ``task.differentiable`` and its gradients are
            cheap and the task does not ask for the surrogate, else the features surrogate),
            ``"autograd"``, ``"surrogate"`` or ``"finite_difference"`` (forces SciPy's
            L-BFGS-B with finite differences).
        polish: surrogate only: how many of the best candidates (by the true objective) are
            then optimised a few more L-BFGS iterations through the task itself: with autograd
            where its gradients are cheap, else with gradients from batched forward differences
            (:class:`~torchpref.finite_differences.FiniteDifferenceTask`); default 2 on a
            differentiable task, else 0 (the surrogate's optimum is near the true one, the
            polish closes the gap). Skipped when the best candidate is already within
            ``POLISH_SKIP_GAP`` (1e-4) of the objective's ``upper_bound``.
        max_evals: finite differences only: evaluation cap per start (default
            ``max_iter * (4 z + 2)``, about two gradients per iteration).
        fd_step: finite differences only: the step as a fraction of each input's range.
        dtype: the optimisation's floating dtype (the objective is evaluated in it).
        device: where it runs; default the objective's samples' device (else CPU).

    Returns:
        A :class:`SynthesisResult`; ``inputs`` is ``[2, z]`` and ``psi`` is ``d``, both in
        ``dtype`` on ``device``.

    Raises:
        ValueError: for bad counts, an unknown gradient, an objective or pool of the wrong
            width, autograd on a non-differentiable task, or when every candidate is degenerate.
    """
    t0 = time.perf_counter()
    if gradient not in ("auto", *GRADIENTS):
        raise UnknownNameError(f"unknown gradient '{gradient}'; known: auto, {', '.join(GRADIENTS)}")
    if gradient == "auto":
        autograd = task.differentiable and task.cheap_gradients and not task.surrogate_synthesis
        gradient = "autograd" if autograd else "surrogate"
    if gradient == "autograd" and not task.differentiable:
        raise UnsupportedError(
            f"task '{task.name}' is not differentiable; use gradient='finite_difference' (or 'auto')"
        )
    fd = gradient == "finite_difference"
    num_starts = check_count(num_starts, 2 if fd else 8, "num_starts", minimum=1)
    pool_default = 1 if fd else 8 if gradient == "surrogate" else 4
    pool_starts = check_count(pool_starts, pool_default, "pool_starts", minimum=0)
    max_iter = check_count(max_iter, 20 if fd else 50, "max_iter", minimum=1)
    can_polish = gradient == "surrogate" and task.differentiable
    polish = check_count(polish, 2 if can_polish else 0, "polish", minimum=0)
    if polish and not can_polish:
        raise UnsupportedError(
            "polish refines surrogate candidates through the task itself: it needs gradient='surrogate' "
            "on a differentiable task"
        )
    if not (isinstance(min_separation, (int, float)) and min_separation >= 0):
        raise ValidationError(f"min_separation must be a number >= 0, got {min_separation!r}")
    if not fd_step > 0:
        raise ValidationError(f"fd_step must be positive, got {fd_step!r}")
    if device is None:
        samples = getattr(objective, "samples", None)
        device = samples.device if isinstance(samples, Tensor) else torch.device("cpu")
    objective = _objective_in(objective, dtype, device)
    d, z = task.feature_dim, task.input_dim
    obj_dim = getattr(objective, "dim", d)
    if obj_dim != d:
        raise ValidationError(f"objective has {obj_dim} features but task '{task.name}' has {d}")
    low, high = task.bounds(dtype, device)

    # Starts: random ones, then the pool's best queries for the same samples.
    random_init = task.sample_inputs(2 * num_starts, generator=generator, dtype=dtype, device=device)
    init = [random_init.reshape(num_starts, 2, z)]
    kinds = ["random"] * num_starts
    if pool is not None and pool_starts > 0:
        best = _best_pool_queries(pool, objective, pool_starts, min_separation, d, z, dtype, device, exclude)
        init.append(torch.clamp(best, min=low, max=high))
        kinds += ["pool"] * best.shape[0]
    init = torch.cat(init)
    S = init.shape[0]

    def penalised(inputs: Tensor) -> Tensor:  # S x 2 x z -> S
        values, psi = query_values(task, objective, inputs)
        return values - separation_penalty(psi, min_separation)

    if fd:
        max_evals = max_iter * (4 * z + 2) if max_evals is None else check_count(max_evals, 0, "max_evals", 1)
        points, run = maximise_finite_difference(
            lambda x: penalised(x.reshape(1, 2, z))[0],
            init.reshape(S, 2 * z),
            low.repeat(2),
            high.repeat(2),
            max_iter,
            max_evals,
            float(fd_step),
        )
        optimised = [torch.stack(points).reshape(S, 2, z)]
    else:
        through = SurrogateTask(task, surrogate_for(task, pool)) if gradient == "surrogate" else task
        module = QueryModule(through, objective, init, low, high, min_separation)
        theta, run = maximise_lbfgs(module.values, module.box.theta, max_iter)
        with torch.no_grad():
            module.box.theta.copy_(theta)
            found = module.inputs()
        optimised = [found, snap_to_bounds(found, low, high)]

    # Choose among the starts as given and the optimised points, by the true objective.
    candidates = torch.cat([init, *optimised])
    with torch.no_grad():
        values, psi = query_values(task, objective, candidates)
    score = _separated(values, psi, min_separation)
    if polish and _can_improve(objective, score):
        polished = _polished(task, objective, candidates, score, polish, low, high, min_separation)
        with torch.no_grad():
            more_values, more_psi = query_values(task, objective, polished)
        candidates = torch.cat([candidates, polished])
        values, psi = torch.cat([values, more_values]), torch.cat([psi, more_psi])
        score = _separated(values, psi, min_separation)
    sources = kinds + ["optimised"] * (candidates.shape[0] - S)
    if not bool((score > -math.inf).any()):
        raise ValidationError(
            f"every candidate query has |psi| < min_separation={min_separation:g}; the task's "
            "features barely change with its inputs, so lower min_separation"
        )
    is_pool = torch.tensor([k == "pool" for k in sources], device=device)
    pool_value = float(score[is_pool].max()) if bool(is_pool.any()) else -math.inf
    i = int(torch.argmax(score))
    return SynthesisResult(
        inputs=candidates[i],
        psi=psi[i],
        value=float(values[i]),
        pool_value=pool_value,
        iterations=run.iterations,
        evaluations=run.evaluations,
        status=run.status,
        seconds=time.perf_counter() - t0,
        gradient=gradient,
        starts=S,
        source=sources[i],
    )


POLISH_ITER = 15  # through autograd
# Through forward differences each evaluation is a rollout, and a line search takes several:
# on 4 MountainCar queries 5 iterations came within 2.1% of 15's value (0 to 2.1%) in a third of the time.
FD_POLISH_ITER = 5
# Where the objective is flat at its best, a line search of 25 halvings found nothing better and cost
# up to 97 rollouts a query. On 20 posteriors where it is not flat, 4 halvings gave the same values
# on 12 and at least 0.993 of them on the others.
FD_POLISH_LINE_SEARCH = 4


# A candidate this close to the objective's upper bound is asked as it is: late in a MountainCar
# run volume removal sits at 0.49996 to 0.5 from the pool alone, and the polish gained 4e-5.
POLISH_SKIP_GAP = 1e-4


def _separated(values: Tensor, psi: Tensor, min_separation: float) -> Tensor:
    """``values [S]``, with -inf where ``|psi| < min_separation`` (``psi [S, d]``): never chosen."""
    return torch.where(psi.norm(dim=-1) >= min_separation, values, torch.full_like(values, -math.inf))


def _can_improve(objective, score: Tensor) -> bool:
    """Whether polishing can pay: the best candidate is not within ``POLISH_SKIP_GAP`` of the bound.

    ``score [S]``: the candidates' :func:`_separated` values; an objective without a known
    ``upper_bound`` can always improve.
    """
    bound = getattr(objective, "upper_bound", None)
    return bound is None or float(score.max()) < bound - POLISH_SKIP_GAP


def _polished(
    task: Task,
    objective,
    candidates: Tensor,
    score: Tensor,
    count: int,
    low: Tensor,
    high: Tensor,
    min_separation: float,
) -> Tensor:
    """The ``count`` best of ``candidates [S, 2, z]`` by ``score [S]``, optimised further.

    ``score`` holds their true values, -inf where not separated. A few L-BFGS iterations through
    the task itself (autograd, or batched forward differences where its autograd is costly), from
    the surrogate's answers: ``[2 * count, 2, z]`` (each polished point and its bound-snapped copy).
    """
    best = candidates[torch.topk(score, min(count, candidates.shape[0])).indices]
    fd = not task.cheap_gradients
    through = FiniteDifferenceTask(task) if fd else task
    module = QueryModule(through, objective, best, low, high, min_separation)
    if fd:
        theta, _ = maximise_lbfgs(
            module.values, module.box.theta, FD_POLISH_ITER, max_line_search=FD_POLISH_LINE_SEARCH
        )
    else:
        theta, _ = maximise_lbfgs(module.values, module.box.theta, POLISH_ITER)
    with torch.no_grad():
        module.box.theta.copy_(theta)
        found = module.inputs()
    return torch.cat([found, snap_to_bounds(found, low, high)])


def _best_pool_queries(
    pool, objective, k: int, min_separation: float, d: int, z: int, dtype, device, exclude=None
) -> Tensor:
    """``[k', 2, z]`` the pool queries with the highest objective values (separated ones only)."""
    inputs, psi = getattr(pool, "inputs", None), getattr(pool, "psi", None)
    if not isinstance(inputs, Tensor) or not isinstance(psi, Tensor):
        raise ValidationError("pool must have tensors .inputs (K x 2 x z) and .psi (K x d)")
    if inputs.dim() != 3 or inputs.shape[1:] != (2, z):
        raise ValidationError(f"pool inputs must be K x 2 x {z} for this task, got {tuple(inputs.shape)}")
    if psi.shape != (inputs.shape[0], d):
        raise ValidationError(f"pool psi must be {inputs.shape[0]} x {d}, got {tuple(psi.shape)}")
    check_finite(psi, "pool psi")
    psi = psi.to(dtype=dtype, device=device)
    with torch.no_grad():
        values = objective(psi)
    values = _separated(values, psi, min_separation)
    if exclude is not None:
        if not isinstance(exclude, Tensor) or exclude.dtype != torch.bool or exclude.shape != values.shape:
            raise ValidationError(f"exclude must be a bool tensor of shape ({values.shape[0]},)")
        values = values.masked_fill(exclude.to(values.device), -math.inf)
    keep = torch.isfinite(values)
    k = min(k, int(keep.sum()))
    index = torch.topk(values, k).indices
    return inputs[index.to(inputs.device)].to(dtype=dtype, device=device)


def _objective_in(objective, dtype: torch.dtype, device):
    """The objective over samples in ``dtype`` on ``device`` (a copy when they differ)."""
    samples = getattr(objective, "samples", None)
    if (
        isinstance(samples, Tensor)
        and hasattr(objective, "with_samples")
        and (samples.dtype != dtype or samples.device != torch.device(device))
    ):
        return objective.with_samples(samples.to(dtype=dtype, device=device))
    return objective


def check_count(value: int | None, default: int, name: str, minimum: int) -> int:
    """``value`` (or ``default`` when None) checked to be an integer ``>= minimum``."""
    if value is None:
        return default
    return check_integer(value, name, low=minimum)


def __getattr__(name: str):
    # ``optimal_behaviour`` lives in torchpref.behaviour, which builds on this module; this
    # module does not import it back (no import circles), so the old spelling gets the way out.
    if name in ("optimal_behaviour", "BehaviourResult", "BehaviourModule"):
        raise AttributeError(
            f"torchpref.optim has no '{name}'; it lives in torchpref.behaviour: "
            f"from torchpref.behaviour import {name}"
        )
    raise AttributeError(f"module 'torchpref.optim' has no attribute '{name}'")


__all__ = [
    "BoxInputs",
    "QueryModule",
    "SynthesisResult",
    "check_count",
    "from_unit",
    "maximise_finite_difference",
    "maximise_lbfgs",
    "query_values",
    "separation_penalty",
    "snap_to_bounds",
    "synthesize_query",
    "to_unit",
]
