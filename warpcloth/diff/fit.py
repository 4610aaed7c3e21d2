"""Fitting scene parameters to a target motion: tape gradients, a bounded quasi-Newton search, a horizon curriculum
driven by what the target's frames can tell about each parameter.

The search runs in a well-scaled space: ``log`` of ks, damping and density (they span decades and only ratios
matter), the value itself for frictions, each within bounds (physical limits, and the explicit stability limit for
ks and density, see :meth:`Parameter.bounds <warpcloth.diff.params.Parameter.bounds>`). The loss of each stage is
divided by its value at the stage's start, so tolerances do not depend on the units of the target.

Information. How much the counted target frames can tell about a parameter is measured on the motion itself: the
Jacobian ``J`` of the simulated positions w.r.t. the search coordinates, by central differences of rollouts
without the tape (cheap next to a taped one). A parameter's *relative sensitivity* over a horizon is
the RMS of ``J_i`` over the points and the counted frames up to that horizon, divided by the RMS of ``x_f - x_0``
over all the counted frames: how far the cloth moves per unit of the search coordinate (a factor e for a
log-scaled parameter), relative to how far it moves at all. It does not
depend on the residual, so it is the same far from the optimum and at it. A parameter is *informative* over a
horizon when its relative sensitivity is at least :data:`INFORMATIVE`. ``J^T J`` is the Gauss-Newton Hessian of the
loss, which also gives the fit's uncertainty.

Curriculum. A long horizon makes the loss landscape rough (a cloth that swings with another period matches the
target only where the phases agree; pinned2 has a second basin at ks ~ 150 over 20 frames), so the fit first
matches the first frames and then lengthens the horizon, each stage starting where the last one ended. The
horizons are about 1/8, 1/4 and 1/2 of the target (:func:`horizon_stages`), and in addition, for a parameter that
is not informative over the first one, the target frame at which it becomes informative and a quarter and half of
the way on from there to the full horizon (the onset is re-measured at the start of each stage until a stage fits
the parameter, since it moves with the parameters). A stage fits only the parameters informative over its horizon
and holds the others (a horizon too short to see a parameter would only fit noise with it); the stage at a
parameter's onset fits it alone, the others held where the frames before fitted them. The last stage
is always the full horizon, and the result is its minimum. Earlier stages stop once a step gains less than 1e-5 of
their loss, and a stage starts from the previous stage's start instead of its end where that is better at the new
horizon: against a noisy target, a horizon too short to see a parameter only fits the noise with it.

Stopping. The last stage does not stop on the quasi-Newton search's own rule alone: the loss over a long horizon
with contact is rough at small scales, and the search can stall (no decrease along its direction, or a step below
``xtol``) far from the minimum of a parameter the late frames determine. When it stops, the Gauss-Newton step
``-(J^T J)^-1 J^T r`` (``r`` the residual) is computed there. The fit stops if that step is below ``xtol`` or a
tenth of the parameter's uncertainty; otherwise it takes the step (halved twice at most until the loss, evaluated
without the tape, decreases) and measures again, and where the step does not lower the loss it resumes the search
from the Gauss-Newton curvature. Where neither lowers the loss, that is the loss's floor.

Undetermined parameters. A parameter not informative over the full horizon (its gradient stays at zero: friction
without contact, ks of a cloth that falls without stretching), or lying in a flat direction of the loss (ks and
density together: only their ratio shows in the motion), is held or left where the search took it and reported in
:attr:`FitResult.determined` as not determined, with an infinite uncertainty.

Several starts. ``starts=K`` runs K searches from spread starting points; their rollouts run as copies of one
batched rollout (each copy with its own material) whenever they ask for the same horizon, and the best (lowest
full-horizon loss) is returned, with all K in :attr:`FitResult.starts`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import time
from collections.abc import Callable, Generator, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..scene import Scene
from ..stability import DivergenceError
from .grad import Objective
from .optimize import CONVERGED_STEP, MAX_ITERATIONS, TIME_LIMIT, minimize_steps
from .params import scene_with
from .rollout import DEFAULT_MEMORY_BUDGET

__all__ = ["INFORMATIVE", "FitResult", "Information", "fit", "horizon_stages"]

EARLY_STAGE_RTOL = 1e-5  # an earlier stage stops once a step gains less than this fraction of its loss
# Relative sensitivity at which a parameter counts as informative: a 1% change of it then moves the cloth by 1e-5
# of its motion (RMS), some 100 times what float32 rounding of the positions resolves in the probe's differences.
INFORMATIVE = 1e-3
PROBE_STEP = 1e-2  # search-space step of the probe's central differences (1% of a log-scaled parameter)
FLAT_WEIGHT = 0.25  # a parameter whose share of a flat direction (squared component) is at least this lies in it
MAX_STEP = 1.0  # the longest Gauss-Newton step (search space), as the quasi-Newton search's
CONVERGED_GAUSS_NEWTON = "converged: Gauss-Newton step below tolerance"
PROBE_COPIES = 16  # the most probe rollouts run as copies of one
REUSE = 0.02  # a stage's curriculum decisions reuse information measured this close (search space) to its start

# What a fit asks its driver for: ("grad", horizon, values) -> (loss, grads); ("loss", horizon, values) ->
# (loss, {}) without the tape; ("traj", horizon, [values, ...]) -> [positions or None, ...]. Divergence: inf.
Request = tuple


@dataclass
class FitResult:
    """What a fit found and how it got there.

    Attributes:
        params: fitted value of each parameter, in the scene's units.
        initial: the starting values.
        loss: the loss at ``params`` over the full horizon (scene units squared).
        frames: the full horizon.
        loss_history: the loss after every accepted step, the first entry at the start; entries of one
            curriculum stage share a horizon (``horizon_history``), and a stage's first entry re-evaluates the
            previous stage's end at the longer horizon.
        param_history: the parameters of each ``loss_history`` entry.
        horizon_history: the horizon (frames) of each ``loss_history`` entry.
        stages: the curriculum's horizons, as fitted.
        stage_params: the parameters each stage fitted (the others were held: not informative over its horizon).
        gradient: d loss / d parameter at ``params`` (full horizon).
        determined: whether the target determines each parameter: informative over the full horizon (relative
            sensitivity at least :data:`INFORMATIVE` at ``params``) and not in a flat direction of the loss (a
            direction of the search space along which the motion's relative sensitivity is below that). An
            undetermined parameter's value is its start (if held) or an arbitrary point of the flat direction.
        uncertainty: one standard deviation of each parameter, in its units; ``inf`` where not determined. From
            the Gauss-Newton Hessian at ``params`` over the full horizon: the covariance is ``s^2 (J^T J)^-1`` over
            the determined parameters, assuming the target's coordinates carry independent Gaussian errors of one
            variance ``s^2``, estimated from the residual as ``loss / (3 - p / (F N))`` (F counted frames, N
            points, p determined parameters), and the loss quadratic within that range; a log-scaled parameter's
            deviation is carried to its units to first order. Against a noise-free target the residual is the
            fit's own rounding and model error, and so is the uncertainty.
        remaining: the Gauss-Newton step left at ``params`` (in each parameter's units, ``inf`` where not
            determined): how far, by the motion's Jacobian over the full horizon, the loss's least-squares minimum
            still lies. ``uncertainty`` measures the target's noise around that minimum; ``remaining`` how far the
            search stopped from it. Where it is the larger (a time or iteration limit, or a float32 loss too rough
            at that scale for the search to go on), the fitted values are off by about it.
        sensitivity: each parameter's relative sensitivity at ``params`` over the full horizon.
        onset: the first target frame at which each parameter is informative at ``params`` (``None``: not within
            the full horizon).
        hessian: the Gauss-Newton Hessian of the loss at ``params`` over the full horizon, in the search space
            (log of ks, damping and density; frictions as they are), rows and columns in the order of ``params``.
        starts: with ``starts=K``, the K fits (a copy of this one among them, with ``starts`` empty), in the order
            of their starting points; empty otherwise.
        evaluations: rollouts with gradient run.
        probe_rollouts: rollouts without the tape run to measure the information.
        wall_time: seconds (with several starts, of all of them, which run interleaved).
        stop_reason: why the last stage stopped.
        scene: the scene with the fitted values.
        settings: device, precision, truncation and checkpointing the fit ran with.
    """

    params: dict[str, float]
    initial: dict[str, float]
    loss: float
    frames: int
    loss_history: list[float] = field(default_factory=list)
    param_history: list[dict[str, float]] = field(default_factory=list)
    horizon_history: list[int] = field(default_factory=list)
    stages: list[int] = field(default_factory=list)
    stage_params: list[list[str]] = field(default_factory=list)
    gradient: dict[str, float] = field(default_factory=dict)
    determined: dict[str, bool] = field(default_factory=dict)
    uncertainty: dict[str, float] = field(default_factory=dict)
    remaining: dict[str, float] = field(default_factory=dict)
    sensitivity: dict[str, float] = field(default_factory=dict)
    onset: dict[str, int | None] = field(default_factory=dict)
    hessian: list[list[float]] = field(default_factory=list)
    starts: list[FitResult] = field(default_factory=list)
    evaluations: int = 0
    probe_rollouts: int = 0
    wall_time: float = 0.0
    stop_reason: str = ""
    scene: Scene | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def undetermined(self) -> list[str]:
        """The parameters the target does not determine (see ``determined``)."""
        return [n for n, ok in self.determined.items() if not ok]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready report (without the scene; write ``scene.to_dict()`` for that). Infinite or undefined
        numbers are written as ``null``."""
        out = {
            "params": self.params,
            "initial": self.initial,
            "loss": _finite(self.loss),
            "frames": self.frames,
            "stages": self.stages,
            "stage_params": self.stage_params,
            "gradient": self.gradient,
            "determined": self.determined,
            "undetermined": self.undetermined,
            "uncertainty": {n: _finite(v) for n, v in self.uncertainty.items()},
            "remaining": {n: _finite(v) for n, v in self.remaining.items()},
            "sensitivity": self.sensitivity,
            "onset": self.onset,
            "evaluations": self.evaluations,
            "probe_rollouts": self.probe_rollouts,
            "wall_time_s": self.wall_time,
            "stop_reason": self.stop_reason,
            "settings": self.settings,
            "history": [{"frames": h, "loss": loss, "params": p}
                        for h, loss, p in zip(self.horizon_history, self.loss_history, self.param_history)],
        }
        if self.starts:
            out["starts"] = [{"initial": r.initial, "params": r.params, "loss": _finite(r.loss),
                              "stop_reason": r.stop_reason, "evaluations": r.evaluations,
                              "determined": r.determined, "uncertainty": {n: _finite(v) for n, v in
                                                                          r.uncertainty.items()}}
                             for r in self.starts]
        return out


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def horizon_stages(target_frames: Sequence[int], frames: int) -> list[int]:
    """Curriculum horizons for a fit over ``frames``: about 1/8, 1/4, 1/2 and all of it, each moved to the first
    target frame at or after it (so every stage compares something). The fit adds to these the frames at which
    parameters become informative (see the module's notes)."""
    frames_in = sorted(f for f in target_frames if 1 <= f <= frames)
    stages = []
    for fraction in (0.125, 0.25, 0.5):
        want = math.ceil(fraction * frames)
        at = next((f for f in frames_in if f >= want), None)
        if at is not None and at < frames and at >= 2 and at not in stages:
            stages.append(at)
    return [*stages, frames]


@dataclass
class Information:
    """What the counted target frames can tell about the parameters at one point: cumulative sums over the frames
    of the motion's Jacobian (search coordinates) and of the motion itself.

    Attributes:
        frames: the counted target frames, ascending.
        gram: ``(len(frames), p, p)``: ``sum J^T J`` over the points, coordinates and counted frames up to each.
        motion: ``(len(frames),)``: ``sum |x_f - x_0|^2`` over the points and counted frames up to each.
        points: masses of the cloth.
        jtr: ``(len(frames), p)``: ``sum J^T r``, ``r`` the residual (simulated minus target positions), up to each.
        rss: ``(len(frames),)``: ``sum |r|^2`` up to each.
    """

    frames: list[int]
    gram: np.ndarray
    motion: np.ndarray
    points: int
    jtr: np.ndarray
    rss: np.ndarray
    u: np.ndarray | None = None  # the search-space point it was measured at

    def _index(self, horizon: int) -> int:
        return int(np.searchsorted(np.asarray(self.frames), horizon, side="right")) - 1

    def counted(self, horizon: int) -> int:
        return self._index(horizon) + 1

    def gram_at(self, horizon: int) -> np.ndarray:
        return self.gram[self._index(horizon)]

    def sensitivity(self, horizon: int, direction: np.ndarray | None = None) -> np.ndarray | float:
        """Relative sensitivity of each coordinate over ``horizon`` (or along the unit vector ``direction``): the
        RMS of the Jacobian over the counted frames up to ``horizon``, over the RMS motion of all of them (a fixed
        yardstick: the first frames, where the cloth has hardly moved, would otherwise magnify rounding)."""
        j = self._index(horizon)
        if j < 0:
            return np.zeros(self.gram.shape[1]) if direction is None else 0.0
        g, m = self.gram[j] / (j + 1), self.motion[-1] / len(self.frames)
        power = np.diag(g) if direction is None else float(direction @ g @ direction)
        if m <= 0.0:  # the cloth does not move at all: whatever moves it is all there is to see
            return np.where(np.asarray(power) > 0.0, np.inf, 0.0)
        return np.sqrt(np.maximum(power, 0.0) / m)

    def onset(self, i: int) -> int | None:
        """The first counted frame over which coordinate ``i`` is informative (``None``: not within the probe)."""
        for f in self.frames:
            if self.sensitivity(f)[i] >= INFORMATIVE:
                return f
        return None

    def hessian(self, horizon: int) -> np.ndarray:
        """Gauss-Newton Hessian of the loss (mean over counted frames and points of squared distances)."""
        return 2.0 * self.gram_at(horizon) / (self.counted(horizon) * self.points)

    def gauss_newton_step(self, horizon: int, which: np.ndarray) -> np.ndarray:
        """The Gauss-Newton step of the coordinates ``which`` (the others held): ``-(J^T J)^-1 J^T r``."""
        j = self._index(horizon)
        gram = self.gram[j][np.ix_(which, which)]
        try:
            step = -np.linalg.solve(gram, self.jtr[j][which])
        except np.linalg.LinAlgError:
            return np.zeros(len(which))
        return step if np.isfinite(step).all() else np.zeros(len(which))

    def determined(self, horizon: int) -> np.ndarray:
        """Per coordinate: informative over ``horizon`` and in no flat direction of the Gauss-Newton Hessian."""
        s = self.sensitivity(horizon)
        ok = s >= INFORMATIVE
        j = self._index(horizon)
        if j < 0:
            return ok
        lam, vec = np.linalg.eigh(self.gram[j])
        for k in range(len(lam)):
            if self.sensitivity(horizon, vec[:, k]) < INFORMATIVE:
                ok &= vec[:, k] ** 2 < FLAT_WEIGHT
        return ok


def fit(
    scene: Scene,
    target,
    params: Iterable[str] | str = ("ks", "damping"),
    frames: int | None = None,
    device: str = "cpu",
    precision: str = "float32",
    initial: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    curriculum: Sequence[int] | str | None = "auto",
    max_iterations: int = 50,
    stage_iterations: int = 12,
    xtol: float = 1e-4,
    hessian_step: float | None = 1e-2,
    time_limit: float | None = None,
    checkpoint: int | str | None = "auto",
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
    truncate: int | str | None = "auto",
    progress: Callable[[dict[str, Any]], None] | bool | None = None,
    *,
    starts: int | Sequence[Mapping[str, float]] = 1,
    adjoint: str = "auto",
) -> FitResult:
    """Fits ``params`` of ``scene`` so that its rollout matches ``target``.

    Args:
        scene: the scene; the values of ``params`` in it are the starting point unless ``initial`` is given.
        target: a numpy array ``(F+1, N, 3)``, a mapping frame -> ``(N, 3)`` or a USD stage path.
        params: names among ks, damping, density, friction, sphere_friction, plane_friction.
        frames: horizon in frames (default: the target's last frame).
        initial: starting values (parameter name -> value), overriding the scene's.
        bounds: name -> ``(low, high)`` in the scene's units, overriding the defaults.
        curriculum: horizons of the stages (the last must be ``frames``), ``"auto"`` (:func:`horizon_stages` and
            the frames at which parameters become informative, see the module's notes) or ``None`` (the full
            horizon only). Whatever the horizons, each stage fits only the parameters informative over it.
        max_iterations: iterations of the last stage (all its resumptions together).
        stage_iterations: iterations of each earlier stage (these stop at a looser step tolerance, 1e-3).
        xtol: the last stage stops when a step changes no (log-)parameter by more than this and the Gauss-Newton
            step from there is below this or below a tenth of the parameter's uncertainty.
        hessian_step: the last stage, where earlier stages led to it, starts from the Hessian by differences of
            tape gradients with this step (in the search space: 1e-2 is 1% of a log-scaled parameter), if that
            Hessian is positive definite; ``None`` starts from steepest descent. (From a far starting point a
            Newton step can land in another basin, so a fit of one stage never takes one.) Where it resumes (see
            the module's notes on stopping), it starts from the Gauss-Newton Hessian.
        time_limit: seconds; no new iteration starts after it.
        checkpoint, memory_budget: see :class:`~warpcloth.diff.rollout.Rollout`.
        truncate: substeps each loss term is differentiated back through (see
            :class:`~warpcloth.diff.rollout.Rollout`); ``"auto"``: one frame for a scene with a plane, whose
            bouncing contact makes the exact gradient grow about 25-fold per frame after the cloth lands (measured
            on plane.json), and the exact gradient otherwise.
        progress: called with a dict after every accepted step; ``True`` prints a line per step to stderr.
        starts: the number of starting points, or the starting points themselves (name -> value; names left out
            start where ``initial`` and the scene put them). With ``K > 1`` the first start is ``initial`` and
            the others spread around it (a factor of up to 4 either way for the log-scaled parameters, the whole
            range for frictions, by a Halton sequence, kept inside the bounds); their rollouts run batched, as
            copies of one rollout. The result is the best start's, with all of them in ``starts``.
        adjoint: how the gradients are computed: ``"auto"`` (default), ``"hand"`` or ``"tape"``
            (:class:`~warpcloth.diff.rollout.Rollout`).

    Returns:
        A :class:`FitResult`.

    Raises:
        ValueError: bad parameters, bounds, curriculum or starts, or a target that does not match the scene.
        TypeError: ``starts`` neither a number nor a list of starting points.
        DivergenceError: the rollout diverges already at the starting values (of every start).
    """
    start_time = time.perf_counter()
    deadline = None if time_limit is None else start_time + time_limit
    if truncate == "auto":
        truncate = scene.simulation.simulation_steps if scene.plane is not None else None
    objective = Objective(scene, target, params, frames=frames, device=device, precision=precision,
                          checkpoint=checkpoint, memory_budget=memory_budget, truncate=truncate, adjoint=adjoint)
    frames = objective.frames
    names = objective.names
    start = objective.values()
    for name, value in (initial or {}).items():
        if name not in start:
            raise ValueError(f"initial value for {name!r}, which is not among the fitted parameters {names}")
        start[name] = float(value)
    start_scene = objective.scene_at(start)

    lows, highs = [], []
    for p in objective.params:
        lo, hi = (bounds or {}).get(p.name, p.bounds(start_scene))
        if not lo < hi:
            raise ValueError(f"bounds of {p.name} must satisfy low < high, got ({lo}, {hi})")
        if not lo <= start[p.name] <= hi:
            raise ValueError(f"the starting {p.name} = {start[p.name]:g} is outside its bounds ({lo:g}, {hi:g})")
        if p.log and lo <= 0:
            raise ValueError(f"{p.name} is fitted in log space: its lower bound must be > 0, got {lo}")
        lows.append(math.log(lo) if p.log else lo)
        highs.append(math.log(hi) if p.log else hi)
    space = _Space(names, np.array([p.log for p in objective.params]), np.array(lows), np.array(highs))

    if curriculum == "auto":
        schedule = horizon_stages(list(objective.target.positions), frames)
    elif curriculum is None:
        schedule = [frames]
    else:
        schedule = [int(f) for f in curriculum]
        if not schedule or schedule[-1] != frames or any(b <= a for a, b in itertools.pairwise(schedule)):
            raise ValueError(f"curriculum must be increasing horizons ending at frames = {frames}, got {schedule}")

    points = _starting_points(start, starts, space)
    report = _printer() if progress is True else progress or None
    settings = {"device": device, "precision": precision, "truncate": truncate, "checkpoint": checkpoint,
                "adjoint": adjoint}
    runs = []
    for k, point in enumerate(points):
        result = FitResult(params={}, initial=dict(point), loss=math.nan, frames=frames, settings=dict(settings))
        tell = None if report is None else _labelled(report, k, len(points))
        runs.append((result, _fit_one(result, point, space, schedule, curriculum == "auto",
                                      objective.target.positions, frames, max_iterations, stage_iterations, xtol,
                                      hessian_step, deadline, tell, start_time)))
    _drive(objective, runs)

    results = [r for r, _ in runs]
    ok = [r for r in results if math.isfinite(r.loss)]
    if not ok:
        why = results[0].stop_reason.removeprefix("failed: ")
        raise DivergenceError(f"{scene.source}: the fit cannot start from {results[0].initial}: {why}", 0)
    for r in ok:
        r.scene = scene_with(scene, r.params)
    best = min(ok, key=lambda r: r.loss)
    for r in results:  # the starts ran interleaved: each took the whole time
        r.wall_time = time.perf_counter() - start_time
    if len(results) > 1:
        # The best appears among the starts as a copy without the list, so that the result holds no cycle.
        best.starts = [dataclasses.replace(r) if r is best else r for r in results]
        best.evaluations = sum(r.evaluations for r in results)
        best.probe_rollouts = sum(r.probe_rollouts for r in results)
    return best


class _Space:
    """The search space: log of the log-scaled parameters, the others as they are, within bounds."""

    def __init__(self, names: list[str], is_log: np.ndarray, lows: np.ndarray, highs: np.ndarray):
        self.names, self.is_log, self.lows, self.highs = names, is_log, lows, highs

    def values(self, u: np.ndarray) -> dict[str, float]:
        x = np.where(self.is_log, np.exp(u), u)
        return {n: float(v) for n, v in zip(self.names, x)}

    def u(self, values: Mapping[str, float]) -> np.ndarray:
        x = np.array([values[n] for n in self.names], dtype=float)
        return np.where(self.is_log, np.log(x), x)

    def scale(self, values: Mapping[str, float]) -> np.ndarray:
        """d value / d u at ``values``."""
        return np.where(self.is_log, np.array([values[n] for n in self.names], dtype=float), 1.0)


def _starting_points(start: dict[str, float], starts, space: _Space) -> list[dict[str, float]]:
    if isinstance(starts, (bool, str)) or not isinstance(starts, (int, np.integer, Sequence)):
        raise TypeError(f"starts must be a number of starts or a list of starting points, got {starts!r}")
    if isinstance(starts, (int, np.integer)):
        if starts < 1:
            raise ValueError(f"starts must be >= 1, got {starts}")
        u0 = space.u(start)
        span = space.highs - space.lows
        margin = np.minimum(0.05 * span, np.where(space.is_log, math.log(2.0), 0.0))
        lo, hi = space.lows + margin, space.highs - margin
        reach = np.where(space.is_log, math.log(4.0), span)
        points = [dict(start)]
        for k in range(1, int(starts)):
            h = np.array([_halton(k, b) for b in _PRIMES[:len(u0)]])
            # Log-scaled parameters within a factor of 4 of the first start; frictions over their whole range.
            u = np.where(space.is_log, u0 + reach * (2.0 * h - 1.0), space.lows + span * h)
            points.append(space.values(np.clip(u, lo, hi)))
        return points
    points = []
    for given in starts:
        point = dict(start)
        for name, value in dict(given).items():
            if name not in point:
                raise ValueError(f"starting value for {name!r}, which is not among the fitted parameters "
                                 f"{space.names}")
            point[name] = float(value)
        x = np.array([point[n] for n in space.names])
        if (space.is_log & (x <= 0)).any() or (space.u(point) < space.lows).any() or \
                (space.u(point) > space.highs).any():
            raise ValueError(f"the starting point {point} is outside the bounds")
        points.append(point)
    if not points:
        raise ValueError("starts is empty")
    return points


_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19)


