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
of the stencil without neighbour tests (``split``), so that the compiler can issue the neighbours' loads together.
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
(``advance_func``, ``provot_mean_func``), so the one-pass step gives the two passes' result bit for bit. The
differentiable solver runs the two-pass kernels stage by stage (colliders in their own launches, see
warpcloth/solver.py), so that each stage's gradient can be checked alone. Written for batches: thread ``tid`` is
mass ``tid % N`` of copy ``tid // N``, with material values per copy.
"""


import functools
from typing import Any

import warp as wp

from .collide import colliders_func
from .integrate import KS_SCALES, hooke_func
from .provot import MAX_STRETCH, share_func
from .stencil import (DIRECTION_OFFSETS, STENCIL_REACH, in_grid, neighbour_test_func, pinned_func,
                      stencil_inside, vector_type)

vec6 = functools.cache(lambda dtype: wp.types.vector(6, dtype))

TILE = 256  # masses of a tile in the tiled layout: one CUDA block (launched with block_dim=TILE)


def launch_size(nw: int, nh: int, copies: int, tile_rows: int, column: int = 1) -> tuple[int, int, int]:
    """``(threads, tiles_x, tiles_per_copy)`` of a launch over ``copies`` grids in the layout ``tile_rows`` with
    ``column`` masses a thread (:func:`mass_of_thread_func`)."""
    if tile_rows == 0:
        return copies * nw * nh, 0, 0
    tiles_x = -(-nw // (TILE // tile_rows))
    tiles_per_copy = tiles_x * -(-nh // (tile_rows * column))
    return copies * tiles_per_copy * TILE, tiles_x, tiles_per_copy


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

    @wp.func
    def mass_of(tid: int, nw: int, nh: int, tiles_x: int, tiles_per_copy: int):
        copy = int(0)
        if wp.static(tile_rows == 0):
            i = tid
            if wp.static(batched):
                copy = tid // (nw * nh)
                i = tid - copy * nw * nh
            return copy, i % nw, i // nw
        # In unsigned arithmetic (tid >= 0): a signed division by a run-time divisor costs about 30 instructions
        # (SASS, sm_90), an unsigned one 15, and by the powers of two TILE and width, a shift.
        t = wp.uint32(tid)
        tile = t // wp.uint32(wp.static(TILE))
        lane = t - tile * wp.uint32(wp.static(TILE))
        if wp.static(batched):
            c = tile // wp.uint32(tiles_per_copy)
            tile = tile - c * wp.uint32(tiles_per_copy)
            copy = int(c)
        ty = tile // wp.uint32(tiles_x)
        tx = tile - ty * wp.uint32(tiles_x)
        band = ty * wp.uint32(wp.static(tile_rows)) + lane // wp.uint32(wp.static(width))
        return (copy, int(tx * wp.uint32(wp.static(width)) + lane % wp.uint32(wp.static(width))),
                int(band * wp.uint32(wp.static(column))))

    return mass_of


@functools.cache
def rest_length_func(dtype, uniform_rest: bool):
    """``rest(rest_length, rest_uniform, d, anchor)``: the rest length of the spring ``anchor`` holds in direction d."""

    @wp.func
    def rest(rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), d: int, anchor: int):
        if wp.static(uniform_rest):
            return rest_uniform[d]
        return rest_length[d, anchor]

    return rest


@functools.cache
def position_func(dtype, flat: bool, direct: bool = False):
    """``position(xs, j)``: the position ``j`` of ``xs``, an array or tile of vectors, or (``flat``) of their
    coordinates, three a position (a block's patch staged as floats, see :func:`grid_verlet_kernel`).

    ``direct``: ``xs`` is a contiguous array in memory, read through its pointer. Warp's array indexing wraps a
    negative index and multiplies by the array's run-time stride in 64 bits, about eight instructions a read; a
    pointer offset is one, and ptxas folds the neighbours' constant offsets into the loads (forward kernels only:
    a native read has no adjoint)."""
    vec3 = vector_type(dtype)

    @wp.func
    def coordinates(xs: Any, j: int):
        return vec3(xs[3 * j], xs[3 * j + 1], xs[3 * j + 2])

    @wp.func
    def vector(xs: Any, j: int):
        return xs[j]

    if direct:
        return direct_read_func(dtype)
    return coordinates if flat else vector


VOLATILE_READ = "const volatile auto* p = xs.data + j; return {p->c[0], p->c[1], p->c[2]};"


@functools.cache
def direct_read_func(dtype, again: bool = False):
    """``read(xs, j)``: ``xs[j]`` of a contiguous array of vectors, through its pointer (see :func:`position_func`).

    ``again``: a volatile read, which the compiler may neither merge with an earlier read of the same position nor
    move: for code that reads positions a second time on a rare path, so that the first reads' values need not be
    kept live until then (see :func:`provot_mean_two_step_func`)."""
    vec3 = vector_type(dtype)

    @wp.func_native("return xs.data[j];")
    def read(xs: wp.array(dtype=vec3), j: int) -> vec3: ...

    @wp.func_native(VOLATILE_READ)
    def read_again(xs: wp.array(dtype=vec3), j: int) -> vec3: ...

    return read_again if again else read


@functools.cache
def state_access_funcs(dtype, direct: bool):
    """``(read, write)``: ``read(xs, j)`` is ``xs[j]`` and ``write(xs, j, value)`` sets it, for the state's arrays of
    vectors; ``direct``: through the array's pointer (:func:`position_func`; forward kernels only)."""
    vec3 = vector_type(dtype)

    @wp.func
    def write(xs: wp.array(dtype=vec3), j: int, value: vec3):
        xs[j] = value

    @wp.func_native("xs.data[j] = value;")
    def write_direct(xs: wp.array(dtype=vec3), j: int, value: vec3): ...

    return position_func(dtype, False, direct), write_direct if direct else write


