"""The solver's gather form of a step (kernels/grid_step.py): what the scene lets it specialise, and its launches.

Two passes (Verlet, then Provot), or, where no self-collision comes between them, one pass that does both in
blocks that share their masses' new positions. The CUDA forward solver uses it by default
(``Solver(grid_passes=None)``); the CPU can run it too (tests compare it with the stage-by-stage step, the one-pass
form only with ``wp.config.enable_cpu_blocks``), though there the scatter kernels are faster.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels.grid_mass import vec6
from .kernels.grid_patch import patch_block, patch_launch_size
from .kernels.grid_step import (TILE, check_column, grid_provot_kernel, grid_step_kernel, grid_verlet_kernel,
                                launch_size, step_block, step_launch_size)
from .kernels.integrate import enabled_directions
from .kernels.launch import PlainLaunch

# Rest lengths of one direction that differ by less than this fraction of their mean are taken as equal: a flat
# grid's differ only by the rounding of its positions (~1e-16), a vertical CS184 cloth's by ~1e-3 (its z offsets).
UNIFORM_REST_TOLERANCE = 1e-12

# How the forward CUDA passes are laid out and compiled (kernels/grid_step.py); benchmarks/gpu_passes.py varies them.
# Measured on an H100 (docs/gpu/h100-passes.log), ms for both passes at 1024^2 / 2048^2 on the flat cloth:
# row-major exact 0.0853 / 0.3093, tiles of 4 rows 0.0829 / 0.3042, row-major fast math 0.0728 / 0.2671, tiles of
# 4 rows and fast math 0.0709 / 0.2597 (8 rows: no better). Fast math (approximate float32 square roots and divisions
# in the spring forces and Provot) changes float32 trajectories by a few ulp per step; set it False for CUDA results
# that match the CPU's rounding (float64 is never affected). The differentiable solver and the CPU always run the
# exact row-major form. Seventh session, with the pointer reads, reciprocal-root springs and the Provot pass's two
# steps (H100, fused, docs/gpu/h100-passes-two-step.log): 8 rows 0.0430 / 0.1441, 4 rows 0.0434 / 0.1445,
# row-major 0.0460 / 0.1568. 8 rows was the fastest at 1024^2 (by 1%, as in the sixth session's run: 2%), so 8.
CUDA_TILE_ROWS = 8
CUDA_FAST_MATH = True
# (Positions padded to 16-byte vec4 were tried as well: slower, 0.0752 against 0.0711 ms at 1024^2,
# docs/gpu/h100-passes-padded.log.)
# The one-pass step's blocks, (width, rows[, masses per thread]) masses, or None for two passes
# (kernels/grid_step.py). Measured on an H200 (docs/gpu/h200-passes.log), ms per step at 1024^2 / 2048^2, flat
# cloth, fast math: two passes 0.0696 / 0.2560; one pass in blocks of 32 x 16 threads 0.126 / 0.495, 32 x 8 0.164 /
# 0.633, 64 x 8 0.171 / 0.644, 32 x 32 too many registers to launch. With the tile-load staging and the interior
# stencil, on an H100 (docs/gpu/h100-passes-fused.log): 32 x 32 masses 4 a thread 0.0766 / 0.2437 against the fused
# two passes' 0.0630 / 0.2196. So two passes stay the default; the one-pass form is kept for the layout search.
CUDA_STEP_REGION: tuple[int, ...] | None = None
# The two passes' patch layout, (width, rows[, masses per thread]) per block, or None for CUDA_TILE_ROWS
# (kernels/grid_patch.py: each block stages the positions its stencil reads in shared memory). On an H100, fused:
# 32 x 32 masses 4 a thread 0.0706 / 0.2071, 64 x 16 x 4 0.0718 / 0.2086, 32 x 8 0.0760 / 0.2821 against the tiles'
# 0.0630 / 0.2196 (H200: 0.0677 / 0.2006 against 0.0612 / 0.2158): faster only at 2048^2, so off.
CUDA_PATCH: tuple[int, ...] | None = None
# A cap on registers per thread for the forward CUDA kernels, or None for the compiler's choice (the register note
# in kernels/grid_step.py). On an H100 every cap timed made the step slower (fused, 1024^2: 96 registers 0.0751
# against 0.0630 ms; the patch layouts capped at 64, and the edge-form Provot at 80, likewise), so none.
CUDA_MAX_REGISTERS: int | None = None
# Where nothing comes between the two passes (no self-collision), run them as one stage of the solver that keeps
# the Verlet pass's new positions to itself and lets the Provot pass update v in place, only for the masses it
# corrects: the Provot pass then reads and writes x alone for most masses (72 bytes a mass for the step in float32,
# against 96), and the step can write over its input. False: two stages, each writing a whole state.
CUDA_FUSED_PASSES = True
# Whether the forward Provot pass takes its split form (kernels/grid_mass.py ``provot_mean_two_step_func``): at a
# mass two or more inside every edge, a test of all twelve springs without a branch, and the exact sums only where
# one is near its limit, reading the positions again (volatile reads, so ptxas keeps none of the test's values:
# 48 registers in place); near the edges the exact sums alone. False: the edge form everywhere (46 registers).
# Measured on an H100 (docs/gpu/h100-passes-two-step.log, ms at 1024^2 / 2048^2, fused, tiles of 4 rows): the
# two-step split form 0.0434 / 0.1445 against the edge form's 0.0513 / 0.1809 (ncu, 8 rows, 1024^2: the Provot pass
# 22 us against the Verlet pass's 26 us, at ncu's locked clock). Before the two steps, when the split form was the
# interior stencil of the exact sums (128 registers), it was the slower: 0.0545 / 0.1959 against the edge form's
# 0.0519 / 0.1858 (docs/gpu/h100-passes-direct-reads.log); an earlier branch-free first test (137 registers, before
# the volatile reads) was slower still, 0.0785 / 0.2909 against 0.0630 / 0.2196 (docs/gpu/h100-passes-fused.log).
CUDA_PROVOT_SPLIT = True
# Masses a thread of the forward CUDA passes takes down its column, in tiles of CUDA_TILE_ROWS bands of that many
# rows (kernels/grid_thread.py ``column``): the masses' stencils share positions, which the thread then reads once
# (SASS, sm_90: 62 global loads for two masses in the Verlet pass against 2 x 38; 317 instructions a mass against
# 394; 64 registers against 48). On an H100 (docs/gpu/h100-passes-two-step.log, fused, ms at 1024^2 / 2048^2): 2 a
# thread in tiles of 8 rows 0.0445 / 0.1381 and of 4 rows 0.0449 / 0.1384, 4 a thread 0.0538 / 0.1546, against one
# a thread's 0.0430 / 0.1441 (8 rows): 4% faster at 2048^2, 3% slower at 1024^2, so 1.
CUDA_COLUMN_MASSES = 1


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
    """The Verlet pass (named ``verlet``, ``verlet+plane``, ... after what it fuses) and the Provot pass of a solver.

    Args:
        solver: the :class:`~warpcloth.solver.Solver` whose grid, pins and colliders to use.
        structural, shearing, bending: the enabled spring types.
        collide: resolve the plane and the sphere in the Verlet pass (when no self-collision comes between).
        tile_rows, fast_math: the layout and compilation of kernels/grid_step.py; ``None``: ``CUDA_TILE_ROWS`` and
            ``CUDA_FAST_MATH`` for the forward CUDA solver, row-major and exact otherwise.
        step_region: ``(width, rows)`` masses (and threads) per block of the one-pass step, or ``(width, rows,
            per_thread)`` with each thread taking ``per_thread`` masses of a column; used where ``collide`` is set (no
            self-collision between the passes); ``None``: ``CUDA_STEP_REGION`` for the forward CUDA solver (and on
            the CPU with ``wp.config.enable_cpu_blocks``), two passes otherwise; ``False``: two passes.
        patch: ``(width, rows[, per_thread])`` masses per block of the two passes' patch layout, in place of
            ``tile_rows``; ``None``: ``CUDA_PATCH`` for the forward CUDA solver, none otherwise; ``False``: none.
        fused: where ``collide`` is set and the step is not one pass, the two passes as the one stage
            ``run_passes`` (see ``CUDA_FUSED_PASSES``); ``None``: ``CUDA_FUSED_PASSES`` for the forward CUDA
            solver, two stages otherwise.
        provot_split: whether the Provot pass takes the interior form (``CUDA_PROVOT_SPLIT``); ``None``:
            ``CUDA_PROVOT_SPLIT`` for the forward CUDA solver, True otherwise. (The differentiated layout always
            takes the edge form.)
        column: masses a thread takes down its column in the tiled layout; ``None``: ``CUDA_COLUMN_MASSES`` for
            the forward CUDA solver in tiles, 1 otherwise.

    Attributes:
        one_pass: the step is the single launch ``run_step`` (named ``step_name``), not ``run_verlet`` then
            ``run_provot``.
        fused: the step is ``run_passes`` (named ``step_name``), which can write over its input.
    """

    def __init__(self, solver, structural: bool, shearing: bool, bending: bool, collide: bool,
                 tile_rows: int | None = None, fast_math: bool | None = None,
                 step_region: tuple[int, ...] | bool | None = None, patch: tuple[int, ...] | bool | None = None,
                 fused: bool | None = None, provot_split: bool | None = None, column: int | None = None):
        g, s, dtype, dev = solver.grid, solver.scene, solver.dtype, solver.device
        self.solver = solver
        uniform = uniform_rest_lengths(g.rest_length, g.has_spring)
        self.uniform_rest = uniform is not None
        self.rest_uniform = vec6(dtype)(*(uniform if uniform is not None else np.zeros(6)))
        self.has_pins = bool(g.pinned.any())
        self.plane = collide and s.plane is not None
        self.sphere = collide and s.sphere is not None
        self.verlet_name = "+".join(["verlet"] + (["plane"] if self.plane else []) + (["sphere"] if self.sphere else []))
        forward_cuda = dev.is_cuda and not solver.differentiable
        self.tile_rows = (CUDA_TILE_ROWS if forward_cuda else 0) if tile_rows is None else tile_rows
        self.fast_math = (CUDA_FAST_MATH and forward_cuda) if fast_math is None else fast_math
        self.patch = (CUDA_PATCH if forward_cuda else None) if patch is None else (patch or None)
        if column is None:
            column = CUDA_COLUMN_MASSES if forward_cuda and self.tile_rows and not self.patch else 1
        self.column = int(column)
        check_column(self.column, self.tile_rows, self.patch)
        if self.patch:
            self.patch = tuple(int(k) for k in self.patch)
            dim, self.tiles_x, self.tiles_per_copy = patch_launch_size(g.nw, g.nh, solver.copies, self.patch)
            block = patch_block(self.patch)[0]
        else:
            dim, self.tiles_x, self.tiles_per_copy = launch_size(g.nw, g.nh, solver.copies, self.tile_rows,
                                                                 self.column)
            block = TILE
        directions = enabled_directions(structural, shearing, bending)
        self.max_registers = CUDA_MAX_REGISTERS if forward_cuda else None
        layout = dict(batched=solver.copies > 1, tile_rows=self.tile_rows, fast_math=self.fast_math,
                      max_registers=self.max_registers, patch=self.patch, column=self.column)
        self._verlet = PlainLaunch(
            grid_verlet_kernel(dtype, directions, self.uniform_rest, self.has_pins, self.plane, self.sphere, **layout),
            dim, dev, block_dim=block)
        if provot_split is None:
            provot_split = CUDA_PROVOT_SPLIT or not forward_cuda
        self._provot_layout = dict(layout, split=bool(provot_split))
        self._provot = PlainLaunch(grid_provot_kernel(dtype, self.uniform_rest, self.has_pins, **self._provot_layout),
                                   dim, dev, block_dim=block)
        self._rows = {}
        self._no_rows = wp.empty((0, 0), dtype=dtype, device=dev)
        self._plane_args, self._sphere_args = solver.collider_arguments()
        self._dt = dtype(solver.dt)

        if step_region is None:
            # Where the blocks' threads can share positions: CUDA, or the CPU when it runs blocks as fibers (tests).
            can_share = forward_cuda or (dev.is_cpu and wp.config.enable_cpu_blocks and not solver.differentiable)
            step_region = CUDA_STEP_REGION if can_share else None
        self.one_pass = bool(collide and step_region)
        self.step_name = self.verlet_name + "+provot"
        if self.one_pass:
            region = tuple(int(k) for k in step_region)
            if dev.is_cpu and not wp.config.enable_cpu_blocks:
                raise ValueError("the one-pass grid step needs wp.config.enable_cpu_blocks on the CPU (its blocks "
                                 "share positions); pass step_region=False for two passes")
            step_dim, self.step_tiles_x, self.step_tiles_per_copy = step_launch_size(g.nw, g.nh, solver.copies,
                                                                                     region)
            self._step = PlainLaunch(
                grid_step_kernel(dtype, directions, self.uniform_rest, self.has_pins, self.plane, self.sphere,
                                 batched=solver.copies > 1, region=region, fast_math=self.fast_math,
                                 max_registers=self.max_registers),
                step_dim, dev, block_dim=step_block(region)[0])

        fuse = (CUDA_FUSED_PASSES and forward_cuda) if fused is None else fused
        self.fused = bool(collide and fuse and not self.one_pass)
        if self.fused:
            self._provot_in_place = PlainLaunch(
                grid_provot_kernel(dtype, self.uniform_rest, self.has_pins, **self._provot_layout, v_in_place=True),
                dim, dev, block_dim=block)
            self._new_x = wp.empty(solver.copies * g.nw * g.nh, dtype=solver.vec3, device=dev)

    def _advance_arguments(self, mat, src, x_out: wp.array, v_out: wp.array) -> tuple:
        """What the Verlet pass and the one-pass step take after the grid and its tiles, in kernel order."""
        sv = self.solver
        return (sv.rest_length, self.rest_uniform, sv.pinned, mat.ks, mat.damping, mat.mass, sv.gravity, self._dt,
                *self._plane_args, mat.plane_friction, *self._sphere_args, mat.sphere_friction,
                src.x, self.rows_of(src.x), src.v, x_out, v_out)

    def rows_of(self, x: wp.array) -> wp.array:
        """``x`` seen as (copies * nh, 3 * nw) floats, aliasing its memory, for the layouts that stage patches of it
        (an empty array for the others, which never read it)."""
        if not (self.patch or self.one_pass):
            return self._no_rows
        key = (x.ptr, x.shape)
        if key not in self._rows:
            if len(self._rows) >= 8:  # a simulator steps between two or three states; forget views of old ones
                self._rows.clear()
            nw = self.solver.grid.nw
            self._rows[key] = wp.array(ptr=x.ptr, dtype=x.dtype._wp_scalar_type_, shape=(x.shape[0] // nw, 3 * nw),
                                       device=x.device, copy=False)
        return self._rows[key]

    def run_verlet(self, mat, last, src, dst) -> None:
        g = self.solver.grid
        self._verlet(g.nw, g.nh, self.tiles_x, self.tiles_per_copy, *self._advance_arguments(mat, src, dst.x, dst.v))

    def run_provot(self, mat, last, src, dst) -> None:
        sv, g = self.solver, self.solver.grid
        self._provot(g.nw, g.nh, self.tiles_x, self.tiles_per_copy, sv.rest_length, self.rest_uniform, sv.pinned,
                     src.x, self.rows_of(src.x), src.v, dst.x, dst.v)

    def run_passes(self, mat, last, src, dst) -> None:
        """Both passes (``fused``): the Verlet pass writes its positions to a buffer of its own and v to ``dst``,
        which the Provot pass then corrects in place. ``dst`` may be ``src``: each thread reads the v it writes,
        and the Provot pass reads only the new positions."""
        sv, g = self.solver, self.solver.grid
        self._verlet(g.nw, g.nh, self.tiles_x, self.tiles_per_copy,
                     *self._advance_arguments(mat, src, self._new_x, dst.v))
        self._provot_in_place(g.nw, g.nh, self.tiles_x, self.tiles_per_copy, sv.rest_length, self.rest_uniform,
                              sv.pinned, self._new_x, self.rows_of(self._new_x), dst.v, dst.x, dst.v)

    def run_step(self, mat, last, src, dst) -> None:
        g = self.solver.grid
        self._step(g.nw, g.nh, self.step_tiles_x, self.step_tiles_per_copy,
                   *self._advance_arguments(mat, src, dst.x, dst.v))
