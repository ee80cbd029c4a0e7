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
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from .checks import check_finite, check_integer
from .errors import UnknownNameError, UnsupportedError, ValidationError

if TYPE_CHECKING:
    from .envs import Task
    from .objectives import Objective
    from .pool import QueryPool

GRADIENTS = ("autograd", "finite_difference")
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
def to_unit(x: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """``(x - low) / (high - low)``; a zero-width coordinate maps to 0.5. Shapes broadcast."""
    width = high - low
    safe = torch.where(width > 0, width, torch.ones_like(width))
    return torch.where(width > 0, (x - low) / safe, torch.full_like(x, 0.5))


def from_unit(u: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """``low + (high - low) * u`` clamped into ``[low, high]`` (rounding never leaves the box)."""
    return torch.clamp(low + (high - low) * u, min=low, max=high)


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


# ---- optimisers --------------------------------------------------------------------------
@dataclass(frozen=True)
class _Run:
    iterations: int
    evaluations: int
    status: str


def maximise_lbfgs(
    fn: Callable[[Tensor], Tensor],
    x0: Tensor,
    max_iter: int,
    history_size: int = 10,
    tolerance_grad: float = 1e-9,
    tolerance_change: float = 1e-12,
    max_line_search: int = 25,
) -> tuple[Tensor, _Run]:
    """Maximise ``S`` independent problems at once with a batched L-BFGS.

    Each row is its own problem with its own curvature history, step and line search (Armijo
    backtracking from the full quasi-Newton step with quadratic interpolation; curvature pairs
    with ``s . y <= 0`` are skipped) and its own stopping test; one call of ``fn`` evaluates
    every row still running, so a simulator sees one batch per evaluation. Rows do not wait for
    one another: a row stuck at a kink stops alone. (``torch.optim.LBFGS`` on the sum of the
    rows would share one line search and one history, so the slowest row holds back the others.)

    Args:
        fn: the problem, row by row: maps any ``S' x n`` points to their ``S'`` values,
            differentiably (each row's value depends on that row only; rows that have stopped
            are left out of later calls).
        x0: ``[S, n]`` starting points (unconstrained).
        max_iter: iteration cap per row.
        history_size: curvature pairs kept per row.
        tolerance_grad: a row stops when its largest gradient entry is below this.
        tolerance_change: a row stops when its value changes by less than this times
            ``1 + |value|``, or its step by less than this.
        max_line_search: backtracking halvings before a row is declared stuck.

    Returns:
        ``[S, n]`` the points reached, and iterations (of the longest-running row), batched
        evaluations and status (``"converged"``, or ``"max_iter"`` when a row hit the cap).
    """
    S, n = x0.shape
    m = history_size
    evaluations = 0

    def value_and_grad(x: Tensor) -> tuple[Tensor, Tensor]:
        nonlocal evaluations
        evaluations += 1
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            f = -fn(x)  # minimise -value
            (g,) = torch.autograd.grad(f.sum(), x)
        return f.detach(), g.detach()

    x = x0.detach().clone()
    f, g = value_and_grad(x)
    s_hist, y_hist = x.new_zeros(S, m, n), x.new_zeros(S, m, n)
    rho, valid = x.new_zeros(S, m), torch.zeros(S, m, dtype=torch.bool, device=x.device)
    active = g.abs().amax(1) > tolerance_grad
    iterations = torch.zeros(S, dtype=torch.int64, device=x.device)
    first = torch.ones(S, dtype=torch.bool, device=x.device)
    for _ in range(max_iter):
        if not bool(active.any()):
            break
        idx = active.nonzero().squeeze(1)
        xa, fa, ga = x[idx], f[idx], g[idx]
        d = -_two_loop(ga, s_hist[idx], y_hist[idx], rho[idx], valid[idx])
        gd = (ga * d).sum(1)
        bad = gd >= 0  # not a descent direction: forget the history, go downhill
        if bool(bad.any()):
            valid[idx[bad]] = False
            d = torch.where(bad[:, None], -ga, d)
            gd = torch.where(bad, -(ga * ga).sum(1), gd)
        # first step of a row: a unit step in the l1 sense, as torch.optim.LBFGS does
        t = torch.where(first[idx] | bad, (1.0 / ga.abs().sum(1)).clamp(max=1.0), torch.ones_like(fa))
        searching = torch.ones_like(fa, dtype=torch.bool)
        x_new, f_new, g_new = xa.clone(), fa.clone(), ga.clone()
        for _ in range(max_line_search):
            rows = searching.nonzero().squeeze(1)
            f_try, g_try = value_and_grad(xa[rows] + t[rows, None] * d[rows])
            ok = torch.isfinite(f_try) & (f_try <= fa[rows] + 1e-4 * t[rows] * gd[rows])
            good = rows[ok]
            x_new[good] = xa[good] + t[good, None] * d[good]
            f_new[good], g_new[good] = f_try[ok], g_try[ok]
            searching[good] = False
            if not bool(searching.any()):
                break
            # next trial: the minimiser of the quadratic through f(0), f'(0) and f(t), kept
            # within [0.1 t, 0.5 t]
            tr = t[rows]
            curv = f_try - fa[rows] - gd[rows] * tr
            quad = torch.where(curv > 0, -gd[rows] * tr * tr / (2 * curv), 0.5 * tr)
            quad = torch.where(torch.isfinite(quad), quad, 0.5 * tr)
            t[rows] = torch.where(ok, tr, torch.minimum(torch.maximum(quad, 0.1 * tr), 0.5 * tr))
        step = x_new - xa
        yk = g_new - ga
        sy = (step * yk).sum(1)
        update = ~searching & (sy > 1e-10 * step.norm(dim=1) * yk.norm(dim=1))
        if bool(update.any()):
            u = idx[update]
            s_hist[u] = torch.cat([s_hist[u, 1:], step[update, None]], 1)
            y_hist[u] = torch.cat([y_hist[u, 1:], yk[update, None]], 1)
            rho[u] = torch.cat([rho[u, 1:], (1.0 / sy[update])[:, None]], 1)
            valid[u] = torch.cat([valid[u, 1:], valid.new_ones(len(u), 1)], 1)
        x[idx], f[idx], g[idx] = x_new, f_new, g_new
        first[idx] = False
        iterations[idx] += 1
        done = (
            searching  # no step decreased the value: stuck (e.g. at a kink)
            | (g_new.abs().amax(1) <= tolerance_grad)
            | ((fa - f_new).abs() <= tolerance_change * (1 + f_new.abs()))
            | (step.abs().amax(1) <= tolerance_change)
        )
        active[idx[done]] = False
    status = "max_iter" if bool(active.any()) else "converged"
    return x, _Run(int(iterations.max()), evaluations, status)


def _two_loop(g: Tensor, s: Tensor, y: Tensor, rho: Tensor, valid: Tensor) -> Tensor:
    """``H g`` by the L-BFGS two-loop recursion, batched over rows.

    Args:
        g: ``[S, n]`` gradients.
        s: ``[S, m, n]`` steps, oldest first.
        y: ``[S, m, n]`` gradient changes, oldest first.
        rho: ``[S, m]`` ``1 / (s . y)``.
        valid: ``[S, m]`` which history entries hold a pair.
    """
    m = s.shape[1]
    q = g.clone()
    alpha = g.new_zeros(g.shape[0], m)
    for i in range(m - 1, -1, -1):
        a = torch.where(valid[:, i], rho[:, i] * (s[:, i] * q).sum(1), torch.zeros_like(rho[:, i]))
        alpha[:, i] = a
        q = q - a[:, None] * y[:, i]
    # scale by s.y / y.y of the newest pair (1 without history)
    sy = (s[:, -1] * y[:, -1]).sum(1)
    yy = (y[:, -1] * y[:, -1]).sum(1)
    gamma = torch.where(valid[:, -1], sy / yy.clamp_min(torch.finfo(g.dtype).tiny), torch.ones_like(sy))
    r = gamma[:, None] * q
    for i in range(m):
        b = rho[:, i] * (y[:, i] * r).sum(1)
        r = r + torch.where(valid[:, i], alpha[:, i] - b, torch.zeros_like(b))[:, None] * s[:, i]
    return r


class _Budget(Exception):
    """Raised inside SciPy's search when a start has used its evaluations."""


def maximise_finite_difference(
    fn, x0: Tensor, low: Tensor, high: Tensor, max_iter: int, max_evals: int | None, fd_step: float
) -> tuple[list[Tensor], _Run]:
    """Maximise ``fn`` from each start with SciPy's L-BFGS-B and forward differences.

    SciPy checks its own ``maxfun`` only between iterations (a line search can overrun it many
    times over), so the evaluation cap is enforced here: the start stops at its ``max_evals``-th
    evaluation and keeps the best point it evaluated.

    Args:
        fn (Callable[[Tensor], Tensor]): maps one ``n`` point (no grad) to a scalar tensor.
        x0: ``[S, n]`` starts inside the box.
        low: ``[n]`` lower bounds.
        high: ``[n]`` upper bounds.
        max_iter: iteration cap per start.
        max_evals: evaluation cap per start (finite-difference evaluations included).
        fd_step: forward-difference step as a fraction of each coordinate's range.

    Returns:
        The ``S`` optimised points (each ``n``) and the summed iterations, evaluations and the
        worst status.
    """
    import numpy as np
    from scipy.optimize import minimize

    n = x0.shape[1]
    cap = math.inf if max_evals is None else max_evals
    results, iterations, evaluations, worst = [], 0, 0, 0
    with torch.no_grad():
        for start in to_unit(x0, low, high).cpu().numpy().astype(np.float64):
            seen = {"count": 0, "best": math.inf, "u": start.copy(), "nit": 0}

            def unit_fn(u, seen=seen) -> float:
                if seen["count"] >= cap:
                    raise _Budget
                seen["count"] += 1
                x = from_unit(torch.as_tensor(u, dtype=low.dtype, device=low.device), low, high)
                value = -float(fn(x))
                if value < seen["best"]:
                    seen["best"], seen["u"] = value, np.array(u, dtype=np.float64)
                return value

            def count_iteration(*_, seen=seen) -> None:
                seen["nit"] += 1

            options: dict[str, Any] = {"maxiter": max_iter, "eps": fd_step}
            try:
                res = minimize(
                    unit_fn,
                    start,
                    method="L-BFGS-B",
                    bounds=[(0.0, 1.0)] * n,
                    options=options,
                    callback=count_iteration,
                )
                code, u, nit = min(int(res.status), 2), res.x, int(res.nit)
            except _Budget:
                code, u, nit = 1, seen["u"], seen["nit"]
            u = torch.as_tensor(np.clip(u, 0.0, 1.0), dtype=low.dtype, device=low.device)
            results.append(from_unit(u, low, high))
            iterations += nit
            evaluations += seen["count"]
            worst = max(worst, code)
    status = ("converged", "max_iter", "abnormal")[worst]
    return results, _Run(iterations, evaluations, status)


# ---- query synthesis ---------------------------------------------------------------------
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
        gradient: ``"auto"`` (autograd when ``task.differentiable``), ``"autograd"`` or
            ``"finite_difference"`` (forces SciPy's L-BFGS-B with finite differences).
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
        gradient = "autograd" if task.differentiable else "finite_difference"
    if gradient == "autograd" and not task.differentiable:
        raise UnsupportedError(
            f"task '{task.name}' is not differentiable; use gradient='finite_difference' (or 'auto')"
        )
    fd = gradient == "finite_difference"
    num_starts = _count(num_starts, 2 if fd else 8, "num_starts", minimum=1)
    pool_starts = _count(pool_starts, 1 if fd else 4, "pool_starts", minimum=0)
    max_iter = _count(max_iter, 20 if fd else 50, "max_iter", minimum=1)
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
        max_evals = max_iter * (4 * z + 2) if max_evals is None else _count(max_evals, 0, "max_evals", 1)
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
        module = QueryModule(task, objective, init, low, high, min_separation)
        theta, run = maximise_lbfgs(module.values, module.box.theta, max_iter)
        with torch.no_grad():
            module.box.theta.copy_(theta)
            found = module.inputs()
        optimised = [found, snap_to_bounds(found, low, high)]

    # Choose among the starts as given and the optimised points, by the true objective.
    candidates = torch.cat([init, *optimised])
    sources = kinds + ["optimised"] * (candidates.shape[0] - S)
    with torch.no_grad():
        values, psi = query_values(task, objective, candidates)
    separated = psi.norm(dim=-1) >= min_separation
    if not bool(separated.any()):
        raise ValidationError(
            f"every candidate query has |psi| < min_separation={min_separation:g}; the task's "
            "features barely change with its inputs, so lower min_separation"
        )
    score = torch.where(separated, values, torch.full_like(values, -math.inf))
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
    values = torch.where(psi.norm(dim=-1) >= min_separation, values, torch.full_like(values, -math.inf))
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


def _count(value: int | None, default: int, name: str, minimum: int) -> int:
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
    "from_unit",
    "maximise_finite_difference",
    "maximise_lbfgs",
    "query_values",
    "separation_penalty",
    "snap_to_bounds",
    "synthesize_query",
    "to_unit",
]
