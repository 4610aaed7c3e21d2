"""The self-collision stage, in the form that suits the device and the solver.

- Differentiable solver: candidate pairs off the tape, pushes on it (warpcloth/diff/self_collision_pairs.py).
- CUDA: a ``wp.HashGrid`` built every step and one query kernel; the step stays a fixed list of launches that a
  CUDA graph replays. With ``CUDA_KEEP_LIST``, a neighbour list built in parallel and rebuilt only when stale
  instead (warpcloth/parallel_list.py; off: on an H100 and an H200 its CUDA graph fails to instantiate).
- CPU: a neighbour list with a skin (kernels/neighbour_list.py), built a few steps ahead of the masses and rebuilt
  only when they have moved so much from the build's positions that it may miss a pair (see ``stale_list_kernel``),
  but for up to ``FAST_CAPACITY`` fast masses that the check exempts, whose pairs are looked up in the build's
  cells each step instead. At 50 x 50 the hash grid costs about 0.6 ms per step on one CPU core (its build alone
  0.1 ms); the list costs about 40 us per step (check 4.4 us and pushes 35 us, on the crumpled selfCollision cloth,
  replayed in a graph; the fast masses' pairs about 1.5 us on average), and a rebuild (0.13 ms on a flat cloth,
  0.3 ms crumpled, over frames 40-90 of selfCollision) every 19 steps there (every 13.6 building where the masses
  are, every 8.3 without the exemption either), every 24 on pinned2, 29 on sphere.

All three compute the same pushes (every other mass of the copy within ``2 * thickness``); they differ only in
which pairs they look at and in the order of the sums.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import warp as wp

from .kernels.launch import CachedLaunch
from .parallel_list import ParallelListStage, spanning_hash_grid
from .kernels.neighbour_list import (
    FLAT_SLOTS,
    build_list_kernel,
    cell_row_count,
    flatten_list_kernel,
    sort_cells_kernel,
)
from .kernels.self_collision import (
    fast_pairs_kernel,
    listed_self_collision_kernel,
    self_collision_kernel,
    stale_list_kernel,
    to_float32_kernel,
)

# Of the reach: the list holds pairs within 1.5 * reach and lasts until two masses may have come 0.5 * reach closer.
# 0.4, 0.65 and 0.8 were 2-5% slower on selfCollision (more builds, or more listed pairs and candidates; 0.65 and 0.8
# again once the pair tests had become cheaper).
SKIN = 0.5
# A build lists the pairs near each other where the masses will be up to LEAD steps on at their present displacement
# per step, as far ahead as moves no two of them more than LEAD_SHARE of the skin apart (see sort_cells_kernel).
# selfCollision's builds in 2700 steps: 198 without, 139 with these (replayed on its recorded trajectory: 145 and 138
# with LEAD_SHARE 0.75 and 0.9, LEAD 12 the same as 8); at most 0.9 leaves a margin for rounding below the skin.
LEAD = 8.0
LEAD_SHARE = 0.9
LIST_CAPACITY = 16  # listed neighbours j > i per mass; a mass with more looks them up in the cells instead
# Masses the staleness check may exempt from the list's bound (their pairs then found in the build's cells, about
# 0.15 us each). List builds in selfCollision's 2700 steps: 325 without, 253, 238, 216 and 197 with 16, 32, 64 and 128;
# 64 and 128 about equally fast (the rebuilds saved against the cost of more fast masses per step; selfCollision
# in graph mode 0.170-0.181 ms/step with 128, against 0.173-0.213 without, the two alternated on a noisy machine;
# with the builds looking ahead, 64 and 128 again the same within the noise, 0.146-0.154 ms/step).
FAST_CAPACITY = 128
# CUDA: a neighbour list kept over steps (warpcloth/parallel_list.py) instead of a hash grid built every step. Off:
# on an H100 and an H200 a CUDA graph with it fails to instantiate ("invalid argument"; its rebuild sits in a
# conditional node), so it has never been timed there (docs/benchmarks.md, fifth session). The part a conditional
# body refuses is the wp.HashGrid build: a body of kernel launches or copies alone instantiates on an H100
# (benchmarks/gpu_kept_list_probe.py, docs/benchmarks.md seventh session). The CPU tests run it.
CUDA_KEEP_LIST = False


def make_self_collision_stage(solver, differentiable: bool = False, collide: bool = False) -> Callable:
    """Returns ``run(material, last, src, dst)`` for the solver's self-collision stage.

    ``collide``: the stage also resolves the scene's plane and sphere (the CPU neighbour-list form only).
    """
    if differentiable:
        from .diff.self_collision_pairs import make_pair_stage  # the tape-friendly form over candidate pairs

        return make_pair_stage(solver)
    if solver.device.is_cuda:
        return ParallelListStage(solver, SKIN) if CUDA_KEEP_LIST else _hash_grid_stage(solver)
    return NeighbourListStage(solver, collide)


def _hash_grid_stage(solver) -> Callable:
    scene, dtype, dev = solver.scene, solver.dtype, solver.device
    n = solver.num_points
    dim = solver.copies * n
    reach = 2.0 * scene.cloth.thickness
    collide_self = self_collision_kernel(dtype)
    to32 = to_float32_kernel(dtype)
    grid = spanning_hash_grid(solver, 2.0 * reach)  # a query of radius `reach` spans at most 2 x 2 x 2 cells
    points32 = wp.empty(dim, dtype=wp.vec3, device=dev) if dtype != wp.float32 else None

    def run_self_collision(mat, last, src, dst) -> None:
        points = src.x
        if points32 is not None:  # the hash grid takes float32 points
            wp.launch(to32, dim, inputs=[src.x], outputs=[points32], device=dev)
            points = points32
        grid.build(points, 2.0 * reach)
        wp.launch(collide_self, dim, device=dev,
                  inputs=[n, grid.id, solver.pinned, dtype(scene.cloth.thickness),
                          dtype(1.0 / scene.simulation.simulation_steps), points, src.x, src.v],
                  outputs=[dst.x, dst.v])

    return run_self_collision


class NeighbourList:
    """The pairs within ``radius`` of each other at the last build, and the cells they were found in.

    ``skin``: the list's skin (``radius`` less the reach); a build given the masses' displacements lists them ahead
    of the masses by as much as moves no two of them more than ``LEAD_SHARE * skin`` apart (0: never ahead).

    Attributes:
        x_built: (K * N,) vec3 the positions the pairs were listed at (a few steps ahead of the masses: see
            kernels/neighbour_list.py's ``sort_cells_kernel``).
        lo: (1,) vec3 lower bound of ``x_built`` that the cells are counted from.
        neighbours: (K * N, capacity) int32: the first of the masses listed at each mass (each pair at its lower
            index; grid neighbours (x + 1, y) and (x, y + 1) left out), ``neighbour_count`` of them, which may
            exceed the capacity.
        pairs, row_start: the same pairs (i, j) as one flat range per grid row, ``pairs[row_start[r]:row_start[r +
            1]]`` for the row r of their lower mass i; (i, -1) for a mass with more pairs than the capacity.
        cell, cell_start, cell_sorted: the build's cells (see kernels/neighbour_list.py), where a mass with more
            neighbours than the capacity finds them.
        centre: (3,) vec3 the staleness check's box centres of the displacements since the build at its last two
            checks, and its extrapolated centre (kernels/self_collision.py); each build sets the first two.
        builds: builds so far, counted on the host (launches made directly; a graph replay is not counted).
    """

    def __init__(self, solver, radius: float, capacity: int, skin: float = 0.0):
        dtype, dev = solver.dtype, solver.device
        grid = solver.grid
        self.masses = solver.copies * solver.num_points
        self.nw, self.nh, self.n = grid.nw, grid.nh, solver.num_points
        # Cells a hair wider than the radius along y and z, and than half of it along x: rounding in the cell index
        # never puts a pair farther apart than the ranges look.
        width = 1.001 * radius
        self.inv_width = solver.vec3(2.0 / width, 1.0 / width, 1.0 / width)
        # Dense cells along x over what the cloth can span (its diagonal, with Provot's 10% and a margin); a mass
        # beyond them shares the last cell, which costs candidates, not pairs.
        extent = float(np.linalg.norm(grid.rest_positions.max(axis=0) - grid.rest_positions.min(axis=0)))
        rows_across = max(3, math.ceil(1.25 * extent / radius) + 1)  # cells of full width along a line
        self.gx = 2 * rows_across
        self.cell_rows = cell_row_count(self.gx, self.n)
        buckets = solver.copies * self.cell_rows * self.gx
        self.dtype = dtype
        self.radius = dtype(radius)

        def new(shape, t):
            return wp.zeros(shape, dtype=t, device=dev)

        # Before the first build: positions 1000 units apart, so that the first check finds the list stale.
        spread = np.zeros((self.masses, 3))
        spread[:, 0] = 1000.0 * np.arange(self.masses)
        self.x_built = wp.array(spread, dtype=solver.vec3, device=dev)
        self.lo = new(1, solver.vec3)
        self.neighbours = new((self.masses, capacity), int)
        self.neighbour_count = new(self.masses, int)
        self.pairs = new(self.masses * capacity + FLAT_SLOTS, wp.vec2i)  # FLAT_SLOTS to spare
        self.row_start = new(solver.copies * grid.nh + 1, int)
        self.cell = new(self.masses, wp.vec4i)
        self.bucket = new(self.masses, int)
        self.count = new(buckets, int)  # the sort's scratch, zero between builds
        self.cell_start = new(buckets + 1, int)  # the last entry: K * N
        self.cell_sorted = new(self.masses, int)
        self.x_sorted = new(self.masses, solver.vec3)
        self.centre = new(3, solver.vec3)
        self.builds = 0
        self.lead = dtype(LEAD if skin > 0.0 else 0.0)  # without a skin no room to look ahead
        self.spread_limit = dtype(LEAD_SHARE * skin)
        self._no_motion = new(self.masses, solver.vec3)

        self._sort = CachedLaunch(sort_cells_kernel(dtype), 1, dev)
        self._list = CachedLaunch(build_list_kernel(dtype, capacity), self.masses, dev)
        self._flatten = CachedLaunch(flatten_list_kernel(capacity), 1, dev)

    def build(self, x: wp.array, v: wp.array | None = None) -> None:
        """Lists the pairs within ``radius`` of each other at positions ``x``, or, given each mass's displacement per
        step ``v``, at ``x + h * v`` for the h that kernels/neighbour_list.py's sort chooses."""
        self.builds += 1
        lead = self.lead if v is not None else self.dtype(0.0)
        # Three launches: the sort also keeps x_built and the check's centres and clears neighbour_count (each
        # launch or array operation saved is about 3 us).
        self._sort(self.n, self.gx, self.cell_rows, self.inv_width, lead, self.spread_limit, x,
                   self._no_motion if v is None else v, self.count, self.bucket, self.x_built, self.lo, self.centre,
                   self.cell, self.cell_start, self.cell_sorted, self.x_sorted, self.neighbour_count)
        self._list(self.nw, self.gx, self.cell_rows, self.radius, self.cell, self.cell_start, self.cell_sorted,
                   self.x_sorted, self.neighbours, self.neighbour_count)
        self._flatten(self.nw, self.neighbours, self.neighbour_count, self.pairs, self.row_start)


class NeighbourListStage:
    """``run(material, last, src, dst)``: self-collision over a :class:`NeighbourList` kept across steps (CPU).

    Each call first checks that the list still holds every pair in reach but for those of a few fast masses (at
    most ``FAST_CAPACITY``) and, if not, rebuilds it from ``src``'s positions and displacements (``wp.capture_if``:
    a host decision when launching directly, a conditional node when the step is captured as a graph), then adds
    the pushes of the fast masses' pairs, found in the build's cells (one thread), and moves the masses by these and
    the pushes of the other listed pairs. The first call always builds, also when it is captured. ``collide``: the
    same pass then resolves the scene's plane and sphere (the stages CS184 runs next).

    Attributes:
        fast, fast_count: (FAST_CAPACITY + 1,) and (1,) int32: the masses the last check exempted, ``fast_count``
            of them; ``is_fast``: (K * N,) int32, 1 for those masses.
    """

    def __init__(self, solver, collide: bool = False):
        dtype, dev = solver.dtype, solver.device
        scene = solver.scene
        reach = 2.0 * scene.cloth.thickness
        skin = SKIN * reach
        # The build keeps a hair more than reach + skin, so that rounding never loses a pair the bound promises.
        self.list = NeighbourList(solver, (reach + skin) * (1.0 + 1e-5), LIST_CAPACITY, skin)
        self.rows = solver.copies * solver.grid.nh  # the pushes run one thread per grid row
        self.pinned = solver.pinned
        self.thickness = dtype(scene.cloth.thickness)
        self.skin = dtype(skin)
        self.inv_substeps = dtype(1.0 / scene.simulation.simulation_steps)
        self.acc = wp.zeros(self.list.masses, dtype=wp.types.vector(4, dtype), device=dev)
        self.centre = self.list.centre
        self.stale = wp.zeros(1, dtype=wp.int32, device=dev)
        # The masses exempted from the list's bound (see stale_list_kernel), and a flag per mass.
        self.fast = wp.zeros(FAST_CAPACITY + 1, dtype=wp.int32, device=dev)
        self.fast_count = wp.zeros(1, dtype=wp.int32, device=dev)
        self.is_fast = wp.zeros(self.list.masses, dtype=wp.int32, device=dev)
        has_pins = bool(solver.grid.pinned.any())
        self._check = CachedLaunch(stale_list_kernel(dtype, FAST_CAPACITY), 1, dev)
        self._fast = CachedLaunch(fast_pairs_kernel(dtype, has_pins), 1, dev)
        plane, sphere = collide and scene.plane is not None, collide and scene.sphere is not None
        self._colliders = solver.collider_arguments()
        self._push = CachedLaunch(listed_self_collision_kernel(dtype, LIST_CAPACITY, plane, sphere, has_pins),
                                  self.rows, dev)

    @property
    def rebuilds(self) -> int:
        """List builds so far (host side: launches made directly; graph replays are not counted)."""
        return self.list.builds

    def __call__(self, mat, last, src, dst) -> None:
        nl = self.list
        self._check(self.skin, nl.x_built, src.x, self.centre, self.fast, self.fast_count, self.is_fast, self.stale)
        wp.capture_if(self.stale, on_true=self.list.build, x=src.x, v=src.v)
        self._fast(nl.nw, nl.n, self.pinned, self.thickness, nl.gx, nl.cell_rows, nl.inv_width, nl.lo, nl.cell_start,
                   nl.cell_sorted, self.centre, self.fast, self.fast_count, self.is_fast, src.x, self.acc)
        (plane_point, plane_normal, plane_offset), (sphere_origin, sphere_radius) = self._colliders
        self._push(nl.nw, nl.nh, self.pinned, self.thickness, self.inv_substeps, nl.pairs, nl.row_start, nl.gx,
                   nl.cell_rows, nl.cell, nl.cell_start, nl.cell_sorted, self.is_fast, plane_point, plane_normal,
                   plane_offset, mat.plane_friction, sphere_origin, sphere_radius, mat.sphere_friction, last.x, src.x,
                   src.v, self.acc, dst.x, dst.v)

