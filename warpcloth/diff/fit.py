"""Fitting scene parameters to a target motion: tape gradients, a bounded quasi-Newton search, a horizon curriculum.

The search runs in a well-scaled space: ``log`` of ks, damping and density (they span decades and only ratios
matter), the value itself for frictions, each within bounds (physical limits, and the explicit stability limit for
ks and density, see :meth:`Parameter.bounds <warpcloth.diff.params.Parameter.bounds>`). The loss of each stage is
divided by its value at the stage's start, so tolerances do not depend on the units of the target.

Curriculum: a long horizon makes the loss landscape rough (a cloth that swings with another period matches the
target only where the phases agree; pinned2 has a second basin at ks ~ 150 over 20 frames), so the fit first
matches the first frames and then lengthens the horizon, each stage starting where the last one ended. The last
stage is always the full horizon, and the result is its minimum. Earlier stages stop once a step gains less than
1e-5 of their loss, and a stage starts from the previous stage's start instead of its end where that is better at
the new horizon: against a noisy target, a horizon too short to see a parameter only fits the noise with it.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..scene import Scene
from ..stability import DivergenceError
from .grad import Objective
from .optimize import TIME_LIMIT, minimize
from .params import scene_with
from .rollout import DEFAULT_MEMORY_BUDGET

__all__ = ["FitResult", "fit", "horizon_stages"]

EARLY_STAGE_RTOL = 1e-5  # an earlier stage stops once a step gains less than this fraction of its loss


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
        stages: the curriculum's horizons.
        gradient: d loss / d parameter at ``params`` (full horizon).
        evaluations: rollouts with gradient run.
        wall_time: seconds.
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
    gradient: dict[str, float] = field(default_factory=dict)
    evaluations: int = 0
    wall_time: float = 0.0
    stop_reason: str = ""
    scene: Scene | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready report (without the scene; write ``scene.to_dict()`` for that)."""
        return {
            "params": self.params,
            "initial": self.initial,
            "loss": self.loss,
            "frames": self.frames,
            "stages": self.stages,
            "gradient": self.gradient,
            "evaluations": self.evaluations,
            "wall_time_s": self.wall_time,
            "stop_reason": self.stop_reason,
            "settings": self.settings,
            "history": [{"frames": h, "loss": loss, "params": p}
                        for h, loss, p in zip(self.horizon_history, self.loss_history, self.param_history)],
        }