def _halton(k: int, base: int) -> float:
    out, f = 0.0, 1.0
    while k > 0:
        f /= base
        out += f * (k % base)
        k //= base
    return out


def _drive(objective: Objective, runs: list[tuple[FitResult, Generator]]) -> None:
    """Runs the fits in lock step: each round, the requests of all the fits that ask for the same kind of rollout
    over the same horizon run as copies of one rollout."""
    pending: dict[int, Request] = {}
    gens = {k: gen for k, (_, gen) in enumerate(runs)}
    for k, gen in list(gens.items()):
        try:
            pending[k] = next(gen)
        except StopIteration:
            del gens[k]
    while pending:
        groups: dict[tuple[str, int], list[int]] = {}
        for k, request in pending.items():
            groups.setdefault((request[0], request[1]), []).append(k)
        answers: dict[int, Any] = {}
        for (kind, horizon), ks in groups.items():
            if kind in ("grad", "loss"):
                outs = objective.evaluate_many([pending[k][2] for k in ks], frames=horizon, grad=kind == "grad")
                answers.update(zip(ks, outs))
            else:
                flat = [v for k in ks for v in pending[k][2]]
                traj = []
                for i in range(0, len(flat), PROBE_COPIES):
                    traj += objective.trajectories(flat[i:i + PROBE_COPIES], frames=horizon)
                at = 0
                for k in ks:
                    n = len(pending[k][2])
                    answers[k] = traj[at:at + n]
                    at += n
        for k, answer in answers.items():
            try:
                pending[k] = gens[k].send(answer)
            except StopIteration:
                del pending[k], gens[k]


