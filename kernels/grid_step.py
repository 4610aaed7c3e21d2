"""The gather kernels of a regular cloth grid: a step in two passes over the masses (CUDA, differentiable solver).

Provot compares spring lengths at the new positions, so a mass's correction needs its neighbours' new positions.
Two passes do that through global memory: ``grid_verlet_kernel`` (gravity, springs, Verlet and, where the scene has
them and no self-collision comes between, the plane and sphere responses), then ``grid_provot_kernel``. Each pass
reads x and v once and writes them once; the neighbours' positions come from the cache (the stencil reaches two
rows either way). Against one kernel per stage this moves less than half the bytes; where the Provot pass updates v
in place (``v_in_place``, the fused passes of warpcloth/grid_passes.py) it reads and writes v only for the masses it
moves. What a scene does not need is not read:

- ``uniform_rest``: on a flat grid every spring of a direction has the same rest length, passed as six numbers
  instead of read per spring (a vertical CS184 cloth has a random z offset per mass, so its rest lengths differ and
  are read from the (6, N) array);
- ``has_pins``: a scene without pins reads no pin flags.

The springs are gathered per mass: each mass evaluates the (up to twelve) springs it touches, so every spring is
evaluated twice, once per end, without atomics (deterministic). Provot moves each free mass by the mean of its
springs' corrections (see kernels/provot.py for why the mean). The passes are bound by instruction issue and
latency rather than DRAM (docs/gpu.md), so the forward layouts count instructions: masses two or more inside every
edge take a form of the stencil without neighbour tests, the state is read and written through its pointers, and
the Provot pass tests every spring before it computes any correction (kernels/grid_mass.py). The differentiable
solver runs the row-major exact form of the same kernels, stage by stage, which is the only one compiled with an
adjoint. Written for batches: thread ``tid`` is mass ``tid % N`` of copy ``tid // N``, with material values per
copy.
"""


import functools

import warp as wp

from .collide import colliders_struct
from .grid_mass import reciprocal_root_springs, vec6
from .grid_thread import provot_mass_func, verlet_mass_func
from .stencil import vector_type

TILE = 256  # masses of a tile in the tiled layout: one CUDA block (launched with block_dim=TILE)


@functools.cache
def grid_launch_struct():
    """The grid and how a launch covers it, one kernel argument.

    Attributes:
        nw, nh: masses along the width and the height of one copy.
        tiles_x: tiles a row of tiles (0 in the row-major layout).
        tiles_per_copy: tiles a copy (0 in the row-major layout).
    """

    @wp.struct
    class GridLaunch:
        nw: int
        nh: int
        tiles_x: int
        tiles_per_copy: int

    return GridLaunch