@functools.cache
def advance_func(dtype, directions: tuple[int, ...], uniform_rest: bool, plane: bool, sphere: bool,
                 flat: bool = False, split: bool = False, interior: bool = False, direct: bool = False,
                 reciprocal_root: bool = False):
    """``advance(xs, c, stride, xi, vi, px, py, nw, nh, i, copy, ...) -> (x, v)``: one free mass's step, gravity and
    the springs of ``directions``, Verlet, then the plane and the sphere where set.

    ``xs`` holds the positions, mass (px, py) at ``c`` and its rows ``stride`` apart: the state array in global
    memory (``c`` the mass's index, ``stride = nw``) or a block's tile of it in shared memory, of vectors or
    (``flat``) of their coordinates; ``i`` is the mass's index in one copy (rest lengths), ``copy`` its copy
    (material).

    ``interior``: for masses where ``stencil_inside`` holds, which need no test of their neighbours; ``split``: test
    that once per mass and take the ``interior`` form where it holds (the same sums in the same order, so the same
    result bit for bit; every layout but the differentiated one, :func:`differentiated_layout`). ``direct``: ``xs``
    is a global array read through its pointer (:func:`position_func`); ``reciprocal_root``: the springs in
    :func:`~warpcloth.kernels.integrate.hooke_func`'s reciprocal-root form (:func:`reciprocal_root_springs`).
    """
    vec3 = vector_type(dtype)
    if split:
        checked = advance_func(dtype, directions, uniform_rest, plane, sphere, flat, direct=direct,
                               reciprocal_root=reciprocal_root)
        inner = advance_func(dtype, directions, uniform_rest, plane, sphere, flat, interior=True, direct=direct,
                             reciprocal_root=reciprocal_root)

        @wp.func
        def advance_split(xs: Any, c: int, stride: int, xi: vec3, vi: vec3, px: int, py: int, nw: int, nh: int,
                          i: int, copy: int, rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype),
                          ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype),
                          gravity: vec3, dt: dtype, plane_point: vec3, plane_normal: vec3, plane_offset: dtype,
                          plane_friction: wp.array(dtype=dtype), sphere_origin: vec3, sphere_radius: dtype,
                          sphere_friction: wp.array(dtype=dtype)):
            if stencil_inside(px, py, nw, nh):
                return inner(xs, c, stride, xi, vi, px, py, nw, nh, i, copy, rest_length, rest_uniform, ks, damping,
                             mass, gravity, dt, plane_point, plane_normal, plane_offset, plane_friction,
                             sphere_origin, sphere_radius, sphere_friction)
            return checked(xs, c, stride, xi, vi, px, py, nw, nh, i, copy, rest_length, rest_uniform, ks, damping,
                           mass, gravity, dt, plane_point, plane_normal, plane_offset, plane_friction, sphere_origin,
                           sphere_radius, sphere_friction)

        return advance_split

    hooke = hooke_func(dtype, branch_free=interior, reciprocal_root=reciprocal_root)
    position = position_func(dtype, flat, direct)
    rest = rest_length_func(dtype, uniform_rest)
    resolve_colliders = colliders_func(dtype, plane, sphere)
    has_neighbour = neighbour_test_func(interior)

    @wp.func
    def advance(xs: Any, c: int, stride: int, xi: vec3, vi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                copy: int, rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), ks: wp.array(dtype=dtype),
                damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype), gravity: vec3, dt: dtype,
                plane_point: vec3, plane_normal: vec3, plane_offset: dtype, plane_friction: wp.array(dtype=dtype),
                sphere_origin: vec3, sphere_radius: dtype, sphere_friction: wp.array(dtype=dtype)):
        m = mass[copy]
        k = ks[copy]
        f = gravity * m
        for s in range(wp.static(len(directions))):
            d = wp.static(directions[s])
            dx = wp.static(DIRECTION_OFFSETS[directions[s]][0])
            dy = wp.static(DIRECTION_OFFSETS[directions[s]][1])
            kd = k * dtype(wp.static(KS_SCALES[directions[s]]))
            if has_neighbour(px + dx, py + dy, nw, nh):  # i anchors the spring towards (px+dx, py+dy)
                f += hooke(xi, position(xs, c + dy * stride + dx), rest(rest_length, rest_uniform, d, i), kd)
            if has_neighbour(px - dx, py - dy, nw, nh):  # i is the far end of the spring anchored at (px-dx, py-dy)
                f += hooke(xi, position(xs, c - dy * stride - dx), rest(rest_length, rest_uniform, d, i - dy * nw - dx),
                           kd)
        # Sum the small terms first: they are far below the scale of x (kernels/integrate.py).
        v = (dtype(1.0) - damping[copy]) * vi + f * (dt * dt / m)
        x = xi + v
        if wp.static(plane or sphere):
            x, v = resolve_colliders(x, v, xi, copy, plane_point, plane_normal, plane_offset, plane_friction,
                                     sphere_origin, sphere_radius, sphere_friction)
        return x, v

    return advance


