"""The gather passes of a step (kernels/grid_step.py): what the scene lets them specialise, and their launches.

Two passes, Verlet then Provot. Where nothing comes between them (no self-collision) the colliders join the Verlet
pass and the two run as one stage (``fused``) in which the Verlet pass keeps its new positions in a buffer of its
own and the Provot pass corrects v in place, only for the masses it moves: most masses then cost the Provot pass
their x alone, and the step can write over its input. The forward CUDA solver uses them by default; the CPU can run
them too (``SolverOptions(grid_passes=True)``; tests compare them with the CPU's scatter step), and the
differentiable solver runs their row-major exact form stage by stage.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels.grid_mass import vec6
from .kernels.grid_step import TILE, grid_launch_struct, grid_provot_kernel, grid_verlet_kernel, launch_size
from .kernels.integrate import enabled_directions
from .kernels.launch import PlainLaunch

__all__ = ["GridPasses", "uniform_rest_lengths"]

# Rest lengths of one direction that differ by less than this fraction of their mean are taken as equal: a flat
# grid's differ only by the rounding of its positions (~1e-16), a vertical CS184 cloth's by ~1e-3 (its z offsets).
UNIFORM_REST_TOLERANCE = 1e-12


def uniform_rest_lengths(rest_length: np.ndarray, has_spring: np.ndarray) -> np.ndarray | None:
    """The six per-direction rest lengths if every spring of each direction has the same one, else ``None``."""
    per_direction = np.zeros(6)
    for d in range(6):
        lengths = rest_length[d, has_spring[d]]
        if lengths.size == 0:
            continue
        mean = float(lengths.mean())
        if np.abs(lengths - mean).max() > UNIFORM_REST_TOLERANCE * mean:
            return None
        per_direction[d] = mean
    return per_direction


class GridPasses:
    """The Verlet pass and the Provot pass over a cloth's grid, or both as one fused stage.

    Args:
        model: the solver's :class:`~warpcloth.solver.DeviceModel` (grid, pins, colliders, device, precision).
        collide: resolve the plane and the sphere in the Verlet pass (where no self-collision comes between), and
            run both passes as one stage (:meth:`run_fused`).
        tile_rows, fast_math: the layout and compilation (:class:`~warpcloth.options.SolverOptions`); the row-major
            exact form (0, False), the default, is the one the tape can differentiate.
    """

    def __init__(self, model, *, collide: bool, tile_rows: int = 0, fast_math: bool = False):
        g, s, dtype, dev = model.grid, model.scene, model.dtype, model.device
        self.model = model
        uniform = uniform_rest_lengths(g.rest_length, g.has_spring)
        c = s.cloth
        directions = enabled_directions(c.enable_structural, c.enable_shearing, c.enable_bending)
        self.fused = collide
        specialise = dict(uniform_rest=uniform is not None, has_pins=model.has_pins, batched=model.copies > 1,
                          tile_rows=tile_rows, fast_math=fast_math)
        dim, tiles_x, tiles_per_copy = launch_size(g.nw, g.nh, model.copies, tile_rows)
        self._grid = grid_launch_struct()()
        self._grid.nw, self._grid.nh, self._grid.tiles_x, self._grid.tiles_per_copy = g.nw, g.nh, tiles_x, tiles_per_copy
        self.rest_uniform = vec6(dtype)(*(uniform if uniform is not None else np.zeros(6)))
        self._verlet = PlainLaunch(
            grid_verlet_kernel(dtype, directions, plane=collide and s.plane is not None,
                               sphere=collide and s.sphere is not None, **specialise),
            dim, dev, block_dim=TILE)
        # A kernel is compiled at its first launch: a layout builds both forms but compiles only the one it runs.
        # The Provot pass keeps the sphere's inside empty (kernels/collide.py sphere_hold_func).
        holds = dict(specialise, sphere=s.sphere is not None)
        self._provot = PlainLaunch(grid_provot_kernel(dtype, **holds), dim, dev, block_dim=TILE)
        self._provot_in_place = PlainLaunch(grid_provot_kernel(dtype, v_in_place=True, **holds), dim, dev,
                                            block_dim=TILE)
        self._dt = dtype(s.simulation.dt)
        if self.fused:
            self._new_x = wp.empty(model.copies * g.num_points, dtype=model.vec3, device=dev)

    def _verlet_arguments(self, mat) -> tuple:
        m = self.model
        return (self._grid, m.rest_length, self.rest_uniform, m.pinned, m.gravity, self._dt, m.colliders, mat.ks,
                mat.damping, mat.mass, mat.plane_friction, mat.sphere_friction)

    def run_verlet(self, mat, last, src, dst) -> None:
        self._verlet(*self._verlet_arguments(mat), src.x, src.v, dst.x, dst.v)

    def run_provot(self, mat, last, src, dst) -> None:
        m = self.model
        self._provot(self._grid, m.rest_length, self.rest_uniform, m.pinned, m.colliders, src.x, src.v, dst.x, dst.v)

    def run_fused(self, mat, last, src, dst) -> None:
        """Both passes: the Verlet pass writes its positions to a buffer of its own and v to ``dst``, which the
        Provot pass then corrects in place. ``dst`` may be ``src``: each thread reads the v it writes, and the Provot
        pass reads only the new positions."""
        m = self.model
        self._verlet(*self._verlet_arguments(mat), src.x, src.v, self._new_x, dst.v)
        self._provot_in_place(self._grid, m.rest_length, self.rest_uniform, m.pinned, m.colliders, self._new_x, dst.v,
                              dst.x, dst.v)
