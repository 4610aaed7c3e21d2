"""What can be known about a scene's stability and precision before it runs, and the errors when a run fails."""

from __future__ import annotations

import functools
import math

import numpy as np

from .model import BENDING_KS_SCALE, SPRING_DIRECTIONS
from .scene import MeshCloth, Scene

__all__ = [
    "DivergenceError", "PrecisionError", "check_precision", "scene_warnings", "stable_timestep",
    "stiffness_factor",
]


class DivergenceError(RuntimeError):
    """The state became non-finite; the message names the frame and the likely cause."""

    def __init__(self, message: str, frame: int):
        super().__init__(message)
        self.frame = frame


class PrecisionError(ValueError):
    """float32 cannot represent the motion of this scene at this timestep; use float64 or fewer substeps."""


def stable_timestep(scene: Scene) -> float:
    """Predicted largest stable substep (s) of the explicit Verlet scheme, from ks and the mass per point.

    Verlet on ``m x'' = -k x`` is stable for ``dt < 2 / omega``. The stiffest mode of the cloth at rest is bounded by
    the stiffest plane wave of the infinite grid with the same spacing and enabled springs: ``omega^2 = c * ks / m``
    with ``c = max_q lambda_max(sum_springs 2 s (1 - cos(q . r)) n n^T)`` over wave vectors q, for the springs of
    one mass (offset r, unit direction n, scale s = 1, or 0.2 for bending). Adding springs only stiffens a
    system, so a finite or pinned grid is never stiffer than the infinite one. For CS184's square grid with all
    springs, ``c = 8`` (the wave of period two cells along one axis: structural 4 ks, shearing 4 ks, bending 0).
    On pinned2, for ks 1e2 to 1e6, runs stay stable up to just beyond this limit and blow up past it, while a
    Gershgorin bound over one mass's springs is well below it (benchmarks/stability.py, docs/stability.md). Tension
    in a stretched cloth adds a little stiffness that the limit at rest leaves out, so callers keep a margin
    (``warpcloth.apps.accuracy.sweep.choose_substeps`` uses 90%). Returns ``inf`` for a cloth with no spring or
    ks = 0.
    """
    c = scene.cloth
    factor = stiffness_factor(scene)
    if factor <= 0.0 or c.ks <= 0.0:
        return math.inf
    # A Scene built by hand, past parse_scene's ranges, may have a mass that underflowed or a ratio that overflows:
    # its limit is then 0 (no substep is stable), not a ZeroDivisionError or a NaN.
    mass = c.mass_per_point
    omega_squared = factor * c.ks / mass if mass > 0.0 else math.inf
    return 0.0 if math.isinf(omega_squared) else 2.0 / math.sqrt(omega_squared)


def stiffness_factor(scene: Scene) -> float:
    """``c`` in ``omega_max^2 = c * ks / m``: the stiffest plane wave of the grid's enabled springs (see above);
    for a mesh cloth, :func:`mesh_stiffness_factor`."""
    c = scene.cloth
    if isinstance(c, MeshCloth):
        return _mesh_factor(c)
    sx = c.width / (c.num_width_points - 1) if c.num_width_points > 1 else 1.0
    sy = c.height / (c.num_height_points - 1) if c.num_height_points > 1 else 1.0
    kinds = (c.enable_structural, c.enable_shearing, c.enable_bending)
    springs = []
    for dx, dy, kind in SPRING_DIRECTIONS:
        # A direction exists only where the grid is wide and tall enough for its far end.
        if kinds[kind] and abs(dx) < c.num_width_points and abs(dy) < c.num_height_points:
            springs.append((dx, dy, BENDING_KS_SCALE if kind == 2 else 1.0))
    if not springs:
        return 0.0
    q = np.linspace(0.0, math.pi, 129)
    qx, qy = np.meshgrid(q, np.concatenate([-q[:0:-1], q]))  # qy over [-pi, pi]: shear springs break the symmetry
    dxx = np.zeros_like(qx)
    dxy = np.zeros_like(qx)
    dyy = np.zeros_like(qx)
    for dx, dy, scale in springs:
        nx, ny = dx * sx, dy * sy
        norm = math.hypot(nx, ny)
        nx, ny = nx / norm, ny / norm
        w = 2.0 * scale * (1.0 - np.cos(qx * dx + qy * dy))
        dxx += w * nx * nx
        dxy += w * nx * ny
        dyy += w * ny * ny
    # Largest eigenvalue of the symmetric 2 x 2 matrix [[dxx, dxy], [dxy, dyy]] at every q.
    lam = 0.5 * (dxx + dyy) + np.sqrt(0.25 * (dxx - dyy) ** 2 + dxy * dxy)
    return float(lam.max())


def mesh_stiffness_factor(mesh, structural: bool = True, shearing: bool = True, bending: bool = True) -> float:
    """``c`` in ``omega_max^2 = c * ks / m`` for a mesh cloth (:class:`~warpcloth.cloth_mesh.ClothMesh`), ``m`` its
    mean vertex mass: Gershgorin's bound on the stiffness matrix, ``omega^2 <= max_i 2 sum_s k_s / m_i`` over each
    vertex's enabled springs. A mesh has no plane waves to take the exact maximum over, and the bound holds for any
    topology; on CS184's grid it gives 17.6 where the exact value is 8 (a substep 1.5 times shorter than needed)."""
    kinds = np.array([structural, shearing, bending])[mesh.spring_kind]
    scale = np.where(mesh.spring_kind == 2, BENDING_KS_SCALE, 1.0) * kinds
    per_vertex = np.bincount(mesh.spring_a, scale, len(mesh.mass)) + np.bincount(mesh.spring_b, scale, len(mesh.mass))
    if not per_vertex.any():
        return 0.0
    free = ~mesh.pinned
    if not free.any():
        return 0.0
    return float((2.0 * per_vertex[free] * (mesh.mass.mean() / mesh.mass[free])).max())


@functools.lru_cache(maxsize=8)
def _mesh_factor(cloth: MeshCloth) -> float:
    from .mesh_model import build_cloth_mesh

    mesh = build_cloth_mesh(Scene(cloth=cloth))
    return mesh_stiffness_factor(mesh, cloth.enable_structural, cloth.enable_shearing, cloth.enable_bending)


@functools.lru_cache(maxsize=8)
def _shortest_edge(cloth: MeshCloth) -> float:
    from .mesh_model import build_cloth_mesh

    mesh = build_cloth_mesh(Scene(cloth=cloth))
    structural = mesh.rest_length[mesh.spring_kind == 0]
    return float(structural.min()) if len(structural) else math.inf


def grid_spacing(scene: Scene) -> float:
    """Smallest distance between neighbouring grid points (scene units); of a mesh cloth, its shortest edge."""
    c = scene.cloth
    if isinstance(c, MeshCloth):
        return _shortest_edge(c)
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
            f"Use at least {_substeps_for(1.0, scene.simulation.frames_per_sec * limit)} substeps per frame."
        )
    spacing = grid_spacing(scene)
    if scene.self_collision_active and 2.0 * scene.cloth.thickness > spacing:
        out.append(
            f"{scene.source}: 2 * thickness = {2 * scene.cloth.thickness:.3g} exceeds the grid spacing "
            f"{spacing:.3g}: neighbouring masses push each other apart through self-collision and fight the springs."
        )
    return out


def _substeps_for(total: float, per_step: float) -> str:
    """``ceil(total / per_step)`` as a message writes it; where that is not a finite count, says so."""
    try:
        return str(math.ceil(total / per_step))
    except (ZeroDivisionError, OverflowError, ValueError):
        return "more than any count of"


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
