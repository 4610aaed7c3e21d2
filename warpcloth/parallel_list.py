"""The self-collision stage over a neighbour list built in parallel and kept over many steps
(kernels/self_collision_list.py): an option for the CUDA forward solver (``warpcloth.self_collision.CUDA_KEEP_LIST``),
off because its CUDA graph fails to instantiate on an H100 and an H200; it runs on the CPU too (tests). Also the
sizing of the CUDA hash grids."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .kernels.diff_self_collision import candidate_pairs_kernel
from .kernels.self_collision import to_float32_kernel
from .kernels.self_collision_list import BOX_BLOCK, displacement_box_kernel, listed_push_kernel, stale_kernel

# Listed neighbours per mass; a mass with more queries the build's hash grid every step instead. At the CS184 ratio
# of thickness to spacing a flat cloth has its four nearest grid neighbours within reach + skin (1.5 * 0.019 against
# a spacing of 0.0204), the crumpled small selfCollision cloth of the tests at most 7.
LIST_PAIRS = 32


# How many cells along each axis a hash grid may have. Its build clears 2 x 4 bytes a cell (256^3: 134 MB, about
# 0.05 ms at 3 TB/s; 512^3: 1.07 GB, about 0.36 ms), while a grid narrower than the cloth wraps it, so that distant
# parts share cells and every query reads their masses too. The best trade grows with the masses: on an H100, flat
# cloth with self-collision, ms per step (docs/gpu/h100-hash-cells.log):
#   1024^2 (the cloth spans 549 cells): 256 cells 0.648, 320 0.561, 363 0.570, 384 0.568, 448 0.603, 512 0.684;
#   2048^2 (1099 cells): 256 6.27, 320 4.36, 384 3.16, 448 2.77, 512 2.41, 586 2.26, 640 2.27.
# Hence a cap of (HASH_CELLS_PER_MASS x masses)^(1/3) cells rounded up to a multiple of 64 (1024^2: 384, 2048^2:
# 640, both timed above: 1% and 0.5% slower than the best cap timed), never below 256 (the earlier fixed cap;
# smaller cloths were not timed against it) nor above MAX_HASH_CELLS (8.6 GB of cell bounds; 640 cells: 2.1 GB).
HASH_CELLS_PER_MASS = 48
MAX_HASH_CELLS = 1024
# A fixed cap in place of that rule (benchmarks/gpu_speed.py --hash-cells), or None.
HASH_CELLS_CAP: int | None = None


def hash_grid_cells(span: float, masses: int) -> int:
    """Cells along each axis of a hash grid over ``masses`` masses of a cloth ``span`` cells wide: enough to span
    it (two more for the cells a query reaches past its edges), within the cap above, and at least 32."""
    cap = HASH_CELLS_CAP
    if cap is None:
        cap = min(MAX_HASH_CELLS, max(256, 64 * math.ceil((HASH_CELLS_PER_MASS * masses) ** (1.0 / 3.0) / 64)))
    return int(max(32, min(cap, math.ceil(span) + 2)))


def spanning_hash_grid(solver, cell_width: float) -> wp.HashGrid:
    """A hash grid of cells ``cell_width`` wide with room for the solver's masses, spanning its cloth.

    The grid wraps around every ``cells`` cells, so it must span the cloth: with too few, distant parts of a large
    cloth share cells (at 1024 x 1024, 48 cells gave ~120 times the candidates and a 9.8 ms step on an H100).
    Its cells along each axis: :func:`hash_grid_cells`.
    """
    cloth = solver.scene.cloth
    masses = solver.copies * solver.num_points
    cells = hash_grid_cells(max(cloth.width, cloth.height) / cell_width, masses)
    grid = wp.HashGrid(cells, cells, cells, device=solver.device)
    grid.reserve(masses)
    return grid


class ParallelListStage:
    """``run(material, last, src, dst)``: the self-collision over a list rebuilt only when it may miss a pair.

    Each call bounds the masses' displacements since the build, rebuilds the list from ``src`` if two masses may
    have come closer by the skin (``wp.capture_if``: a host decision when launching directly, a conditional node
    in a CUDA graph; the first call always builds), then pushes over the lists.

    Args:
        solver: the :class:`~warpcloth.solver.Solver`.
        skin: of the reach, as ``warpcloth.self_collision.SKIN``.

    Attributes:
        found: (K * N,) int32: the neighbours each mass found at the last build (more than ``LIST_PAIRS``: it
            queries the grid each step); ``most_found``: their largest count over all builds.
    """

    def __init__(self, solver, skin: float):
        scene, dtype, dev = solver.scene, solver.dtype, solver.device
        self.n = solver.num_points
        self.dim = solver.copies * self.n
        self.pinned = solver.pinned
        reach = 2.0 * scene.cloth.thickness
        self.thickness = dtype(scene.cloth.thickness)
        self.inv_substeps = dtype(1.0 / scene.simulation.simulation_steps)
        self.skin = dtype(skin * reach)
        # A hair more than reach + skin, so that rounding never loses a pair the bound promises.
        self.radius = dtype((reach + skin * reach) * (1.0 + 1e-5))
        self.grid = spanning_hash_grid(solver, 2.0 * float(self.radius))  # a query spans at most 2 x 2 x 2 cells
        self.points32 = wp.empty(self.dim, dtype=wp.vec3, device=dev)
        # NaN until the first build: no displacement bounds the box, so the first check finds the list stale.
        self.x_built = wp.array(np.full((self.dim, 3), np.nan), dtype=solver.vec3, device=dev)
        self.pairs = wp.zeros((self.dim, LIST_PAIRS), dtype=wp.int32, device=dev)
        self.found = wp.zeros(self.dim, dtype=wp.int32, device=dev)
        self.most_found = wp.zeros(1, dtype=wp.int32, device=dev)
        self.box = wp.array(np.array([[np.inf] * 3, [-np.inf] * 3]), dtype=solver.vec3, device=dev)
        self.stale = wp.ones(1, dtype=wp.int32, device=dev)
        self.builds = 0  # counted on the host: launches made directly (a graph replay is not counted)
        self._box_threads = -(-self.dim // BOX_BLOCK) * BOX_BLOCK
        self._to32 = to_float32_kernel(dtype)
        self._list = candidate_pairs_kernel(dtype, LIST_PAIRS)
        self._moved = displacement_box_kernel(dtype)
        self._check = stale_kernel(dtype)
        self._push = listed_push_kernel(dtype, LIST_PAIRS)

    def _rebuild(self, x) -> None:
        self.builds += 1
        dev = self.grid.device
        wp.launch(self._to32, self.dim, inputs=[x], outputs=[self.points32], device=dev)
        self.grid.build(self.points32, 2.0 * float(self.radius))
        wp.launch(self._list, self.dim, device=dev,
                  inputs=[self.n, self.grid.id, self.pinned, self.radius, self.points32, x],
                  outputs=[self.pairs, self.found, self.most_found])
        wp.copy(self.x_built, x)

    def __call__(self, mat, last, src, dst) -> None:
        dev = self.grid.device
        wp.launch(self._moved, self._box_threads, inputs=[self.dim, self.x_built, src.x, self.box], device=dev,
                  block_dim=BOX_BLOCK)
        wp.launch(self._check, 1, inputs=[self.skin, self.box, self.stale], device=dev)
        wp.capture_if(self.stale, on_true=self._rebuild, x=src.x)
        wp.launch(self._push, self.dim, device=dev,
                  inputs=[self.n, self.grid.id, self.thickness, self.inv_substeps, self.radius,
                          self.points32, self.pairs, self.found, src.x, src.v],
                  outputs=[dst.x, dst.v])
