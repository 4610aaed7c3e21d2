"""A small bounded quasi-Newton minimiser (BFGS with projected steps and a backtracking line search).

Fits here have a handful of parameters and each evaluation is a whole rollout, so what matters is few
evaluations: BFGS curvature, a first step of a set length, steps capped so that one step cannot jump far into an
unstable material, and an evaluation that fails (a rollout that diverged) treated as an infinite loss.

:func:`minimize_steps` is the same search written as a generator that yields the points it needs evaluated and
receives ``(f, grad)`` for each, so that several searches can be run in lock step and their evaluations batched
(the copies of one rollout); :func:`minimize` drives it with a function.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Minimum", "minimize", "minimize_steps"]

ARMIJO = 1e-4  # sufficient decrease: f(u + s) <= f(u) + ARMIJO * g.s
MAX_BACKTRACKS = 6  # each one is a whole rollout: give up early at the loss's resolution floor

CONVERGED_GRADIENT = "converged: projected gradient below tolerance"
CONVERGED_STEP = "converged: parameter step below tolerance"
CONVERGED_LOSS = "converged: loss below tolerance"
CONVERGED_RELATIVE = "converged: relative decrease of the loss below tolerance"
CONVERGED_FLOOR = "converged: no further decrease along the search direction (the loss is flat or rough at this scale)"
MAX_ITERATIONS = "stopped: maximum number of iterations"
TIME_LIMIT = "stopped: time limit"
DIVERGED = "failed: the loss is not finite at the starting point"


@dataclass
class Minimum:
    """Result of :func:`minimize`: the last accepted point, its loss and gradient, why it stopped."""

    u: np.ndarray
    f: float
    g: np.ndarray
    reason: str
    iterations: int
    evaluations: int


def minimize(fg: Callable[[np.ndarray], tuple[float, np.ndarray]], u0: np.ndarray, lower: np.ndarray,
             upper: np.ndarray, **options: Any) -> Minimum:
    """Minimises ``f`` (given with its gradient by ``fg``: ``u -> (f, grad)``, ``f = inf`` where it cannot be
    evaluated) over the box ``[lower, upper]``; ``options`` as :func:`minimize_steps`."""
    steps = minimize_steps(u0, lower, upper, **options)
    try:
        u = next(steps)
        while True:
            u = steps.send(fg(u))
    except StopIteration as stop:
        return stop.value


def minimize_steps(
    u0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    max_iterations: int = 50,
    xtol: float = 1e-6,
    gtol: float = 1e-10,
    ftol: float = 0.0,
    rtol: float = 0.0,
    first_step: float = 0.25,
    max_step: float = 1.0,
    hessian_step: float | None = None,
    inverse_hessian: np.ndarray | None = None,
    deadline: float | None = None,
    callback: Callable[[np.ndarray, float, np.ndarray], None] | None = None,
) -> Generator[np.ndarray, tuple[float, np.ndarray], Minimum]:
    """:func:`minimize` as a generator: yields each point to evaluate, is sent ``(f, grad)`` there, and returns the
    :class:`Minimum` (as ``StopIteration.value``; ``result = yield from minimize_steps(...)``).

    Args:
        xtol: stop when a step moves no coordinate by more than this.
        gtol: stop when the projected gradient's largest entry is below this.
        ftol: stop when ``f`` falls to this or below.
        rtol: stop when an accepted step lowers ``f`` by less than this fraction of it (against a noisy target
            such steps fit the noise, not the parameters).
        first_step: length (largest coordinate) of the first, steepest-descent step.
        max_step: no step moves a coordinate by more than this.
        hessian_step: if given, start from the Hessian by forward differences of the gradient with this step
            (one evaluation per coordinate) instead of the Polyak steepest-descent step: parameters of very
            different sensitivity that trade off against each other (ks and damping) then get a Newton step at
            once (a diagonally scaled step where the Hessian is not positive definite).
        inverse_hessian: if given (and ``hessian_step`` is not), the starting inverse Hessian, e.g. a Gauss-Newton
            one; it is dropped like any other once it gives a direction that does not descend.
        deadline: ``time.perf_counter()`` value after which no new iteration starts.
        callback: called with ``(u, f, g)`` after every accepted step.
    """
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    u = np.clip(np.asarray(u0, float), lower, upper)
    f, g = yield u
    evaluations = 1
    if not np.isfinite(f):
        return Minimum(u, f, g, DIVERGED, 0, evaluations)
    h_inv = None
    if hessian_step is not None and len(u) > 0:
        h_inv, extra = yield from _inverse_hessian(u, g, lower, upper, hessian_step)
        evaluations += extra
    elif inverse_hessian is not None and len(u) > 0:
        h_inv = np.array(inverse_hessian, dtype=float)
    for iteration in range(max_iterations):
        if f <= ftol:
            return Minimum(u, f, g, CONVERGED_LOSS, iteration, evaluations)
        # Coordinates at a bound whose gradient pushes outwards stay there this iteration.
        free = ~(((u <= lower) & (g > 0)) | ((u >= upper) & (g < 0)))
        gp = np.where(free, g, 0.0)
        if np.max(np.abs(gp)) <= gtol:
            return Minimum(u, f, g, CONVERGED_GRADIENT, iteration, evaluations)
        if deadline is not None and time.perf_counter() > deadline:
            return Minimum(u, f, g, TIME_LIMIT, iteration, evaluations)
        p = None
        if h_inv is not None:
            p = np.where(free, -(h_inv @ gp), 0.0)
            if p @ gp >= 0.0:  # not a descent direction: forget the curvature
                h_inv, p = None, None
        if p is None:
            # Without curvature: the Polyak step f / |g|^2 along -g (half-way to the minimum of a quadratic whose
            # minimum is 0, as a least-squares loss against a reachable target), at most `first_step` long.
            p = -gp * min(f / float(gp @ gp), first_step / np.max(np.abs(gp)))
        p *= min(1.0, max_step / np.max(np.abs(p)))
        if np.max(np.abs(np.clip(u + p, lower, upper) - u)) < xtol:
            return Minimum(u, f, g, CONVERGED_STEP, iteration, evaluations)
        alpha, slope = 1.0, float(g @ p)
        accepted = False
        for _ in range(MAX_BACKTRACKS):
            u_new = np.clip(u + alpha * p, lower, upper)
            s = u_new - u
            if np.max(np.abs(s)) < 1e-3 * xtol:
                break
            f_new, g_new = yield u_new
            evaluations += 1
            if np.isfinite(f_new) and f_new <= f + ARMIJO * float(g @ s):
                accepted = True
                break
            if np.isfinite(f_new):  # minimum of the quadratic through f, slope and f_new, kept in [0.1, 0.5] alpha
                denom = 2.0 * (f_new - f - slope * alpha)
                q = -slope * alpha * alpha / denom if denom > 0 else 0.5 * alpha
                alpha = min(max(q, 0.1 * alpha), 0.5 * alpha)
            else:
                alpha *= 0.25
        if not accepted:
            # Backtracking found no decrease along a descent direction: rounding noise hides the slope, so this is
            # the minimum within what the loss can resolve.
            return Minimum(u, f, g, CONVERGED_FLOOR, iteration, evaluations)
        y = g_new - g
        sy = float(s @ y)
        if sy > 1e-12 * np.linalg.norm(s) * np.linalg.norm(y):
            if h_inv is None:
                h_inv = np.eye(len(u)) * (sy / float(y @ y))
            rho = 1.0 / sy
            eye = np.eye(len(u))
            h_inv = (eye - rho * np.outer(s, y)) @ h_inv @ (eye - rho * np.outer(y, s)) + rho * np.outer(s, s)
        decrease = f - f_new
        u, f, g = u_new, f_new, g_new
        if callback is not None:
            callback(u, f, g)
        if np.max(np.abs(s)) < xtol:
            return Minimum(u, f, g, CONVERGED_STEP, iteration + 1, evaluations)
        if decrease <= rtol * (f + decrease):
            return Minimum(u, f, g, CONVERGED_RELATIVE, iteration + 1, evaluations)
    return Minimum(u, f, g, MAX_ITERATIONS, max_iterations, evaluations)


def _inverse_hessian(u, g, lower, upper, step):
    """Inverse of the forward-difference Hessian of the gradient at ``u``; where that is not positive definite, the
    inverse of its diagonal's magnitudes; None where a diagonal entry is 0."""
    n = len(u)
    hess = np.zeros((n, n))
    evaluations = 0
    for i in range(n):
        h = step if u[i] + step <= upper[i] else -step
        e = np.zeros(n)
        e[i] = h
        f_i, g_i = yield np.clip(u + e, lower, upper)
        evaluations += 1
        if not np.isfinite(f_i):
            return None, evaluations
        hess[:, i] = (g_i - g) / h
    hess = 0.5 * (hess + hess.T)
    lam, vec = np.linalg.eigh(hess)
    if lam.min() <= 1e-9 * np.abs(lam).max():
        # Not convex here (far from the minimum): no Newton step, but the diagonal still tells each coordinate's
        # scale, which is what a steepest-descent step between a stiff and a soft parameter lacks.
        diag = np.abs(np.diag(hess))
        if not (diag > 0).all():
            return None, evaluations
        return np.diag(1.0 / diag), evaluations
    return (vec / lam) @ vec.T, evaluations