def horizon_stages(target_frames: Sequence[int], frames: int) -> list[int]:
    """Curriculum horizons for a fit over ``frames``: about 1/8, 1/4, 1/2 and all of it, each moved to the first
    target frame at or after it (so every stage compares something)."""
    frames_in = sorted(f for f in target_frames if 1 <= f <= frames)
    stages = []
    for fraction in (0.125, 0.25, 0.5):
        want = math.ceil(fraction * frames)
        at = next((f for f in frames_in if f >= want), None)
        if at is not None and at < frames and at >= 2 and at not in stages:
            stages.append(at)
    return [*stages, frames]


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
) -> FitResult:
    """Fits ``params`` of ``scene`` so that its rollout matches ``target``.

    Args:
        scene: the scene; the values of ``params`` in it are the starting point unless ``initial`` is given.
        target: a numpy array ``(F+1, N, 3)``, a mapping frame -> ``(N, 3)`` or a USD stage path.
        params: names among ks, damping, density, friction, sphere_friction, plane_friction.
        frames: horizon in frames (default: the target's last frame).
        initial: starting values (parameter name -> value), overriding the scene's.
        bounds: name -> ``(low, high)`` in the scene's units, overriding the defaults.
        curriculum: horizons of the stages (the last must be ``frames``), ``"auto"`` (see
            :func:`horizon_stages`) or ``None`` (the full horizon only).
        max_iterations: iterations of the last stage.
        stage_iterations: iterations of each earlier stage (these stop at a looser step tolerance, 1e-3).
        xtol: the last stage stops when a step changes no (log-)parameter by more than this.
        hessian_step: the last stage, where earlier stages led to it, starts from the Hessian by differences of
            tape gradients with this step (in the search space: 1e-2 is 1% of a log-scaled parameter), if that
            Hessian is positive definite; ``None`` starts from steepest descent. (From a far starting point a
            Newton step can land in another basin, so a fit of one stage never takes one.)
        time_limit: seconds; no new iteration starts after it.
        checkpoint, memory_budget: see :class:`~warpcloth.diff.rollout.Rollout`.
        truncate: substeps each loss term is differentiated back through (see
            :class:`~warpcloth.diff.rollout.Rollout`); ``"auto"``: one frame for a scene with a plane, whose
            bouncing contact makes the exact gradient grow about 25-fold per frame after the cloth lands (measured
            on plane.json), and the exact gradient otherwise.
        progress: called with a dict after every accepted step; ``True`` prints a line per step to stderr.

    Returns:
        A :class:`FitResult`.

    Raises:
        ValueError: bad parameters, bounds or curriculum, or a target that does not match the scene.
        DivergenceError: the rollout diverges already at the starting values.
    """
    start_time = time.perf_counter()
    deadline = None if time_limit is None else start_time + time_limit
    if truncate == "auto":
        truncate = scene.simulation.simulation_steps if scene.plane is not None else None
    objective = Objective(scene, target, params, frames=frames, device=device, precision=precision,
                          checkpoint=checkpoint, memory_budget=memory_budget, truncate=truncate)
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
    is_log = np.array([p.log for p in objective.params])

    def to_values(u: np.ndarray) -> dict[str, float]:
        x = np.where(is_log, np.exp(u), u)
        return {n: float(v) for n, v in zip(names, x)}

    def to_u(values: Mapping[str, float]) -> np.ndarray:
        x = np.array([values[n] for n in names], dtype=float)
        return np.where(is_log, np.log(x), x)

    if curriculum == "auto":
        stages = horizon_stages(list(objective.target.positions), frames)
    elif curriculum is None:
        stages = [frames]
    else:
        stages = [int(f) for f in curriculum]
        if not stages or stages[-1] != frames or any(b <= a for a, b in zip(stages, stages[1:])):
            raise ValueError(f"curriculum must be increasing horizons ending at frames = {frames}, got {stages}")

    report = _printer() if progress is True else progress or None
    result = FitResult(params={}, initial=dict(start), loss=math.nan, frames=frames, stages=stages,
                       settings={"device": device, "precision": precision, "truncate": truncate,
                                 "checkpoint": checkpoint})
    u = to_u(start)
    current = dict(start)  # the values at u, exactly as given where no step has moved them yet
    stage_start, stage_start_values = u.copy(), dict(current)
    reason = ""
    evaluated: dict[tuple[int, bytes], tuple[float, dict[str, float]]] = {}  # the latest evaluations, by point
    for k, horizon in enumerate(stages):
        final = k == len(stages) - 1
        scale = None

        def fg(u_trial: np.ndarray, horizon=horizon) -> tuple[float, np.ndarray]:
            nonlocal scale
            values = to_values(u_trial)
            try:
                loss, grads = objective(values, frames=horizon)
            except DivergenceError:
                return math.inf, np.zeros(len(names))
            result.evaluations += 1
            if len(evaluated) > 32:
                evaluated.pop(next(iter(evaluated)))
            evaluated[(horizon, u_trial.tobytes())] = (loss, grads)
            if scale is None:
                scale = loss if loss > 0 else 1.0
            x = np.array([values[n] for n in names])
            g = np.array([grads[n] for n in names]) * np.where(is_log, x, 1.0)  # chain rule into log space
            return loss / scale, g / scale

        def record(u_new: np.ndarray, f: float, g: np.ndarray, horizon=horizon, values=None) -> None:
            nonlocal current
            values = current = to_values(u_new) if values is None else dict(values)
            result.loss_history.append(f * scale)
            result.param_history.append(values)
            result.horizon_history.append(horizon)
            if report is not None:
                report({"stage": k + 1, "stages": len(stages), "frames": horizon,
                        "iteration": len(result.loss_history) - 1, "loss": f * scale, "params": values,
                        "elapsed_s": time.perf_counter() - start_time})

        f0, g0 = fg(u)
        if not math.isfinite(f0):
            raise DivergenceError(f"{scene.source}: the rollout diverges at the starting values {to_values(u)}", 0)
        if k > 0 and not np.array_equal(stage_start, u):
            # Keep the curriculum from doing harm: where the last stage fitted noise (its horizon too short to
            # see some parameter), its own starting point may be better at this longer horizon; start from that.
            f1, g1 = fg(stage_start)
            if f1 < f0:
                u, f0, g0, current = stage_start, f1, g1, dict(stage_start_values)
        record(u, f0, g0, values=current)  # exactly the starting values, not exp(log(value))
        first = {"value": (f0, g0)}
        stage_start, stage_start_values = u.copy(), dict(current)

        def fg_cached(u_trial: np.ndarray, u_start=u.copy()) -> tuple[float, np.ndarray]:
            if first and np.array_equal(u_trial, u_start):  # the stage's starting point was just evaluated
                return first.pop("value")
            return fg(u_trial)

        found = minimize(fg_cached, u, np.array(lows), np.array(highs),
                         max_iterations=max_iterations if final else stage_iterations,
                         xtol=xtol if final else 1e-3, rtol=0.0 if final else EARLY_STAGE_RTOL,
                         deadline=deadline, callback=record,
                         hessian_step=hessian_step if final and k > 0 else None)
        u, reason = found.u, found.reason
        if reason == TIME_LIMIT:
            break
    result.params = current
    result.stop_reason = reason
    # The reported loss and gradient are those of the fitted values over the full horizon.
    key = (frames, u.tobytes())
    if key in evaluated:
        result.loss, result.gradient = evaluated[key]
    else:
        result.loss, result.gradient = objective(result.params, frames=frames)
        result.evaluations += 1
    result.scene = scene_with(scene, result.params)
    result.wall_time = time.perf_counter() - start_time
    return result


def _printer(stream=None) -> Callable[[dict[str, Any]], None]:
    stream = stream or sys.stderr

    def show(info: dict[str, Any]) -> None:
        values = "  ".join(f"{n} {v:.6g}" for n, v in info["params"].items())
        stream.write(f"stage {info['stage']}/{info['stages']} ({info['frames']} frames)  iter {info['iteration']:3d}"
                     f"  loss {info['loss']:.4e}  {values}  [{info['elapsed_s']:.1f} s]\n")
        stream.flush()

    return show
