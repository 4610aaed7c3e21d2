"""What can be known about a scene's stability and precision before it runs, and the errors when a run fails."""

from __future__ import annotations

import math

import numpy as np

from .model import BENDING_KS_SCALE
from .scene import Scene

__all__ = ["DivergenceError", "PrecisionError", "stable_timestep", "scene_warnings", "check_precision"]


class DivergenceError(RuntimeError):
    """The state became non-finite; the message names the frame and the likely cause."""

    def __init__(self, message: str, frame: int):
        super().__init__(message)
        self.frame = frame


class PrecisionError(ValueError):
    """float32 cannot represent the motion of this scene at this timestep; use float64 or fewer substeps."""


def stable_timestep(scene: Scene) -> float:
    """Predicted largest stable substep (s) of the explicit Verlet scheme, from ks and the mass per point.

    Verlet on ``m x'' = -k x`` is stable for ``dt < 2 / omega``. The stiffest mode of the grid is bounded
    (Gershgorin) by ``omega^2 <= 2 * sum(k_spring) / m`` over the springs of one interior mass: 4 structural,
    4 shearing and 4 bending at 0.2 * ks, counting only the enabled types. Returns ``inf`` for a cloth with no
    enabled spring or ks = 0.
    """
    c = scene.cloth
    total = 4.0 * c.ks * (c.enable_structural + c.enable_shearing + BENDING_KS_SCALE * c.enable_bending)
    if total <= 0.0:
        return math.inf
    return 2.0 / math.sqrt(2.0 * total / c.mass_per_point)


def grid_spacing(scene: Scene) -> float:
    """Smallest distance between neighbouring grid points (scene units)."""
    c = scene.cloth
    steps = []
    if c.num_width_points > 1:
        steps.append(c.width / (c.num_width_points - 1))
    if c.num_height_points > 1:
        steps.append(c.height / (c.num_height_points - 1))
    return min(steps) if steps else math.inf


def scene_warnings(scene: Scene) -> list[str]:
    """Known hazards of a scene, found before it runs (empty when none)."""
    out = []
    dt = scene.simulation.dt
    limit = stable_timestep(scene)
    if dt > limit:
        out.append(
            f"{scene.source}: the substep dt = {dt:.3g} s exceeds the explicit stability limit {limit:.3g} s for "
            f"ks = {scene.cloth.ks:g} and mass per point {scene.cloth.mass_per_point:.3g} kg; expect divergence. "
            f"Use at least {math.ceil(1.0 / (scene.simulation.frames_per_sec * limit))} substeps per frame."
        )
    spacing = grid_spacing(scene)
    if scene.self_collision_active and 2.0 * scene.cloth.thickness > spacing:
        out.append(
            f"{scene.source}: 2 * thickness = {2 * scene.cloth.thickness:.3g} exceeds the grid spacing "
            f"{spacing:.3g}: neighbouring masses push each other apart through self-collision and fight the springs."
        )
    return out


def check_precision(scene: Scene, precision: str, positions: np.ndarray) -> None:
    """Refuses float32 where the per-step gravity displacement is too small to move a mass at this scale.

    The state carries the step displacement v separately, so v itself is exact enough; but a mass moves only
    when ``x + v`` differs from ``x``. If one step of free fall from rest, ``|g| dt^2``, is below a quarter of the
    spacing of float32 values at the cloth's largest coordinate, the first steps of every fall are lost and a cloth
    near rest settles on a float32 grid coarser than its own motion.

    Raises:
        PrecisionError: with the numbers and what to use instead.
    """
    if precision != "float32":
        return
    g = float(np.linalg.norm(scene.simulation.gravity))
    if g == 0.0:
        return
    dt = scene.simulation.dt
    scale = float(np.max(np.abs(positions))) if positions.size else 0.0
    ulp = float(np.spacing(np.float32(max(scale, 1e-30))))
    increment = g * dt * dt
    if increment < 0.25 * ulp:
        raise PrecisionError(
            f"{scene.source}: float32 cannot represent this motion: one substep of gravity moves a mass "
            f"{increment:.3g} units, below a quarter of float32's resolution {ulp:.3g} at coordinates up to "
            f"{scale:.3g}. Use precision float64 or fewer substeps per frame (now {scene.simulation.simulation_steps})."
        )