def _probe(space: _Space, values: dict[str, float], target: Mapping[int, np.ndarray], horizon: int,
           result: FitResult) -> Generator[Request, Any, Information | None]:
    """The information at ``values`` over the counted frames up to ``horizon``, by central differences of
    :data:`PROBE_STEP` in the search space (``None``: the rollout diverges)."""
    step = PROBE_STEP
    u = space.u(values)
    trials, steps = [dict(values)], []
    for i in range(len(u)):
        up, down = u.copy(), u.copy()
        up[i] = min(u[i] + step, space.highs[i])
        down[i] = max(u[i] - step, space.lows[i])
        trials += [space.values(up), space.values(down)]
        steps.append((up[i], down[i]))
    for trial in trials[1:]:  # exactly the values given where the difference leaves a coordinate alone
        for n in space.names:
            if math.isclose(trial[n], values[n], rel_tol=1e-15):
                trial[n] = values[n]
    traj = yield ("traj", horizon, trials)
    result.probe_rollouts += len(trials)
    center = traj[0]
    if center is None:
        return None
    frames = sorted(f for f in target if 1 <= f <= horizon)
    p = len(u)
    jac = np.zeros((p, len(frames), center.shape[1], 3))
    for i in range(p):
        (u_up, u_down), x_up, x_down = steps[i], traj[1 + 2 * i], traj[2 + 2 * i]
        # A side that diverged, or that a bound left at the centre: a one-sided difference instead.
        if x_up is None or u_up == u[i]:
            x_up, u_up = center, u[i]
        if x_down is None or u_down == u[i]:
            x_down, u_down = center, u[i]
        if u_up > u_down:
            jac[i] = (x_up[frames] - x_down[frames]) / (u_up - u_down)
    flat = jac.reshape(p, len(frames), -1)
    per_frame = np.einsum("ifk,jfk->fij", flat, flat)
    moved = ((center[frames] - center[0]) ** 2).sum(axis=(1, 2))
    residual = (center[frames] - np.stack([target[f] for f in frames])).reshape(len(frames), -1)
    return Information(frames=frames, gram=np.cumsum(per_frame, axis=0), motion=np.cumsum(moved),
                       points=center.shape[1], jtr=np.cumsum(np.einsum("ifk,fk->fi", flat, residual), axis=0),
                       rss=np.cumsum((residual ** 2).sum(axis=1)), u=u)


