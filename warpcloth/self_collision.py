"""The self-collision stage, in the form that suits the device and the solver.

- Differentiable solver: candidate pairs off the tape, pushes on it (warpcloth/diff/self_collision_pairs.py).
- CUDA: a ``wp.HashGrid`` built every step and one query kernel; the step stays a fixed list of launches that a
  CUDA graph replays. The hash grid is sized by the number of masses (:func:`hash_grid_cells`).
- CPU: a neighbour list with a skin (kernels/neighbour_list.py), built a few steps ahead of the masses and rebuilt
  only when they have moved so much from the build's positions that it may miss a pair (see ``stale_list_kernel``),
  but for up to ``FAST_CAPACITY`` fast masses that the check exempts, whose pairs are looked up in the build's
  cells each step instead. On one CPU core a hash grid rebuilt every step costs an order of magnitude more than
  the list's check and pushes (docs/benchmarks.md).

All three compute the same pushes (every other mass of the copy within ``2 * thickness``); they differ only in
which pairs they look at and in the order of the sums.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import warp as wp

from .kernels.launch import CachedLaunch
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
from .options import SolverOptions

# Of the reach: the list holds pairs within 1.5 * reach and lasts until two masses may have come 0.5 * reach closer
# (other skins measured slower on selfCollision: docs/benchmarks.md).
SKIN = 0.5
# A build lists the pairs near each other where the masses will be some steps on at their present displacement per
# step (at most SolverOptions.neighbour_list_lead), as far ahead as moves no two of them more than LEAD_SHARE of the
# skin apart (see sort_cells_kernel); below 1, a margin for rounding below the skin.
LEAD_SHARE = 0.9
# Masses the staleness check may exempt from the list's bound (their pairs then found in the build's cells): each
# one exempted spares rebuilds and costs a cell lookup a step.
FAST_CAPACITY = 128

# The CUDA hash grid: how many cells along each axis. Its build clears 8 bytes a cell, while a grid narrower than
# the cloth wraps it, so that distant parts share cells and every query reads their masses too. The best trade grows
# with the masses (docs/gpu.md): a cap of (HASH_CELLS_PER_MASS x masses)^(1/3) cells rounded up to a multiple of 64,
# never below 256 nor above MAX_HASH_CELLS (8.6 GB of cell bounds).
HASH_CELLS_PER_MASS = 48
MAX_HASH_CELLS = 1024


def hash_grid_cells(span: float, masses: int, cap: int | None = None) -> int:
    """Cells along each axis of a hash grid over ``masses`` masses of a cloth ``span`` cells wide: enough to span
    it (two more for the cells a query reaches past its edges), within ``cap`` (default: the rule above), and at
    least 32."""
    if cap is None:
        cap = min(MAX_HASH_CELLS, max(256, 64 * math.ceil((HASH_CELLS_PER_MASS * masses) ** (1.0 / 3.0) / 64)))
    return int(max(32, min(cap, math.ceil(span) + 2)))


def make_self_collision_stage(model, options: SolverOptions, *, collide: bool = False,
                              differentiable: bool = False) -> Callable:
    """Returns ``run(material, last, src, dst)`` for the self-collision stage of ``model`` (a
    :class:`~warpcloth.solver.DeviceModel`).

    ``collide``: the stage also resolves the scene's plane and sphere (the CPU neighbour-list form only).
    """
    if differentiable:
        from .diff.self_collision_pairs import PairStage  # the tape-friendly form over candidate pairs

        return PairStage(model)
    if model.device.is_cuda:
        if collide:
            raise ValueError("the CUDA self-collision stage does not resolve the colliders; launch them after it")
        return HashGridStage(model, options.hash_grid_cells)
    return NeighbourListStage(model, options, collide=collide)


class HashGridStage:
    """``run(material, last, src, dst)``: self-collision through a ``wp.HashGrid`` built every step (CUDA).

    The grid wraps around every ``cells`` cells, so it must span the cloth: with too few, distant parts of a large
    cloth share cells, and every query reads their masses too (docs/gpu.md). Its cells along each axis:
    :func:`hash_grid_cells`, or ``cells_cap`` in place of the rule's cap; ``span``: the cloth's extent, scene units
    (default: its width or height, the larger).
    """

    def __init__(self, model, cells_cap: int | None = None, span: float | None = None):
        scene, dtype, dev = model.scene, model.dtype, model.device
        self.model = model
        self.n = model.num_points
        self.dim = model.copies * self.n
        reach = 2.0 * scene.cloth.thickness
        self.cell_width = 2.0 * reach  # a query of radius `reach` spans at most 2 x 2 x 2 cells
        cloth = scene.cloth
        span = max(cloth.width, cloth.height) if span is None else span
        self.cells = hash_grid_cells(span / self.cell_width, self.dim, cells_cap)
        self.grid = wp.HashGrid(self.cells, self.cells, self.cells, device=dev)
        self.grid.reserve(self.dim)
        self._collide = self_collision_kernel(dtype)
        self._model_inputs = ()  # what a kernel in place of the grid's reads after the substeps (a mesh's stage)
        self._to32 = to_float32_kernel(dtype)
        self._points32 = wp.empty(self.dim, dtype=wp.vec3, device=dev) if dtype != wp.float32 else None
        self._thickness = dtype(scene.cloth.thickness)
        self._inv_substeps = dtype(1.0 / scene.simulation.simulation_steps)

    def __call__(self, mat, last, src, dst) -> None:
        dev = self.model.device
        points = src.x
        if self._points32 is not None:  # the hash grid takes float32 points
            wp.launch(self._to32, self.dim, inputs=[src.x], outputs=[self._points32], device=dev)
            points = self._points32
        self.grid.build(points, self.cell_width)
        wp.launch(self._collide, self.dim, device=dev,
                  inputs=[self.n, self.grid.id, self.model.pinned, self._thickness, self._inv_substeps,
                          *self._model_inputs, points, src.x, src.v],
                  outputs=[dst.x, dst.v])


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

    def __init__(self, model, radius: float, capacity: int, skin: float = 0.0, lead: float = 0.0):
        dtype, dev = model.dtype, model.device
        grid = model.grid
        vec3 = model.vec3
        self.masses = model.copies * model.num_points
        self.nw, self.nh, self.n = grid.nw, grid.nh, model.num_points
        # Cells a hair wider than the radius along y and z, and than half of it along x: rounding in the cell index
        # never puts a pair farther apart than the ranges look.
        width = 1.001 * radius
        self.inv_width = vec3(2.0 / width, 1.0 / width, 1.0 / width)
        # Dense cells along x over what the cloth can span (its diagonal, with Provot's 10% and a margin); a mass
        # beyond them shares the last cell, which costs candidates, not pairs.
        extent = float(np.linalg.norm(grid.rest_positions.max(axis=0) - grid.rest_positions.min(axis=0)))
        rows_across = max(3, math.ceil(1.25 * extent / radius) + 1)  # cells of full width along a line
        self.gx = 2 * rows_across
        self.cell_rows = cell_row_count(self.gx, self.n)
        buckets = model.copies * self.cell_rows * self.gx
        self.dtype = dtype
        self.radius = dtype(radius)

        def new(shape, t):
            return wp.zeros(shape, dtype=t, device=dev)

        # Before the first build: positions 1000 units apart, so that the first check finds the list stale.
        spread = np.zeros((self.masses, 3))
        spread[:, 0] = 1000.0 * np.arange(self.masses)
        self.x_built = wp.array(spread, dtype=vec3, device=dev)
        self.lo = new(1, vec3)
        self.neighbours = new((self.masses, capacity), int)
        self.neighbour_count = new(self.masses, int)
        self.pairs = new(self.masses * capacity + FLAT_SLOTS, wp.vec2i)  # FLAT_SLOTS to spare
        self.row_start = new(model.copies * grid.nh + 1, int)
        self.cell = new(self.masses, wp.vec4i)
        self.bucket = new(self.masses, int)
        self.count = new(buckets, int)  # the sort's scratch, zero between builds
        self.cell_start = new(buckets + 1, int)  # the last entry: K * N
        self.cell_sorted = new(self.masses, int)
        self.x_sorted = new(self.masses, vec3)
        self.centre = new(3, vec3)
        self.builds = 0
        self.lead = dtype(lead if skin > 0.0 else 0.0)  # without a skin no room to look ahead
        self.spread_limit = dtype(LEAD_SHARE * skin)
        self._no_motion = new(self.masses, vec3)

        self._sort = CachedLaunch(sort_cells_kernel(dtype), 1, dev)
        self._list = CachedLaunch(build_list_kernel(dtype, capacity), self.masses, dev)
        self._flatten = CachedLaunch(flatten_list_kernel(capacity), 1, dev)

    def build(self, x: wp.array, v: wp.array | None = None) -> None:
        """Lists the pairs within ``radius`` of each other at positions ``x``, or, given each mass's displacement per
        step ``v``, at ``x + h * v`` for the h that kernels/neighbour_list.py's sort chooses."""
        self.builds += 1
        lead = self.lead if v is not None else self.dtype(0.0)
        # Three launches: the sort also keeps x_built and the check's centres and clears neighbour_count (each
        # launch or array operation saved is a fixed cost on the CPU: docs/benchmarks.md).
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

    def __init__(self, model, options: SolverOptions, collide: bool = False):
        dtype, dev = model.dtype, model.device
        scene = model.scene
        reach = 2.0 * scene.cloth.thickness
        skin = SKIN * reach
        capacity = options.neighbour_list_capacity
        # The build keeps a hair more than reach + skin, so that rounding never loses a pair the bound promises.
        self.list = NeighbourList(model, (reach + skin) * (1.0 + 1e-5), capacity, skin, options.neighbour_list_lead)
        self.rows = model.copies * model.grid.nh  # the pushes run one thread per grid row
        self.pinned = model.pinned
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
        has_pins = model.has_pins
        self._check = CachedLaunch(stale_list_kernel(dtype, FAST_CAPACITY), 1, dev)
        self._fast = CachedLaunch(fast_pairs_kernel(dtype, has_pins=has_pins), 1, dev)
        plane, sphere = collide and scene.plane is not None, collide and scene.sphere is not None
        self._colliders = model.colliders
        self._push = CachedLaunch(listed_self_collision_kernel(dtype, capacity, plane=plane, sphere=sphere,
                                                               has_pins=has_pins), self.rows, dev)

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
        self._push(nl.nw, nl.nh, self.pinned, self.thickness, self.inv_substeps, nl.pairs, nl.row_start, nl.gx,
                   nl.cell_rows, nl.cell, nl.cell_start, nl.cell_sorted, self.is_fast, self._colliders,
                   mat.plane_friction, mat.sphere_friction, last.x, src.x, src.v, self.acc, dst.x, dst.v)