@functools.cache
def spring_correction_func(dtype, has_pins: bool):
    """``correction(e, limit, pinned, j) -> (delta, 1)`` for a spring from a free mass to mass j along ``e`` longer
    than ``limit``: the mass's share of bringing it back to ``limit`` (all of it if j is pinned, else half);
    ``(0, 0)`` for one that is not."""
    vec3 = vector_type(dtype)
    share_of = share_func(dtype)
    is_pinned = pinned_func(has_pins)

    @wp.func
    def correction(e: vec3, limit: dtype, pinned: wp.array(dtype=wp.int32), j: int):
        # Most springs are not over-stretched: rule them out without a square root (0.99: a rounding margin, the
        # exact test follows).
        if wp.dot(e, e) > dtype(0.99) * limit * limit:
            length = wp.length(e)
            if length > limit:
                return e * (share_of(is_pinned(pinned, j)) * (length - limit) / length), 1
        return vec3(dtype(0.0)), 0

    return correction


@functools.cache
def provot_mean_func(dtype, uniform_rest: bool, has_pins: bool, flat: bool = False, split: bool = False,
                     interior: bool = False, direct: bool = False):
    """``provot_mean(xs, c, stride, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned) -> delta``: the mean
    correction of a free mass's over-stretched springs (zero if none), positions read, and ``split`` and
    ``interior`` meant, as in :func:`advance_func`."""
    vec3 = vector_type(dtype)
    if split:
        checked = provot_mean_two_step_func(dtype, uniform_rest, has_pins, flat, direct, interior=False)
        inner = provot_mean_two_step_func(dtype, uniform_rest, has_pins, flat, direct, interior=True)

        @wp.func
        def provot_mean_split(xs: Any, c: int, stride: int, xi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                              rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype),
                              pinned: wp.array(dtype=wp.int32)):
            if stencil_inside(px, py, nw, nh):
                return inner(xs, c, stride, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
            return checked(xs, c, stride, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)

        return provot_mean_split

    position = position_func(dtype, flat, direct)
    has_neighbour = neighbour_test_func(interior)
    correction = spring_correction_func(dtype, has_pins)
    rest = rest_length_func(dtype, uniform_rest)

    @wp.func
    def provot_mean(xs: Any, c: int, stride: int, xi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                    rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32)):
        total = vec3(dtype(0.0))
        count = int(0)
        for d in range(wp.static(len(DIRECTION_OFFSETS))):
            dx = wp.static(DIRECTION_OFFSETS[d][0])
            dy = wp.static(DIRECTION_OFFSETS[d][1])
            for sign in range(2):
                s = 1 - 2 * sign  # +1: i anchors the spring; -1: i is its far end
                if has_neighbour(px + s * dx, py + s * dy, nw, nh):
                    j = i + s * (dy * nw + dx)
                    anchor = i
                    if s < 0:
                        anchor = j
                    e = position(xs, c + s * (dy * stride + dx)) - xi
                    delta, n = correction(e, dtype(MAX_STRETCH) * rest(rest_length, rest_uniform, d, anchor), pinned,
                                          j)
                    total += delta
                    count += n
        if count > 0:
            return total / dtype(count)
        return total

    return provot_mean


# (dx, dy) of the six directions, for a loop over them at run time.
DIRECTION_DX = wp.constant(wp.types.vector(6, wp.int32)(*(d[0] for d in DIRECTION_OFFSETS)))
DIRECTION_DY = wp.constant(wp.types.vector(6, wp.int32)(*(d[1] for d in DIRECTION_OFFSETS)))