def _fit_one(result: FitResult, start: dict[str, float], space: _Space, schedule: list[int], adaptive: bool,
             target: Mapping[int, np.ndarray], frames: int, max_iterations: int, stage_iterations: int, xtol: float,
             hessian_step: float | None, deadline: float | None, report,
             start_time: float) -> Generator[Request, Any, None]:
    """One fit, as a generator of rollout requests (see :func:`_drive`); fills ``result``."""
    names = space.names
    u = space.u(start)
    current = dict(start)  # the values at u, exactly as given where no step has moved them yet
    stage_start, stage_start_values = u.copy(), dict(current)
    reason = ""
    evaluated: dict[tuple[int, bytes], tuple[float, dict[str, float]]] = {}  # the latest evaluations, by point
    done = 0  # the horizon fitted so far
    info = None
    late: dict[int, list[int]] = {}  # the horizons of each parameter that the first stage cannot see
    fitted: set[int] = set()  # the parameters fitted by some stage so far
    nonfinite = 0  # evaluations whose loss was finite and gradient not
    while True:
        if info is None or np.max(np.abs(info.u - space.u(current)), initial=0.0) > REUSE:
            info = yield from _probe(space, current, target, frames, result)
            if info is None:
                break  # diverges at its start: reported with an infinite loss
        if adaptive:
            # A parameter that the first horizon cannot see gets a curriculum of its own from the frame at which
            # it becomes informative (measured again at each stage's start until a stage fits it).
            blind = info.sensitivity(schedule[0]) < INFORMATIVE if done == 0 else np.zeros(len(names), bool)
            for i in range(len(names)):
                if (blind[i] or i in late) and i not in fitted:
                    at = info.onset(i)
                    late[i] = [] if at is None else _late_stages(at, target, frames)
        horizons = [h for h in schedule if h > done] + [h for hs in late.values() for h in hs if h > done]
        horizon = min(horizons)
        final = horizon == frames
        free = np.flatnonzero(info.sensitivity(horizon) >= INFORMATIVE)
        new = [int(i) for i in free if i not in fitted and late.get(int(i), [None])[0] == horizon]
        if new and fitted and not final:
            # At the frame where a parameter becomes informative it is fitted alone first, the others held where
            # the frames before fitted them: the loss over these frames is dominated by the parameters seen
            # longer, and a joint step there can stall on their rough, steep directions.
            free = np.array(new)
        if not final and len(free) == 0:
            done = horizon  # nothing to see yet
            continue
        result.stages.append(horizon)
        result.stage_params.append([names[i] for i in free])
        fitted.update(int(i) for i in free)
        stage = len(result.stages)
        box = [None]  # the stage's loss scale: its loss at its start

        def fg(u_trial: np.ndarray, horizon=horizon, box=box) -> Generator[Request, Any, tuple[float, np.ndarray]]:
            nonlocal nonfinite
            values = space.values(u_trial)
            loss, grads = yield ("grad", horizon, values)
            if not math.isfinite(loss) or not all(math.isfinite(grads[n]) for n in names):
                # A gradient that overflowed where the loss did not (float32 over a long horizon) would send the
                # search to NaN parameters; it is taken as a diverged point, which the search backs off from.
                if math.isfinite(loss):
                    nonfinite += 1
                return math.inf, np.zeros(len(names))
            result.evaluations += 1
            if len(evaluated) > 32:
                evaluated.pop(next(iter(evaluated)))
            evaluated[(horizon, u_trial.tobytes())] = (loss, grads)
            if box[0] is None:
                box[0] = loss if loss > 0 else 1.0
            g = np.array([grads[n] for n in names]) * space.scale(values)  # chain rule into the search space
            return loss / box[0], g / box[0]

        def record(u_new: np.ndarray, f: float, horizon=horizon, values=None, stage=stage, box=box) -> None:
            nonlocal current
            values = current = space.values(u_new) if values is None else dict(values)
            result.loss_history.append(f * box[0])
            result.param_history.append(values)
            result.horizon_history.append(horizon)
            if report is not None:
                report({"stage": stage, "stages": stage + sum(1 for h in schedule if h > horizon),
                        "frames": horizon, "iteration": len(result.loss_history) - 1, "loss": f * box[0],
                        "params": values, "elapsed_s": time.perf_counter() - start_time})

        seen = nonfinite
        f0, g0 = yield from fg(u)
        if not math.isfinite(f0):
            what = "its gradient is not finite" if nonfinite > seen else "the rollout diverges"
            reason = f"failed: {what} over {horizon} frames at {current}"
            break
        if result.stages[:-1] and not np.array_equal(stage_start, u):
            # Keep the curriculum from doing harm: where the last stage fitted noise (its horizon too short to
            # see some parameter), its own starting point may be better at this longer horizon; start from that.
            f1, g1 = yield from fg(stage_start)
            if f1 < f0:
                u, f0, g0, current = stage_start, f1, g1, dict(stage_start_values)
        record(u, f0, values=current)  # exactly the starting values, not exp(log(value))
        stage_start, stage_start_values = u.copy(), dict(current)
        scale = box[0]

        if len(free) == 0:
            reason = "nothing to fit: no parameter is informative over the full horizon"
            break
        inverse, newton = None, hessian_step if final and len(result.stages) > 1 else None
        budget = max_iterations if final else stage_iterations
        f, g = f0, g0
        searched = True  # whether the quasi-Newton search is to run (again) from u
        while True:
            if searched:
                if g is None:  # a Gauss-Newton step led here: the search needs the tape's gradient
                    f, g = yield from fg(u)
                found = yield from _search(fg, u, f, g, space, free, budget, xtol if final else 1e-3,
                                           0.0 if final else EARLY_STAGE_RTOL, deadline, record, inverse, newton)
                newton = None
                u, f, g, reason = found.u, found.f, found.g, found.reason
                budget -= found.iterations
            if not final or reason == TIME_LIMIT:
                break
            if budget <= 0:
                reason = MAX_ITERATIONS
                break
            # The information's verdict: stop only where the Gauss-Newton step, from the motion's Jacobian over
            # the full horizon at the scale of the probe's differences, is negligible.
            info = yield from _probe(space, current, target, frames, result)
            if info is None:
                break
            step = info.gauss_newton_step(frames, free)
            sigma = _deviations(info, frames, f * scale, free)
            if (np.abs(step) <= np.maximum(xtol, 0.1 * sigma)).all():
                if not searched or reason != CONVERGED_STEP:
                    reason = CONVERGED_GAUSS_NEWTON
                break
            if deadline is not None and time.perf_counter() > deadline:
                reason = TIME_LIMIT
                break
            # The search stopped short (the loss is rough at its scale, or its curvature misled it): take the
            # Gauss-Newton step, backtracking on the loss alone (no tape), and search on from where it leads.
            moved = False
            step *= min(1.0, MAX_STEP / np.max(np.abs(step)))
            for alpha in (1.0, 0.5, 0.25):
                trial = u.copy()
                trial[free] = np.clip(u[free] + alpha * step, space.lows[free], space.highs[free])
                loss, _ = yield ("loss", frames, space.values(trial))
                result.probe_rollouts += 1
                if loss < f * scale:
                    u, f, g, moved = trial, loss / scale, None, True
                    record(u, f)
                    break
            budget -= 1
            if moved:  # another Gauss-Newton step, while they lower the loss
                searched = False
                continue
            if searched and found.iterations == 0:
                break  # neither the search nor the Gauss-Newton step lowers the loss: its floor
            searched, inverse = True, _gn_inverse(info, frames, free, scale)
        if reason == TIME_LIMIT or final:
            break
        done = horizon

    result.stop_reason = reason or "failed: the rollout diverges at the starting values"
    if not result.loss_history or reason.startswith("failed"):
        result.params, result.loss = dict(current), math.inf
        _describe(result, None, space, frames)
        return
    result.params = current
    # The reported loss and gradient are those of the fitted values over the full horizon.
    key = (frames, u.tobytes())
    if key in evaluated:
        result.loss, result.gradient = evaluated[key]
    else:
        result.loss, result.gradient = yield ("grad", frames, dict(current))
        result.evaluations += 1
    if info is None or np.max(np.abs(info.u - space.u(current)), initial=0.0) > 1e-12:
        info = yield from _probe(space, current, target, frames, result)  # exactly at the fitted values
    _describe(result, info, space, frames)


