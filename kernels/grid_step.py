"""The gather kernels of a regular cloth grid: a step in one or two passes over the masses (CUDA, differentiable
solver).

Provot compares spring lengths at the new positions, so a mass's correction needs its neighbours' new positions.
Two passes do that through global memory: ``grid_verlet_kernel`` (gravity, springs, Verlet and, where the scene has
them and no self-collision comes between, the plane and sphere responses), then ``grid_provot_kernel``. Each pass
reads x and v once and writes them once; the neighbours' positions come from the cache (the stencil reaches two
rows either way). Against one kernel per stage (verlet, plane, provot: 216 bytes a mass, each pass also reading six
rest lengths and the pin flags), this moves 96 bytes a mass on a scene without pins and with uniform rest lengths;
72 where the Provot pass updates v in place (``v_in_place``: it reads and writes v only for the masses it moves,
warpcloth/grid_passes.py's fused passes). In the forward layouts, masses two or more inside every edge take a form
of the stencil without neighbour tests (``split``), so that the compiler can issue the neighbours' loads together;
the state is read and written through its pointers instead of Warp's indexing, the float32 fast-math springs take
one reciprocal square root, and the Provot pass tests every spring before it computes any correction (all in
kernels/grid_mass.py). Both passes are bound by instruction issue and latency rather than DRAM (Nsight Compute,
docs/benchmarks.md), so these count instructions; so does ``column``, several masses a thread
(kernels/grid_thread.py).
Where nothing comes between the two (no self-collision), ``grid_step_kernel`` does the step in one pass, 48 bytes
a mass: each CUDA block stages its patch of old positions in shared memory and shares its masses' new positions
there, at the price of advancing a ring of masses that the neighbouring blocks advance too. The only other bytes
are what a scene needs:

- ``uniform_rest``: on a flat grid every spring of a direction has the same rest length, passed as six numbers
  instead of read per spring (a vertical CS184 cloth has a random z offset per mass, so its rest lengths differ and
  are read from the (6, N) array);
- ``has_pins``: a scene without pins reads no pin flags.

The springs are gathered per mass: each mass evaluates the (up to twelve) springs it touches, so every spring is
evaluated twice, once per end, without atomics (deterministic). Provot moves each free mass by the mean of its
springs' corrections (see kernels/provot.py for why the mean). The three kernels share that arithmetic
(kernels/grid_mass.py ``advance_func``, ``provot_mean_func``), so the one-pass step gives the two passes' result
bit for bit; what a thread of the two passes does (one mass, or several down a column) is kernels/grid_thread.py,
the patch layout's staging kernels/grid_patch.py. The
differentiable solver runs the two-pass kernels stage by stage (colliders in their own launches, see
warpcloth/solver.py), so that each stage's gradient can be checked alone. Written for batches: thread ``tid`` is
mass ``tid % N`` of copy ``tid // N``, with material values per copy.
"""


import functools

import warp as wp

from .grid_mass import advance_func, provot_mean_func, reciprocal_root_springs, vec6
from .grid_patch import blocks_launch_size, block_tile_func, patch_block, patch_masses_func, stage_patch_func
from .grid_thread import (provot_column_func, provot_mass_func, provot_step_func, verlet_column_func,
                          verlet_mass_func, verlet_step_func)
from .stencil import STENCIL_REACH, in_grid, vector_type

TILE = 256  # masses of a tile in the tiled layout: one CUDA block (launched with block_dim=TILE)