@functools.cache
def provot_mean_two_step_func(dtype, uniform_rest: bool, has_pins: bool, flat: bool, direct: bool, interior: bool):
    """The ``split`` layouts' forms of :func:`provot_mean_func` (``interior``: for a mass with every neighbour in
    the grid; else for any mass): the edge form's result bit for bit, in two steps.

    First a test of every spring against a bound just below the edge form's first test, as a running maximum:
    most masses have no spring near its limit, and for them the result is zero. Only a mass with one goes on to
    the edge form's sums, in a loop over the springs that reads the positions again (from the cache, through a
    volatile read where ``direct``). Where the second step shared the first's reads, ptxas kept all twelve
    positions live through both, 123-128 registers a thread (sm_90), or 78-80 with the edge form for the masses
    near the edges, which sets the whole kernel's count; the two steps take 40 (the Verlet pass 48)."""
    vec3 = vector_type(dtype)
    position = position_func(dtype, flat, direct)
    reread = direct_read_func(dtype, again=True) if direct else position
    has_neighbour = neighbour_test_func(interior)
    correction = spring_correction_func(dtype, has_pins)
    rest = rest_length_func(dtype, uniform_rest)
    # The edge form's first test (squared length > 0.99 * limit^2), with a margin of 1% for the different rounding:
    # every spring that the edge form could correct passes it.
    near = dtype(0.98 * MAX_STRETCH * MAX_STRETCH)

    @wp.func
    def edge_form_sums(xs: Any, c: int, stride: int, xi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                       rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype),
                       pinned: wp.array(dtype=wp.int32)):
        # provot_mean_func's arithmetic, in its order (directions, then the anchor before the far end).
        total = vec3(dtype(0.0))
        count = int(0)
        k = int(0)
        while k < 12:
            d = k // 2
            s = 1 - 2 * (k - 2 * d)
            dx = DIRECTION_DX[d]
            dy = DIRECTION_DY[d]
            if has_neighbour(px + s * dx, py + s * dy, nw, nh):
                j = i + s * (dy * nw + dx)
                anchor = i
                if s < 0:
                    anchor = j
                e = reread(xs, c + s * (dy * stride + dx)) - xi
                delta, n = correction(e, dtype(MAX_STRETCH) * rest(rest_length, rest_uniform, d, anchor), pinned, j)
                total += delta
                count += n
            k += 1
        if count > 0:
            return total / dtype(count)
        return total

    @wp.func
    def provot_mean_two_step(xs: Any, c: int, stride: int, xi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                             rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype),
                             pinned: wp.array(dtype=wp.int32)):
        if wp.static(not interior):
            # Masses near the edges, a few in a large grid: the second step alone, which needs the fewest registers.
            return edge_form_sums(xs, c, stride, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
        # How far the nearest spring is past the first step's bound (> 0: it may be over-stretched).
        worst = dtype(-1.0)
        for d in range(wp.static(len(DIRECTION_OFFSETS))):
            dx = wp.static(DIRECTION_OFFSETS[d][0])
            dy = wp.static(DIRECTION_OFFSETS[d][1])
            for sign in range(2):
                s = 1 - 2 * sign
                if has_neighbour(px + s * dx, py + s * dy, nw, nh):
                    anchor = i
                    if s < 0:
                        anchor = i + s * (dy * nw + dx)
                    r = rest(rest_length, rest_uniform, d, anchor)
                    e = position(xs, c + s * (dy * stride + dx)) - xi
                    worst = wp.max(worst, wp.dot(e, e) - near * r * r)
        if worst > dtype(0.0):
            return edge_form_sums(xs, c, stride, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
        return vec3(dtype(0.0))

    return provot_mean_two_step


# The patch layout (``patch=(width, rows[, per_thread])``): each CUDA block updates ``width x rows`` masses and first
# copies the positions their stencil reads into shared memory, ``rows + 2 * PATCH_PAD_Y`` rows of
# ``width + 2 * PATCH_PAD_X`` masses, as floats in one coalesced tile load (16-byte loads where the patch lies inside
# the grid: its left edge on a multiple of four masses, so the pad is four masses across where the stencil needs
# two). The stencil's thirteen positions then come from shared memory instead of the L1 cache, whose requests for a
# warp's 12-byte vectors span three or four lines each. The arithmetic is the same funcs', so the results are the
# row-major passes' bit for bit.
PATCH_PAD_X = 4
PATCH_PAD_Y = 2


def patch_block(patch: tuple[int, ...]) -> tuple[int, int, int]:
    """``(block_dim, staged_rows, staged_width)`` of the patch layout's blocks over ``patch`` masses."""
    width, rows, per_thread = (*patch, 1)[:3]
    if width % 4 or width < 4:
        raise ValueError(f"a patch's width must be a multiple of 4 masses (aligned loads), got {patch}")
    if per_thread < 1 or rows % per_thread:
        raise ValueError(f"a patch's rows ({rows}) must be a multiple of its masses per thread ({per_thread})")
    return width * rows // per_thread, rows + 2 * PATCH_PAD_Y, width + 2 * PATCH_PAD_X


def blocks_launch_size(nw: int, nh: int, copies: int, block: int, out_w: int, out_h: int) -> tuple[int, int, int]:
    """``(threads, tiles_x, tiles_per_copy)`` of a launch whose blocks of ``block`` threads write ``out_w x out_h``
    masses each, over ``copies`` grids."""
    tiles_x = -(-nw // out_w)
    tiles_per_copy = tiles_x * -(-nh // out_h)
    return copies * tiles_per_copy * block, tiles_x, tiles_per_copy


def patch_launch_size(nw: int, nh: int, copies: int, patch: tuple[int, ...]) -> tuple[int, int, int]:
    """``(threads, tiles_x, tiles_per_copy)`` of a launch in the patch layout."""
    return blocks_launch_size(nw, nh, copies, patch_block(patch)[0], patch[0], patch[1])


@functools.cache
def stage_patch_func(dtype, block: int, out_w: int, out_h: int, pad_x: int, pad_y: int, batched: bool):
    """``stage(tid, nw, nh, tiles_x, tiles_per_copy, x_rows) -> (xs, copy, tx, ty, lane, x0, y0)``: the old
    positions around a block's tile of ``out_w x out_h`` masses, ``pad_x`` and ``pad_y`` more on each side, in
    shared memory as floats (``xs``, three a mass, rows ``out_w + 2 * pad_x`` masses apart); the block's copy and
    tile, the thread's lane in it, and the patch's corner in grid coordinates.

    ``x_rows`` is the state's positions as (copies * nh, 3 * nw) floats. The load is 16-byte wide where the patch
    lies inside the grid and its corner's column is a multiple of 4 (``out_w`` and ``pad_x`` multiples of 4). Every
    thread of the block must call it (the load ends in a barrier)."""
    staged_rows, staged_w = out_h + 2 * pad_y, out_w + 2 * pad_x

    @wp.func
    def stage(tid: int, nw: int, nh: int, tiles_x: int, tiles_per_copy: int, x_rows: wp.array2d(dtype=dtype)):
        tile = tid // wp.static(block)
        lane = tid - tile * wp.static(block)
        copy = int(0)
        if wp.static(batched):
            copy = tile // tiles_per_copy
            tile = tile - copy * tiles_per_copy
        ty = tile // tiles_x
        tx = tile - ty * tiles_x
        # Clamped at the grid's first row and column: the patch is as wide as the stencil needs beyond the tile on
        # both sides, so there it covers what the stencil reads, and a tile load reads nothing before its offset.
        x0 = wp.max(tx * wp.static(out_w) - wp.static(pad_x), 0)
        y0 = wp.max(ty * wp.static(out_h) - wp.static(pad_y), 0)
        # Rows past a copy's last read the next copy's (or zeros past the array's end): the stencil never reads them.
        staged = wp.tile_load(x_rows, shape=(wp.static(staged_rows), wp.static(3 * staged_w)),
                              offset=(copy * nh + y0, 3 * x0), storage="shared")
        xs = wp.tile_reshape(staged, shape=(wp.static(staged_rows * 3 * staged_w),))
        return xs, copy, tx, ty, lane, x0, y0

    return stage


@functools.cache
def patch_masses_func(dtype, patch: tuple[int, ...], batched: bool):
    """``stage(tid, nw, nh, tiles_x, tiles_per_copy, x_rows) -> (xs, copy, px, py, x0, y0)``: a block's patch of
    positions in the two passes' patch layout (:func:`stage_patch_func`), its copy, the grid column and first row of
    the thread's masses (the others ``rows / per_thread`` apart) and the patch's corner."""
    block = patch_block(patch)[0]
    width, rows = patch[0], patch[1]
    stage_patch = stage_patch_func(dtype, block, width, rows, PATCH_PAD_X, PATCH_PAD_Y, batched)

    @wp.func
    def stage(tid: int, nw: int, nh: int, tiles_x: int, tiles_per_copy: int, x_rows: wp.array2d(dtype=dtype)):
        xs, copy, tx, ty, lane, x0, y0 = stage_patch(tid, nw, nh, tiles_x, tiles_per_copy, x_rows)
        band = lane // wp.static(width)  # the thread's first row in the tile; its column is the same for each mass
        return xs, copy, tx * wp.static(width) + lane - band * wp.static(width), ty * wp.static(rows) + band, x0, y0

    return stage


@functools.cache
def verlet_mass_func(dtype, directions: tuple[int, ...], uniform_rest: bool, has_pins: bool, plane: bool,
                     sphere: bool, flat: bool, split: bool, reciprocal_root: bool = False):
    """``verlet_mass(xs, c, stride, px, py, nw, nh, copy, ...)``: the Verlet pass at mass (px, py) of ``copy``, its
    position read from ``xs`` at ``c`` (as :func:`advance_func` reads them, ``split`` as it says); writes its x and
    v."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    # The forward layouts' global arrays are read through their pointers (:func:`position_func`).
    direct = split and not flat
    position = position_func(dtype, flat, direct)
    advance = advance_func(dtype, directions, uniform_rest, plane, sphere, flat, split, direct=direct,
                           reciprocal_root=reciprocal_root)
    read, write = state_access_funcs(dtype, split)

    @wp.func
    def verlet_mass(xs: Any, c: int, stride: int, px: int, py: int, nw: int, nh: int, copy: int,
                    rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                    ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype),
                    gravity: vec3, dt: dtype, plane_point: vec3, plane_normal: vec3, plane_offset: dtype,
                    plane_friction: wp.array(dtype=dtype), sphere_origin: vec3, sphere_radius: dtype,
                    sphere_friction: wp.array(dtype=dtype), v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3),
                    v_out: wp.array(dtype=vec3)):
        i = py * nw + px
        m_index = copy * nw * nh + i
        xi = position(xs, c)
        if is_pinned(pinned, i) != 0:
            write(x_out, m_index, xi)
            write(v_out, m_index, vec3(dtype(0.0)))
            return
        x, v = advance(xs, c, stride, xi, read(v_in, m_index), px, py, nw, nh, i, copy, rest_length, rest_uniform,
                       ks, damping, mass, gravity, dt, plane_point, plane_normal, plane_offset, plane_friction,
                       sphere_origin, sphere_radius, sphere_friction)
        write(x_out, m_index, x)
        write(v_out, m_index, v)

    return verlet_mass


@functools.cache
def provot_mass_func(dtype, uniform_rest: bool, has_pins: bool, flat: bool, split: bool, v_in_place: bool = False):
    """``provot_mass(xs, c, stride, px, py, nw, nh, copy, rest_length, rest_uniform, pinned, v_in, x_out, v_out)``:
    the Provot pass at mass (px, py) of ``copy``, positions read (and ``split``) as in :func:`verlet_mass_func`.

    ``v_in_place``: ``v_out`` is ``v_in``, and only a corrected mass's v is read and written (a mass's v is its own:
    no neighbour reads it); most masses need no correction, so the pass mostly moves x alone."""
    is_pinned = pinned_func(has_pins)
    direct = split and not flat  # as in verlet_mass_func
    position = position_func(dtype, flat, direct)
    provot_mean = provot_mean_func(dtype, uniform_rest, has_pins, flat, split, direct=direct)
    read, write = state_access_funcs(dtype, split)
    vec3 = vector_type(dtype)

    @wp.func
    def provot_mass(xs: Any, c: int, stride: int, px: int, py: int, nw: int, nh: int, copy: int,
                    rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                    v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3)):
        i = py * nw + px
        m_index = copy * nw * nh + i
        xi = position(xs, c)
        if wp.static(v_in_place):
            if is_pinned(pinned, i) == 0:
                delta = provot_mean(xs, c, stride, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
                xi = xi + delta
                if delta[0] != dtype(0.0) or delta[1] != dtype(0.0) or delta[2] != dtype(0.0):
                    write(v_out, m_index, read(v_out, m_index) + delta)
            write(x_out, m_index, xi)
            return
        vi = read(v_in, m_index)
        if is_pinned(pinned, i) == 0:
            delta = provot_mean(xs, c, stride, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
            xi = xi + delta
            vi = vi + delta
        write(x_out, m_index, xi)
        write(v_out, m_index, vi)

    return provot_mass


@functools.cache
def verlet_step_func(dtype, has_pins: bool, advance):
    """``step(xs, c, px, py, nw, nh, copy, ...) -> (x, v)``: the Verlet pass's result at mass (px, py) of ``copy``,
    state index ``c``, with ``advance`` (an :func:`advance_func` over the state's arrays, read directly)."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    read = direct_read_func(dtype)

    @wp.func
    def step(xs: wp.array(dtype=vec3), c: int, px: int, py: int, nw: int, nh: int, copy: int,
             rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
             ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype), gravity: vec3,
             dt: dtype, plane_point: vec3, plane_normal: vec3, plane_offset: dtype,
             plane_friction: wp.array(dtype=dtype), sphere_origin: vec3, sphere_radius: dtype,
             sphere_friction: wp.array(dtype=dtype), v_in: wp.array(dtype=vec3)):
        i = py * nw + px
        xi = read(xs, c)
        if is_pinned(pinned, i) != 0:
            return xi, vec3(dtype(0.0))
        return advance(xs, c, nw, xi, read(v_in, c), px, py, nw, nh, i, copy, rest_length, rest_uniform, ks, damping,
                       mass, gravity, dt, plane_point, plane_normal, plane_offset, plane_friction, sphere_origin,
                       sphere_radius, sphere_friction)

    return step


@functools.cache
def verlet_column_func(dtype, directions: tuple[int, ...], uniform_rest: bool, has_pins: bool, plane: bool,
                       sphere: bool, reciprocal_root: bool, column: int):
    """``verlet_column(xs, c, px, py, nw, nh, copy, ...)``: the Verlet pass at the ``column`` masses (px, py),
    (px, py + 1), ... of ``copy`` that are in the grid, the first at state index ``c``, the state's arrays read and
    written directly (forward layouts in tiles, :func:`mass_of_thread_func`).

    All of them are advanced before any is written, and where every one has all its neighbours in the grid they
    take the interior form together: with no write and no branch between them, the compiler reads once each
    position their stencils share (18 positions for two masses, against 13 for one), and the thread's index
    arithmetic is shared too. The arithmetic is :func:`advance_func`'s, so the result is the one-mass layouts' bit
    for bit."""
    vec3 = vector_type(dtype)
    rows = wp.types.matrix(shape=(column, 3), dtype=dtype)
    write = state_access_funcs(dtype, True)[1]
    edge, inner = (verlet_step_func(dtype, has_pins, advance_func(dtype, directions, uniform_rest, plane, sphere,
                                                                  interior=interior, direct=True,
                                                                  reciprocal_root=reciprocal_root))
                   for interior in (False, True))

    @wp.func
    def verlet_column(xs: wp.array(dtype=vec3), c: int, px: int, py: int, nw: int, nh: int, copy: int,
                      rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                      ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype),
                      gravity: vec3, dt: dtype, plane_point: vec3, plane_normal: vec3, plane_offset: dtype,
                      plane_friction: wp.array(dtype=dtype), sphere_origin: vec3, sphere_radius: dtype,
                      sphere_friction: wp.array(dtype=dtype), v_in: wp.array(dtype=vec3),
                      x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3)):
        x_new = rows()
        v_new = rows()
        if stencil_inside(px, py, nw, nh) and stencil_inside(px, py + wp.static(column - 1), nw, nh):
            for m in range(wp.static(column)):
                x, v = inner(xs, c + m * nw, px, py + m, nw, nh, copy, rest_length, rest_uniform, pinned, ks, damping,
                             mass, gravity, dt, plane_point, plane_normal, plane_offset, plane_friction,
                             sphere_origin, sphere_radius, sphere_friction, v_in)
                x_new[m] = x
                v_new[m] = v
        else:
            for m in range(wp.static(column)):
                if py + m < nh:
                    x, v = edge(xs, c + m * nw, px, py + m, nw, nh, copy, rest_length, rest_uniform, pinned, ks,
                                damping, mass, gravity, dt, plane_point, plane_normal, plane_offset, plane_friction,
                                sphere_origin, sphere_radius, sphere_friction, v_in)
                    x_new[m] = x
                    v_new[m] = v
        for m in range(wp.static(column)):
            if py + m < nh:
                write(x_out, c + m * nw, x_new[m])
                write(v_out, c + m * nw, v_new[m])

    return verlet_column


@functools.cache
def provot_step_func(dtype, has_pins: bool, provot_mean):
    """``step(xs, c, px, py, nw, nh, rest_length, rest_uniform, pinned) -> (x, delta, free)``: the Provot pass's
    position at mass (px, py), state index ``c``, with ``provot_mean`` (a :func:`provot_mean_func` form over the
    state's array, read directly), its correction and whether it is free (1) or pinned (0)."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    read = direct_read_func(dtype)

    @wp.func
    def step(xs: wp.array(dtype=vec3), c: int, px: int, py: int, nw: int, nh: int,
             rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32)):
        i = py * nw + px
        xi = read(xs, c)
        if is_pinned(pinned, i) != 0:
            return xi, vec3(dtype(0.0)), 0
        delta = provot_mean(xs, c, nw, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
        return xi + delta, delta, 1

    return step


@functools.cache
def provot_column_func(dtype, uniform_rest: bool, has_pins: bool, v_in_place: bool, column: int):
    """``provot_column(xs, c, px, py, nw, nh, copy, rest_length, rest_uniform, pinned, v_in, x_out, v_out)``: the
    Provot pass at a thread's ``column`` masses, as :func:`verlet_column_func` takes them (the interior form
    together where it applies, every result before any write), with :func:`provot_mass_func`'s arithmetic and
    ``v_in_place``."""
    vec3 = vector_type(dtype)
    rows = wp.types.matrix(shape=(column, 3), dtype=dtype)
    flags = wp.types.vector(column, wp.int32)
    read, write = state_access_funcs(dtype, True)
    edge, inner = (provot_step_func(dtype, has_pins, provot_mean_two_step_func(dtype, uniform_rest, has_pins, False,
                                                                               True, interior=interior))
                   for interior in (False, True))

    @wp.func
    def provot_column(xs: wp.array(dtype=vec3), c: int, px: int, py: int, nw: int, nh: int, copy: int,
                      rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32),
                      v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3)):
        x_new = rows()
        delta = rows()
        free = flags()
        if stencil_inside(px, py, nw, nh) and stencil_inside(px, py + wp.static(column - 1), nw, nh):
            for m in range(wp.static(column)):
                x, d, f = inner(xs, c + m * nw, px, py + m, nw, nh, rest_length, rest_uniform, pinned)
                x_new[m] = x
                delta[m] = d
                free[m] = f
        else:
            for m in range(wp.static(column)):
                if py + m < nh:
                    x, d, f = edge(xs, c + m * nw, px, py + m, nw, nh, rest_length, rest_uniform, pinned)
                    x_new[m] = x
                    delta[m] = d
                    free[m] = f
        for m in range(wp.static(column)):
            if py + m < nh:
                j = c + m * nw
                write(x_out, j, x_new[m])
                d = delta[m]
                if wp.static(v_in_place):
                    if d[0] != dtype(0.0) or d[1] != dtype(0.0) or d[2] != dtype(0.0):
                        write(v_out, j, read(v_out, j) + d)
                else:
                    vi = read(v_in, j)
                    if free[m] != 0:
                        vi = vi + d
                    write(v_out, j, vi)

    return provot_column


def reciprocal_root_springs(dtype, fast_math: bool) -> bool:
    """Whether a forward kernel takes the reciprocal-root form of the spring force (kernels/integrate.py
    ``hooke_func``): in float32 with fast math, whose trajectories differ from the exact ones by rounding anyway.
    Float64 keeps the exact form, so that CUDA and the CPU agree to its rounding."""
    return fast_math and dtype == wp.float32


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
    verlet_column = verlet_column_func(dtype, directions, uniform_rest, has_pins, plane, sphere, fast, column)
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
    provot_column = provot_column_func(dtype, uniform_rest, has_pins, v_in_place, column)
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
                provot_column(x_in, copy * nw * nh + py * nw + px, px, py, nw, nh, copy, rest_length, rest_uniform,
                              pinned, v_in, x_out, v_out)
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
# flat cloth without pins, uncapped, with the interior form of the stencil: the Verlet pass 40 (in tiles or
# patches); the Provot pass 127 in place (fused passes), 78 in its edge form everywhere, and 127-128 in the patch
# layout; the one-pass step 128 for 32 x 32 and 36 x 36 masses 4 a thread and for 32 x 16 one a thread. The
# interior form lets ptxas hoist all twelve neighbours' loads, and the Provot pass keeps them: before it, the
# Provot pass took 80 and the one-pass step 94-125. An SM holds 65536 registers and 2048 threads, so only 32 or
# fewer let every thread slot fill: the Provot pass runs 512 threads an SM. Still, on the H100 its edge form (78)
# was no faster, and caps (``max_registers``, warpcloth.grid_passes.CUDA_MAX_REGISTERS: 64, 80, 96) made every
# layout slower (docs/benchmarks.md, fifth session).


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
    is_pinned = pinned_func(has_pins)
    position = position_func(dtype, True)
    advance = advance_func(dtype, directions, uniform_rest, plane, sphere, True, split=True,
                           reciprocal_root=reciprocal_root_springs(dtype, fast_math))
    provot_mean = provot_mean_func(dtype, uniform_rest, has_pins, split=True)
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
            i = py * nw + px
            x = vec3(dtype(0.0))
            v = vec3(dtype(0.0))
            if in_grid(px, py, nw, nh):
                c = (py - y0) * wp.static(staged_w) + px - x0
                x = position(xs, c)
                if is_pinned(pinned, i) == 0:
                    x, v = advance(xs, c, wp.static(staged_w), x, v_in[base + i], px, py, nw, nh, i, copy,
                                   rest_length, rest_uniform, ks, damping, mass, gravity, dt, plane_point,
                                   plane_normal, plane_offset, plane_friction, sphere_origin, sphere_radius,
                                   sphere_friction)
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
                    i = py * nw + px
                    k = ly * wp.static(width) + lx
                    x = new[k]
                    v = new_v[k]
                    if is_pinned(pinned, i) == 0:
                        delta = provot_mean(new, k, wp.static(width), x, px, py, nw, nh, i, rest_length,
                                            rest_uniform, pinned)
                        x = x + delta
                        v = v + delta
                    x_out[base + i] = x
                    v_out[base + i] = v
                m += 1

    return grid_step
