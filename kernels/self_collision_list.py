"""Self-collision over a neighbour list built in parallel and kept over many steps (a CUDA forward option).

The CUDA stage of kernels/self_collision.py builds a hash grid every step, which at 1024 x 1024 costs most of the
step (the build clears 2 x 256^3 cell bounds and sorts every point). Here the hash grid is built only when the list
may have gone stale, and each mass lists the masses within ``radius = reach + skin`` of it at the build
(kernels/diff_self_collision.py's ``candidate_pairs_kernel`` with that radius). Two masses' displacements since the
build differ by at most the diagonal of the box that holds all the displacements, so while that diagonal stays
below the skin every pair within ``reach`` is listed (triangle inequality), whatever the cloth as a whole does (a
falling cloth moves every mass alike). A step finds the box (``displacement_box_kernel``: a block-wide reduction, then one atomic per block and bound), decides
(``stale_kernel``), rebuilds if stale (``wp.capture_if``: a conditional node in a CUDA graph), and pushes over the
lists (``listed_push_kernel``). A mass with more neighbours than its list holds queries the build's hash grid every
step instead, with the list's radius about its position at the build.

Each mass gathers its own pushes (no atomics): the pushes of the per-step hash grid, summed in another order.
"""


import functools

import warp as wp

from .self_collision import add_push_func, apply_pushes_func, grid_pushes_func
from .stencil import box_funcs, vector_type

BOX_BLOCK = 256  # threads of a block of displacement_box_kernel (one atomic per bound and block)


@functools.cache
def displacement_box_kernel(dtype):
    vec3 = vector_type(dtype)
    lower, upper = box_funcs(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def displacement_box(
        masses: int,
        x_built: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        box: wp.array(dtype=vec3),  # (2,): lower and upper bounds of the displacements, grown here
    ):
        # Launched over whole blocks: the surplus threads repeat mass 0, which moves no bound. Every thread reaches
        # the block-wide reductions.
        tid = wp.tid()
        k = wp.where(tid < masses, tid, 0)
        d = x_in[k] - x_built[k]  # NaN until the first build, which no bound takes: the box stays empty, stale
        t = wp.tile(d, preserve_type=True)  # a tile of vectors, not of their components
        lo = wp.tile_reduce(lower, t)
        hi = wp.tile_reduce(upper, t)
        if tid % wp.block_dim() == 0:
            wp.atomic_min(box, 0, wp.tile_extract(lo, 0))  # componentwise
            wp.atomic_max(box, 1, wp.tile_extract(hi, 0))

    return displacement_box


@functools.cache
def stale_kernel(dtype):
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def stale_list(skin: dtype, box: wp.array(dtype=vec3), stale: wp.array(dtype=wp.int32)):
        # An empty box (no finite displacement: before the first build) has a negative extent, infinite squared.
        extent = box[1] - box[0]
        if wp.dot(extent, extent) >= skin * skin:
            stale[0] = 1
        else:
            stale[0] = 0
        box[0] = vec3(dtype(wp.inf))
        box[1] = vec3(dtype(-wp.inf))

    return stale_list


@functools.cache
def listed_push_kernel(dtype, max_pairs: int):
    vec3 = vector_type(dtype)
    add_push = add_push_func(dtype)
    apply_pushes = apply_pushes_func(dtype)
    grid_pushes = grid_pushes_func(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def listed_push(
        n: int,
        grid: wp.uint64,
        thickness: dtype,
        inv_substeps: dtype,
        radius: dtype,
        x_query: wp.array(dtype=wp.vec3),  # float32 positions at the build (the grid's)
        pairs: wp.array2d(dtype=wp.int32),
        found: wp.array(dtype=wp.int32),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        p = x_in[tid]
        reach = dtype(2.0) * thickness
        total = vec3(dtype(0.0))
        count = int(0)
        listed = found[tid]  # 0 for a pinned mass (candidate_pairs lists none), which stays put
        if listed <= max_pairs:
            for k in range(listed):
                total, count = add_push(total, count, p, x_in[pairs[tid, k]], reach)
        else:  # more than the list holds: the build's cells, with the list's radius about the build's position
            total, count = grid_pushes(grid, x_query[tid], radius, n, tid, p, x_in, reach)
        x, v = apply_pushes(p, v_in[tid], total, count, inv_substeps)
        x_out[tid] = x
        v_out[tid] = v

    return listed_push