def _late_stages(onset: int, target: Mapping[int, np.ndarray], frames: int) -> list[int]:
    """Horizons for a parameter informative only from frame ``onset``: that frame, then a quarter and half of the
    way on to the full horizon, each moved to the first target frame at or after it."""
    frames_in = sorted(f for f in target if onset <= f <= frames)
    out = []
    for fraction in (0.0, 0.25, 0.5):
        want = onset + math.ceil(fraction * (frames - onset))
        at = next((f for f in frames_in if f >= want), None)
        if at is not None and at < frames and at not in out:
            out.append(at)
    return out


def _search(fg, u, f0, g0, space: _Space, free: np.ndarray, iterations: int, xtol: float, rtol: float,
            deadline, record, inverse, hessian_step) -> Generator[Request, Any, Any]:
    """:func:`~warpcloth.diff.optimize.minimize_steps` over the free coordinates (the others held at ``u``),
    starting from the already evaluated ``(f0, g0)`` at ``u``."""
    first = True
    gradients = {u.tobytes(): np.asarray(g0, dtype=float)}  # full gradients of the latest evaluations

    def full(u_sub: np.ndarray) -> np.ndarray:
        out = u.copy()
        out[free] = u_sub
        return out

    steps = minimize_steps(u[free], space.lows[free], space.highs[free], max_iterations=iterations, xtol=xtol,
                           rtol=rtol, deadline=deadline, inverse_hessian=inverse, hessian_step=hessian_step,
                           callback=lambda u_sub, f, g: record(full(u_sub), f))
    try:
        u_sub = next(steps)
        while True:
            u_trial = full(u_sub)
            if first and np.array_equal(u_trial, u):  # the starting point was just evaluated
                f, g = f0, g0
            else:
                f, g = yield from fg(u_trial)
                if len(gradients) > 8:
                    gradients.pop(next(iter(gradients)))
                gradients[u_trial.tobytes()] = g
            first = False
            u_sub = steps.send((f, g[free]))
    except StopIteration as stop:
        found = stop.value
    found.u = full(found.u)
    found.g = gradients.get(found.u.tobytes(), None)
    if found.g is None:  # not among the latest: evaluate the held coordinates' gradient too
        _, found.g = yield from fg(found.u)
    return found