def launch_size(nw: int, nh: int, copies: int, tile_rows: int) -> tuple[int, int, int]:
    """``(threads, tiles_x, tiles_per_copy)`` of a launch over ``copies`` grids in the layout ``tile_rows``
    (:func:`mass_of_thread_func`)."""
    if tile_rows == 0:
        return copies * nw * nh, 0, 0
    width = TILE // tile_rows
    tiles_x = -(-nw // width)
    tiles_per_copy = tiles_x * -(-nh // tile_rows)
    return copies * tiles_per_copy * TILE, tiles_x, tiles_per_copy


@functools.cache
def mass_of_thread_func(tile_rows: int, *, batched: bool):
    """``mass_of(tid, grid) -> (copy, px, py)``: which mass a thread updates.

    ``tile_rows == 0``: row-major, thread ``tid`` is mass ``tid``. Otherwise the threads of a CUDA block cover a tile
    of ``tile_rows`` rows of ``TILE / tile_rows`` masses, so that the rows above and below that the stencil reads are
    mostly the block's own (from L1) instead of other blocks' (from L2); a warp still reads 32 consecutive masses of
    one row. Threads of a tile that overhangs the grid get a px or py outside it. The tile arithmetic is unsigned
    (tid >= 0): a signed division by a run-time divisor costs twice the instructions of an unsigned one, and by a
    power of two such as ``TILE``, an unsigned division is a shift.
    """
    width = TILE // tile_rows if tile_rows else 1
    GridLaunch = grid_launch_struct()

    @wp.func
    def mass_of(tid: int, grid: GridLaunch):
        copy = int(0)
        if wp.static(tile_rows == 0):
            i = tid
            if wp.static(batched):
                copy = tid // (grid.nw * grid.nh)
                i = tid - copy * grid.nw * grid.nh
            return copy, i % grid.nw, i // grid.nw
        t = wp.uint32(tid)
        tile = t // wp.uint32(wp.static(TILE))
        lane = t - tile * wp.uint32(wp.static(TILE))
        c = wp.uint32(0)
        if wp.static(batched):
            c = tile // wp.uint32(grid.tiles_per_copy)
            tile = tile - c * wp.uint32(grid.tiles_per_copy)
        ty = tile // wp.uint32(grid.tiles_x)
        tx = tile - ty * wp.uint32(grid.tiles_x)
        row = ty * wp.uint32(wp.static(tile_rows)) + lane // wp.uint32(wp.static(width))
        return int(c), int(tx * wp.uint32(wp.static(width)) + lane % wp.uint32(wp.static(width))), int(row)

    return mass_of


def is_differentiated(tile_rows: int, fast_math: bool) -> bool:
    """Whether a pass in this layout is ever differentiated: only the row-major exact form is (the differentiable
    solver's), so the others compile no adjoint (which shortens their compile: docs/gpu.md) and split their stencil
    into the interior and the edges (``split`` in kernels/grid_mass.py; an adjoint of both forms would double the
    tape's code for no gain)."""
    return tile_rows == 0 and not fast_math


@functools.cache
def grid_verlet_kernel(dtype, directions: tuple[int, ...], *, uniform_rest: bool, has_pins: bool, plane: bool,
                       sphere: bool, batched: bool = True, tile_rows: int = 0, fast_math: bool = False):
    """Kernel: gravity and the springs of the enabled ``directions``, Verlet, then the plane and the sphere (CS184's
    order) where ``plane``/``sphere`` are set; over the masses of all copies, launched as :func:`launch_size` says.

    ``batched``: several copies (a division per thread finds the copy); ``tile_rows``: the layout
    (:func:`mass_of_thread_func`); ``fast_math``: CUDA's approximate square roots and divisions (a few ulp in the
    float32 spring forces; no effect on the CPU or in float64).
    """
    vec3 = vector_type(dtype)
    mass_of = mass_of_thread_func(tile_rows, batched=batched)
    adjoint = is_differentiated(tile_rows, fast_math)
    verlet_mass = verlet_mass_func(dtype, directions, uniform_rest=uniform_rest, has_pins=has_pins, plane=plane,
                                   sphere=sphere, split=not adjoint,
                                   reciprocal_root=reciprocal_root_springs(dtype, fast_math))

    @wp.kernel(module="unique", module_options={"fast_math": fast_math, "enable_backward": adjoint})
    def grid_verlet(
        # Model:
        grid: grid_launch_struct(),
        rest_length: wp.array2d(dtype=dtype),
        rest_uniform: vec6(dtype),
        pinned: wp.array(dtype=wp.int32),
        gravity: vec3,
        dt: dtype,
        colliders: colliders_struct(dtype),
        # Material, per copy:
        ks: wp.array(dtype=dtype),
        damping: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        plane_friction: wp.array(dtype=dtype),
        sphere_friction: wp.array(dtype=dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        copy, px, py = mass_of(wp.tid(), grid)
        if wp.static(tile_rows != 0):  # only tiles overhang the grid; a row-major launch has one thread a mass
            if px >= grid.nw or py >= grid.nh:
                return
        verlet_mass(x_in, copy * grid.nw * grid.nh + py * grid.nw + px, px, py, grid.nw, grid.nh, copy, rest_length,
                    rest_uniform, pinned, ks, damping, mass, gravity, dt, colliders, plane_friction, sphere_friction,
                    v_in, x_out, v_out)

    return grid_verlet


@functools.cache
def grid_provot_kernel(dtype, *, uniform_rest: bool, has_pins: bool, batched: bool = True, tile_rows: int = 0,
                       fast_math: bool = False, v_in_place: bool = False, sphere: bool = False):
    """Kernel: Provot's constraint on every spring (enabled or not), each free mass moved by the mean correction,
    then, with ``sphere``, onto the sphere if it is inside.

    Arguments as for :func:`grid_verlet_kernel`; ``v_in_place``: launched with ``v_out`` the same array as
    ``v_in``, which it updates only where a mass is corrected (never on a tape, which keeps each state).
    """
    vec3 = vector_type(dtype)
    mass_of = mass_of_thread_func(tile_rows, batched=batched)
    adjoint = is_differentiated(tile_rows, fast_math) and not v_in_place
    provot_mass = provot_mass_func(dtype, uniform_rest=uniform_rest, has_pins=has_pins, split=not adjoint,
                                   v_in_place=v_in_place, sphere=sphere)

    @wp.kernel(module="unique", module_options={"fast_math": fast_math, "enable_backward": adjoint})
    def grid_provot(
        # Model:
        grid: grid_launch_struct(),
        rest_length: wp.array2d(dtype=dtype),
        rest_uniform: vec6(dtype),
        pinned: wp.array(dtype=wp.int32),
        colliders: colliders_struct(dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        copy, px, py = mass_of(wp.tid(), grid)
        if wp.static(tile_rows != 0):
            if px >= grid.nw or py >= grid.nh:
                return
        provot_mass(x_in, copy * grid.nw * grid.nh + py * grid.nw + px, px, py, grid.nw, grid.nh, rest_length,
                    rest_uniform, pinned, colliders, v_in, x_out, v_out)

    return grid_provot
