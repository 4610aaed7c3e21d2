"""What a user or a benchmark may choose about how a step is computed (never what it computes).

Every field has a default that suits the device; the physics (springs, Verlet, colliders, Provot, self-collision)
is the same whatever is chosen, up to rounding. Pass one to :class:`~warpcloth.solver.Solver` or
:class:`~warpcloth.Simulator` as ``options=SolverOptions(...)``.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SolverOptions"]


@dataclass(frozen=True, kw_only=True)
class SolverOptions:
    """How the solver lays out and compiles a step.

    Attributes:
        grid_passes: step the cloth in gather passes over the grid stencil (kernels/grid_step.py), each mass
            reading its neighbours, instead of one kernel per stage with each spring evaluated once and scattered
            to both ends. ``None`` (default): on CUDA, where the passes move less than half the bytes; the CPU
            scatters, which is faster on one thread. The differentiable solver always gathers, stage by stage.
        tile_rows: rows of masses per 256-thread CUDA block in the forward gather passes (0: row-major, one mass
            a thread in index order). Default 8 (docs/gpu.md gives the measurements). Ignored on the CPU and by the
            differentiable solver, which run row-major.
        fast_math: compile the forward CUDA gather passes with approximate float32 square roots and divisions
            (a few ulp per step in float32; float64 and the CPU are never affected). Default True; False gives CUDA
            float32 results that match the CPU's rounding more closely.
        hash_grid_cells: cells along each axis of the CUDA self-collision hash grid, in place of the rule that
            sizes it by the number of masses (``warpcloth.self_collision.hash_grid_cells``); at least 32.
            Default None (the rule).
        neighbour_list_capacity: CPU self-collision: listed neighbours per mass in the list kept over steps; a
            mass with more finds them in the build's cells each step instead (correct either way, slower). Default
            16.
        neighbour_list_lead: CPU self-collision: how many steps ahead, at most, a list build places the masses
            (along their present displacement per step), so that it stays valid longer. 0 lists them where they
            are. Default 8.
    """

    grid_passes: bool | None = None
    tile_rows: int = 8
    fast_math: bool = True
    hash_grid_cells: int | None = None
    neighbour_list_capacity: int = 16
    neighbour_list_lead: float = 8.0

    def __post_init__(self):
        if self.tile_rows < 0 or (self.tile_rows and 256 % self.tile_rows):
            raise ValueError(f"SolverOptions.tile_rows must be 0 or divide 256, got {self.tile_rows}")
        if self.hash_grid_cells is not None and self.hash_grid_cells < 32:
            raise ValueError(f"SolverOptions.hash_grid_cells must be at least 32 (or None), got {self.hash_grid_cells}")
        if self.neighbour_list_capacity < 1:
            raise ValueError(f"SolverOptions.neighbour_list_capacity must be at least 1, got "
                             f"{self.neighbour_list_capacity}")
        if not self.neighbour_list_lead >= 0.0:
            raise ValueError(f"SolverOptions.neighbour_list_lead must be >= 0, got {self.neighbour_list_lead}")