def _gn_inverse(info: Information, horizon: int, free: np.ndarray, scale: float) -> np.ndarray | None:
    """Inverse Gauss-Newton Hessian of the stage's scaled loss (loss / ``scale``) over the free coordinates."""
    hess = info.hessian(horizon)[np.ix_(free, free)] / scale
    try:
        inverse = np.linalg.inv(hess)
    except np.linalg.LinAlgError:
        return None
    if not np.isfinite(inverse).all() or np.linalg.eigvalsh(0.5 * (inverse + inverse.T)).min() <= 0:
        return None
    return inverse


def _deviations(info: Information, horizon: int, loss: float, which: np.ndarray) -> np.ndarray:
    """One standard deviation of the search coordinates ``which``: the Gauss-Newton covariance with the target's
    per-coordinate variance estimated from the residual (see :attr:`FitResult.uncertainty`)."""
    which = np.asarray(which, dtype=int)
    if len(which) == 0:
        return np.zeros(0)
    components = 3 * info.counted(horizon) * info.points
    variance = loss * info.counted(horizon) * info.points / max(components - len(which), 1)
    gram = info.gram_at(horizon)[np.ix_(which, which)]
    try:
        cov = variance * np.linalg.inv(gram)
    except np.linalg.LinAlgError:
        return np.full(len(which), np.inf)
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def _describe(result: FitResult, info: Information | None, space: _Space, frames: int) -> None:
    """Fills in what the information at the fitted values says about each parameter."""
    names = space.names
    if info is None:
        result.determined = {n: False for n in names}
        result.uncertainty = {n: math.inf for n in names}
        result.remaining = {n: math.inf for n in names}
        return
    sens = info.sensitivity(frames)
    determined = info.determined(frames)
    which = np.flatnonzero(determined)
    sigma_u = np.full(len(names), np.inf)
    sigma_u[which] = _deviations(info, frames, result.loss, which)
    scale = space.scale(result.params)
    sigma = sigma_u * scale
    step_u = np.full(len(names), np.inf)
    step_u[which] = info.gauss_newton_step(frames, which)
    result.determined = {n: bool(d) for n, d in zip(names, determined)}
    result.uncertainty = {n: float(s) for n, s in zip(names, sigma)}
    # The step in the search space carried to each parameter's units exactly (a log-scaled value v moves to
    # v exp(step)): a search stopped far off takes a step of tens of percent, beyond first order.
    values = np.array([result.params[n] for n in names], dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        moved = np.where(space.is_log, values * np.expm1(step_u), step_u)
    result.remaining = {n: float(abs(m)) if math.isfinite(m) else math.inf for n, m in zip(names, moved)}
    result.sensitivity = {n: float(s) for n, s in zip(names, sens)}
    result.onset = {n: info.onset(i) for i, n in enumerate(names)}
    result.hessian = info.hessian(frames).tolist()


def _labelled(report: Callable[[dict[str, Any]], None], k: int, count: int) -> Callable[[dict[str, Any]], None]:
    if count == 1:
        return report
    return lambda info: report({**info, "start": k + 1, "starts": count})


def _printer(stream=None) -> Callable[[dict[str, Any]], None]:
    stream = stream or sys.stderr

    def show(info: dict[str, Any]) -> None:
        values = "  ".join(f"{n} {v:.6g}" for n, v in info["params"].items())
        which = f"start {info['start']}/{info['starts']}  " if "start" in info else ""
        stream.write(f"{which}stage {info['stage']}/{info['stages']} ({info['frames']} frames)  "
                     f"iter {info['iteration']:3d}  loss {info['loss']:.4e}  {values}  [{info['elapsed_s']:.1f} s]\n")
        stream.flush()

    return show
