"""Batched maximisers of the non-batch query search: L-BFGS with autograd, and SciPy's L-BFGS-B.

:func:`maximise_lbfgs` runs every start as its own problem (own history, line search and
stopping test) with one batched evaluation per step; :func:`maximise_finite_difference` runs
SciPy's ``L-BFGS-B`` with its forward-difference gradient, one start after another, within an
evaluation budget. :func:`torchpref.optim.synthesize_query` uses both.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor


def to_unit(x: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """``(x - low) / (high - low)``; a zero-width coordinate maps to 0.5. Shapes broadcast."""
    width = high - low
    safe = torch.where(width > 0, width, torch.ones_like(width))
    return torch.where(width > 0, (x - low) / safe, torch.full_like(x, 0.5))


def from_unit(u: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """``low + (high - low) * u`` clamped into ``[low, high]`` (rounding never leaves the box)."""
    return torch.clamp(low + (high - low) * u, min=low, max=high)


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
