"""The two passes' patch layout and the one-pass step's staging (kernels/grid_step.py): each CUDA block copies the
positions its stencil reads into shared memory.
"""


import functools

import warp as wp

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
def block_tile_func(block: int, batched: bool):
    """``tile_of(tid, tiles_x, tiles_per_copy) -> (copy, tx, ty, lane)``, all unsigned: the copy and the tile of a
    launch in blocks of ``block`` threads (``tiles_x`` tiles a row of tiles, ``tiles_per_copy`` a copy, as
    :func:`blocks_launch_size` counts them) that thread ``tid`` works on, and its lane in the block. In unsigned
    arithmetic (tid >= 0): a signed division by a run-time divisor costs about 30 instructions (SASS, sm_90), an
    unsigned one 15, and by a power of two such as ``block``, a shift."""

    @wp.func
    def tile_of(tid: int, tiles_x: int, tiles_per_copy: int):
        t = wp.uint32(tid)
        tile = t // wp.uint32(wp.static(block))
        lane = t - tile * wp.uint32(wp.static(block))
        copy = wp.uint32(0)
        if wp.static(batched):
            copy = tile // wp.uint32(tiles_per_copy)
            tile = tile - copy * wp.uint32(tiles_per_copy)
        ty = tile // wp.uint32(tiles_x)
        return copy, tile - ty * wp.uint32(tiles_x), ty, lane

    return tile_of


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
    tile_of = block_tile_func(block, batched)

    @wp.func
    def stage(tid: int, nw: int, nh: int, tiles_x: int, tiles_per_copy: int, x_rows: wp.array2d(dtype=dtype)):
        c, tile_x, tile_y, thread = tile_of(tid, tiles_x, tiles_per_copy)
        copy, tx, ty, lane = int(c), int(tile_x), int(tile_y), int(thread)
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