def launch_size(nw: int, nh: int, copies: int, tile_rows: int, column: int = 1) -> tuple[int, int, int]:
    """``(threads, tiles_x, tiles_per_copy)`` of a launch over ``copies`` grids in the layout ``tile_rows`` with
    ``column`` masses a thread (:func:`mass_of_thread_func`)."""
    if tile_rows == 0:
        return copies * nw * nh, 0, 0
    return blocks_launch_size(nw, nh, copies, TILE, TILE // tile_rows, tile_rows * column)


@functools.cache
def mass_of_thread_func(tile_rows: int, batched: bool, column: int = 1):
    """``mass_of(tid, nw, nh, tiles_x, tiles_per_copy) -> (copy, px, py)``: which mass a thread updates (the first of
    its ``column`` masses (px, py), (px, py + 1), ...).

    ``tile_rows == 0``: row-major, thread ``tid`` is mass ``tid``. Otherwise the threads of a CUDA block cover a tile
    of ``tile_rows`` bands of ``column`` rows of ``TILE / tile_rows`` masses, so that the rows above and below that
    the stencil reads are mostly the block's own (from L1) instead of other blocks' (from L2); a warp still reads
    32 consecutive masses of one row. Threads of a tile that overhangs the grid get a px or py outside it.
    """
    width = TILE // tile_rows if tile_rows else 1
    tile_of = block_tile_func(TILE, batched)

    @wp.func
    def mass_of(tid: int, nw: int, nh: int, tiles_x: int, tiles_per_copy: int):
        copy = int(0)
        if wp.static(tile_rows == 0):
            i = tid
            if wp.static(batched):
                copy = tid // (nw * nh)
                i = tid - copy * nw * nh
            return copy, i % nw, i // nw
        c, tx, ty, lane = tile_of(tid, tiles_x, tiles_per_copy)  # unsigned, as are the divisions by width
        band = ty * wp.uint32(wp.static(tile_rows)) + lane // wp.uint32(wp.static(width))
        return (int(c), int(tx * wp.uint32(wp.static(width)) + lane % wp.uint32(wp.static(width))),
                int(band * wp.uint32(wp.static(column))))

    return mass_of


def check_column(column: int, tile_rows: int, patch) -> None:
    """Raises unless ``column`` masses a thread suits the layout: 1, or more in tiles (``tile_rows`` > 0, no patch)."""
    if column < 1 or (column > 1 and (tile_rows == 0 or patch is not None)):
        raise ValueError(f"masses a thread down its column must be 1, or more in tiles of rows without patches; got "
                         f"{column} with tile_rows={tile_rows}, patch={patch}")


def differentiated_layout(tile_rows: int, fast_math: bool, patch) -> bool:
    """Whether a pass in this layout is ever differentiated: only the row-major exact form is (the differentiable
    solver's, warpcloth/grid_passes.py), so the others compile no adjoint (half the compile time, and no adjoint
    tiles to fit in shared memory), and split their stencil into the interior and the edges (``split`` in
    :func:`advance_func`; an adjoint of both forms would double the tape's code for no gain on the CPU)."""
    return tile_rows == 0 and not fast_math and patch is None


@functools.cache
def grid_verlet_kernel(dtype, directions: tuple[int, ...], uniform_rest: bool, has_pins: bool, plane: bool,
                       sphere: bool, batched: bool = True, tile_rows: int = 0, fast_math: bool = False,
                       max_registers: int | None = None, patch: tuple[int, ...] | None = None, column: int = 1):
    """Kernel: gravity and the springs of the enabled ``directions``, Verlet, then the plane and the sphere (CS184's
    order) where ``plane``/``sphere`` are set; over the masses of all copies, launched as :func:`launch_size` says
    (:func:`patch_launch_size` with ``patch``).

    ``batched``: several copies (a division per thread finds the copy); ``fast_math``: CUDA's approximate square
    roots and divisions (a few ulp in the float32 spring forces; no effect on the CPU or in float64);
    ``max_registers``: a cap on CUDA registers per thread (more threads resident per SM; the compiler's choice if
    None), see the register note above :func:`grid_step_kernel`; ``patch``: the patch layout (above), in place of
    ``tile_rows``; ``column``: masses a thread takes down its column in tiles (:func:`verlet_column_func`).
    """
    vec3 = vector_type(dtype)
    check_column(column, tile_rows, patch)
    mass_of = mass_of_thread_func(tile_rows, batched, column)
    adjoint = differentiated_layout(tile_rows, fast_math, patch)
    fast = reciprocal_root_springs(dtype, fast_math)
    verlet_mass = verlet_mass_func(dtype, directions, uniform_rest, has_pins, plane, sphere, patch is not None,
                                   not adjoint, fast)
    verlet_column = (verlet_column_func(dtype, directions, uniform_rest, has_pins, plane, sphere, fast, column)
                     if column > 1 else None)
    stage = patch_masses_func(dtype, patch, batched) if patch else None
    _, rows, per_thread = (*(patch or (1, 1)), 1)[:3]
    staged_w = patch_block(patch)[2] if patch else 0

    @wp.kernel(module="unique", module_options={"fast_math": fast_math, "enable_backward": adjoint},
               cuda_max_registers=max_registers)
    def grid_verlet(
        # Model:
        nw: int,
        nh: int,
        tiles_x: int,
        tiles_per_copy: int,
        rest_length: wp.array2d(dtype=dtype),
        rest_uniform: vec6(dtype),
        pinned: wp.array(dtype=wp.int32),
        ks: wp.array(dtype=dtype),
        damping: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        gravity: vec3,
        dt: dtype,
        # Colliders (unused where the scene has none):
        plane_point: vec3,
        plane_normal: vec3,
        plane_offset: dtype,
        plane_friction: wp.array(dtype=dtype),
        sphere_origin: vec3,
        sphere_radius: dtype,
        sphere_friction: wp.array(dtype=dtype),
        # State in (x twice: as vectors, and as rows of floats for the patch layout's staging):
        x_in: wp.array(dtype=vec3),
        x_rows: wp.array2d(dtype=dtype),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        if wp.static(patch is None):
            copy, px, py = mass_of(wp.tid(), nw, nh, tiles_x, tiles_per_copy)
            if wp.static(tile_rows != 0):  # only tiles overhang the grid; a row-major launch has one thread a mass
                if px >= nw or py >= nh:
                    return
            if wp.static(column > 1):
                verlet_column(x_in, copy * nw * nh + py * nw + px, px, py, nw, nh, copy, rest_length, rest_uniform,
                              pinned, ks, damping, mass, gravity, dt, plane_point, plane_normal, plane_offset,
                              plane_friction, sphere_origin, sphere_radius, sphere_friction, v_in, x_out, v_out)
            else:
                verlet_mass(x_in, copy * nw * nh + py * nw + px, nw, px, py, nw, nh, copy, rest_length,
                            rest_uniform, pinned, ks, damping, mass, gravity, dt, plane_point, plane_normal,
                            plane_offset, plane_friction, sphere_origin, sphere_radius, sphere_friction, v_in, x_out,
                            v_out)
        else:
            xs, copy, px, first_row, x0, y0 = stage(wp.tid(), nw, nh, tiles_x, tiles_per_copy, x_rows)
            # A while loop, which Warp does not unroll (see the one-pass step's masses per thread).
            m = int(0)
            while m < wp.static(per_thread):
                py = first_row + m * wp.static(rows // per_thread)
                if px < nw and py < nh:
                    verlet_mass(xs, (py - y0) * wp.static(staged_w) + px - x0, wp.static(staged_w), px, py, nw, nh,
                                copy, rest_length, rest_uniform, pinned, ks, damping, mass, gravity, dt,
                                plane_point, plane_normal, plane_offset, plane_friction, sphere_origin, sphere_radius,
                                sphere_friction, v_in, x_out, v_out)
                m += 1

    return grid_verlet


@functools.cache
def grid_provot_kernel(dtype, uniform_rest: bool, has_pins: bool, batched: bool = True, tile_rows: int = 0,
                       fast_math: bool = False, max_registers: int | None = None,
                       patch: tuple[int, ...] | None = None, v_in_place: bool = False,
                       split: bool = True, column: int = 1):
    """Kernel: Provot's constraint on every spring (enabled or not), each free mass moved by the mean correction.

    Arguments as for :func:`grid_verlet_kernel`; ``v_in_place``: launched with ``v_out`` the same array as
    ``v_in``, which it updates only where a mass is corrected; ``split``: the interior form where it applies (both
    :func:`provot_mass_func`; forward layouts only, the differentiated layout takes the edge form everywhere);
    ``column``: masses a thread takes down its column in tiles (:func:`provot_column_func`, which splits).
    """
    vec3 = vector_type(dtype)
    check_column(column, tile_rows, patch)
    mass_of = mass_of_thread_func(tile_rows, batched, column)
    provot_column = provot_column_func(dtype, uniform_rest, has_pins, v_in_place, column) if column > 1 else None
    # Never differentiated in place (a tape keeps each state).
    adjoint = differentiated_layout(tile_rows, fast_math, patch) and not v_in_place
    provot_mass = provot_mass_func(dtype, uniform_rest, has_pins, patch is not None, split and not adjoint,
                                   v_in_place)
    stage = patch_masses_func(dtype, patch, batched) if patch else None
    _, rows, per_thread = (*(patch or (1, 1)), 1)[:3]
    staged_w = patch_block(patch)[2] if patch else 0

    @wp.kernel(module="unique", module_options={"fast_math": fast_math, "enable_backward": adjoint},
               cuda_max_registers=max_registers)
    def grid_provot(
        # Model:
        nw: int,
        nh: int,
        tiles_x: int,
        tiles_per_copy: int,
        rest_length: wp.array2d(dtype=dtype),
        rest_uniform: vec6(dtype),
        pinned: wp.array(dtype=wp.int32),
        # State in (x as in grid_verlet):
        x_in: wp.array(dtype=vec3),
        x_rows: wp.array2d(dtype=dtype),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        if wp.static(patch is None):
            copy, px, py = mass_of(wp.tid(), nw, nh, tiles_x, tiles_per_copy)
            if wp.static(tile_rows != 0):  # only tiles overhang the grid; a row-major launch has one thread a mass
                if px >= nw or py >= nh:
                    return
            if wp.static(column > 1):
                provot_column(x_in, copy * nw * nh + py * nw + px, px, py, nw, nh, rest_length, rest_uniform, pinned,
                              v_in, x_out, v_out)
            else:
                provot_mass(x_in, copy * nw * nh + py * nw + px, nw, px, py, nw, nh, copy, rest_length,
                            rest_uniform, pinned, v_in, x_out, v_out)
        else:
            xs, copy, px, first_row, x0, y0 = stage(wp.tid(), nw, nh, tiles_x, tiles_per_copy, x_rows)
            m = int(0)
            while m < wp.static(per_thread):
                py = first_row + m * wp.static(rows // per_thread)
                if px < nw and py < nh:
                    provot_mass(xs, (py - y0) * wp.static(staged_w) + px - x0, wp.static(staged_w), px, py, nw, nh,
                                copy, rest_length, rest_uniform, pinned, v_in, x_out, v_out)
                m += 1

    return grid_provot


def step_block(region: tuple[int, ...]) -> tuple[int, int, int]:
    """``(block_dim, out_width, out_rows)`` of the one-pass step's blocks over ``region = (width, rows)`` masses, or
    ``(width, rows, per_thread)`` with each thread advancing ``per_thread`` masses of a column: the threads of a
    block and the masses each block writes.
    """
    width, rows, per_thread = (*region, 1)[:3]
    if width <= 2 * STEP_HALO or rows <= 2 * STEP_HALO:
        raise ValueError(f"a step region must be wider and taller than {2 * STEP_HALO} masses, got {region}")
    if per_thread < 1 or rows % per_thread:
        raise ValueError(f"a step region's rows ({rows}) must be a multiple of its masses per thread ({per_thread})")
    return width * rows // per_thread, width - 2 * STEP_HALO, rows - 2 * STEP_HALO


def step_launch_size(nw: int, nh: int, copies: int, region: tuple[int, ...]) -> tuple[int, int, int]:
    """``(threads, tiles_x, tiles_per_copy)`` of a one-pass step launch over ``copies`` grids."""
    block, out_w, out_h = step_block(region)
    return blocks_launch_size(nw, nh, copies, block, out_w, out_h)


# Register note: registers per thread as ptxas (CUDA 13.0, sm_90) allots them to the float32 fast-math kernels of a
# flat cloth without pins, one copy, uncapped: in tiles, the Verlet pass 48 and the Provot pass 48 (in place, as in
# the fused passes, or as a separate stage), 46 in its edge form everywhere; with two masses a thread down its
# column, 64 and 64; in the patch layout (32 x 8 masses) 48 and 64; the one-pass step 88 for 32 x 32 masses 4 a
# thread, 86 for 36 x 36 4 a thread and 80 for 32 x 16 one a thread. Before the Provot pass tested all springs
# first and reread the positions for the exact sums (kernels/grid_mass.py ``provot_mean_two_step_func``), ptxas
# kept the twelve neighbours live through both and the pass took 127 (80 in its edge form). An SM holds 65536
# registers and 2048 threads, so only 32 or fewer let every thread slot fill; at 48, 1280 threads an SM. Caps
# (``max_registers``, warpcloth.grid_passes.CUDA_MAX_REGISTERS: 64, 80, 96) made every layout slower when the
# Provot pass took 127 (docs/benchmarks.md, fifth session).


# How far the stencil reaches (bending springs: two masses). Provot at a mass needs its neighbours' new positions,
# and their new positions need their neighbours' old ones: a block writing a tile of masses updates a ring of
# STEP_HALO masses more around it and reads a ring of 2 * STEP_HALO.
STEP_HALO = STENCIL_REACH


@functools.cache
def grid_step_kernel(dtype, directions: tuple[int, ...], uniform_rest: bool, has_pins: bool, plane: bool,
                     sphere: bool, batched: bool = True, region: tuple[int, ...] = (32, 16), fast_math: bool = False,
                     max_registers: int | None = None):
    """Kernel: a whole step in one pass, :func:`grid_verlet_kernel` then :func:`grid_provot_kernel`, for scenes with
    no self-collision between them.

    Each CUDA block over ``region = (width, rows[, per_thread])`` masses (``width * rows / per_thread`` threads,
    :func:`step_block`, launched over :func:`step_launch_size` threads) stages the old positions of a
    (width + 4) x (rows + 4) patch in shared memory (:func:`stage_patch_func`; 16-byte loads for a width that is a
    multiple of 4), advances the (width x rows) masses inside it (a ring of two
    around the masses it writes, which the neighbouring blocks advance too: the price of one pass; each thread takes
    ``per_thread`` masses of its column, so a larger patch, and a thinner ring for the masses written, fits the
    same threads), shares their new positions and displacements, and applies Provot to the (width - 4) x (rows - 4)
    masses at its centre. A step then reads x and v and writes them once (48 bytes a mass in
    float32 against 96 for the two passes), the stencil's reads coming from shared memory instead of the cache.
    Every thread of a block must reach its barriers (the tile writes), so none returns early. On the CPU it needs
    ``wp.config.enable_cpu_blocks`` (the blocks' threads as fibers); the results are the two passes', bit for bit.
    """
    vec3 = vector_type(dtype)
    advance = advance_func(dtype, directions, uniform_rest, plane, sphere, True, split=True,
                           reciprocal_root=reciprocal_root_springs(dtype, fast_math))
    verlet_step = verlet_step_func(dtype, has_pins, advance, True, True)  # from the staged floats
    # Provot over the shared tile of new positions, read through Warp's indexing (a tile has no pointer).
    provot_step = provot_step_func(dtype, has_pins, provot_mean_func(dtype, uniform_rest, has_pins, split=True),
                                   False, False)
    block, out_w, out_h = step_block(region)
    width, rows, per_thread = (*region, 1)[:3]
    halo = STEP_HALO
    stage = stage_patch_func(dtype, block, out_w, out_h, 2 * halo, 2 * halo, batched)
    staged_w = out_w + 4 * halo

    @wp.kernel(module="unique", module_options={"fast_math": fast_math, "enable_backward": False},
               cuda_max_registers=max_registers)
    def grid_step(
        # Model:
        nw: int,
        nh: int,
        tiles_x: int,
        tiles_per_copy: int,
        rest_length: wp.array2d(dtype=dtype),
        rest_uniform: vec6(dtype),
        pinned: wp.array(dtype=wp.int32),
        ks: wp.array(dtype=dtype),
        damping: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        gravity: vec3,
        dt: dtype,
        # Colliders (unused where the scene has none):
        plane_point: vec3,
        plane_normal: vec3,
        plane_offset: dtype,
        plane_friction: wp.array(dtype=dtype),
        sphere_origin: vec3,
        sphere_radius: dtype,
        sphere_friction: wp.array(dtype=dtype),
        # State in (x_rows: x as rows of floats, which only the patch layout of the two passes reads):
        x_in: wp.array(dtype=vec3),
        x_rows: wp.array2d(dtype=dtype),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        # The old positions of the tile this block writes, four masses more on each side.
        xs, copy, tx, ty, lane, x0, y0 = stage(wp.tid(), nw, nh, tiles_x, tiles_per_copy, x_rows)
        base = copy * nw * nh
        # The corner of the region of masses the block advances, two masses around the tile it writes.
        ox = tx * wp.static(out_w) - wp.static(halo)
        oy = ty * wp.static(out_h) - wp.static(halo)

        # Advance the region's masses (from the staged positions; their own v from global memory), each thread
        # ``per_thread`` of them, one in each band of ``rows / per_thread`` rows; share x and v.
        new = wp.tile_empty(shape=(wp.static(width * rows),), dtype=vec3, storage="shared")
        new_v = wp.tile_empty(shape=(wp.static(width * rows),), dtype=vec3, storage="shared")
        band = lane // wp.static(width)
        lx = lane - band * wp.static(width)
        px = ox + lx
        # While loops, which Warp does not unroll: unrolled, the masses' steps overlap and a thread takes 125
        # registers for two masses and 222 for four (ptxas, sm_90), against 95 for one.
        m = int(0)
        while m < wp.static(per_thread):
            ly = band + m * wp.static(rows // per_thread)
            py = oy + ly
            x = vec3(dtype(0.0))
            v = vec3(dtype(0.0))
            if in_grid(px, py, nw, nh):
                x, v = verlet_step(xs, (py - y0) * wp.static(staged_w) + px - x0, wp.static(staged_w),
                                   base + py * nw + px, px, py, nw, nh, copy, rest_length, rest_uniform, pinned, ks,
                                   damping, mass, gravity, dt, plane_point, plane_normal, plane_offset,
                                   plane_friction, sphere_origin, sphere_radius, sphere_friction, v_in)
            new[ly * wp.static(width) + lx] = x
            new_v[ly * wp.static(width) + lx] = v
            m += 1

        # Provot on the masses at the centre, which see all their neighbours' new positions.
        if lx >= halo and lx < wp.static(width - halo):
            m = int(0)
            while m < wp.static(per_thread):
                ly = band + m * wp.static(rows // per_thread)
                py = oy + ly
                if in_grid(px, py, nw, nh) and ly >= halo and ly < wp.static(rows - halo):
                    k = ly * wp.static(width) + lx
                    x, delta = provot_step(new, k, wp.static(width), px, py, nw, nh, rest_length, rest_uniform,
                                           pinned)
                    x_out[base + py * nw + px] = x
                    v_out[base + py * nw + px] = new_v[k] + delta
                m += 1

    return grid_step
