"""Self-collision in two passes for the differentiable path: candidate pairs, then pushes over the listed pairs.

``candidate_pairs_kernel`` queries the hash grid and lists, per mass, the other masses of its copy within a radius
(the reach, ``2 * thickness``, where warpcloth/diff/self_collision_pairs.py launches it), in the grid's query
order, coincident masses included (they push each other once they part). It runs outside the tape: the neighbour
search is not differentiated. ``pair_push_kernel`` then applies the pushes of kernels/self_collision.py over the
listed pairs; the tape differentiates it, with the pair set held fixed. Over a hash grid of the same size the pairs
come in ``self_collision_kernel``'s query order, so the pushes are bitwise the same as its.

Each list holds at most ``max_pairs`` entries; ``found`` keeps the full count, so a caller sees an overflow and can
rebuild with longer lists. The push loop has the static bound ``max_pairs`` (unrolled): its accumulators then need
no loop-carried adjoint (the module's ``max_unroll`` is raised to ``max_pairs`` so that long lists are unrolled
too).
"""


import functools

import warp as wp

from .self_collision import add_push_func, apply_pushes_func
from .stencil import vector_type


@functools.cache
def candidate_pairs_kernel(dtype, max_pairs: int):
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def candidate_pairs(
        # Model:
        n: int,
        grid: wp.uint64,
        pinned: wp.array(dtype=wp.int32),
        radius: dtype,
        # State in:
        x_query: wp.array(dtype=wp.vec3),  # float32 copy of x_in the grid was built from
        x_in: wp.array(dtype=vec3),
        # Out:
        pairs: wp.array2d(dtype=wp.int32),  # (copies * N, max_pairs): the first neighbours found
        found: wp.array(dtype=wp.int32),  # (copies * N,): all neighbours found, may exceed max_pairs
        most_found: wp.array(dtype=wp.int32),  # (1,): the largest entry of found
    ):
        tid = wp.tid()
        copy = tid // n
        p = x_in[tid]
        count = int(0)
        if pinned[tid - copy * n] == 0:  # pushes never move a pinned mass
            # Same query as self_collision_kernel's, so the pairs come in the same order.
            query = wp.hash_grid_query(grid, x_query[tid], float(radius) * float(1.001) + float(1.0e-7))
            j = int(0)
            while wp.hash_grid_query_next(query, j):
                if j != tid and j // n == copy:
                    if wp.length(p - x_in[j]) < radius:
                        if count < max_pairs:
                            pairs[tid, count] = j
                        count += 1
        found[tid] = count
        wp.atomic_max(most_found, 0, count)

    return candidate_pairs


@functools.cache
def pair_push_kernel(dtype, max_pairs: int):
    vec3 = vector_type(dtype)
    add_push = add_push_func(dtype)
    apply_pushes = apply_pushes_func(dtype)

    # Unrolled for any list length: a dynamic loop would carry `total` and `count` from one iteration to the next,
    # which Warp's adjoint does not replay (the gradient comes out wrong without an error).
    @wp.kernel(module="unique", module_options={"max_unroll": max(16, max_pairs)})
    def pair_push(
        # Model:
        thickness: dtype,
        inv_substeps: dtype,
        pairs: wp.array2d(dtype=wp.int32),
        found: wp.array(dtype=wp.int32),  # 0 for a pinned mass (candidate_pairs lists none), which stays put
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
        listed = wp.min(found[tid], max_pairs)
        total = vec3(dtype(0.0))
        count = int(0)
        for k in range(wp.static(max_pairs)):
            if k < listed:
                total, count = add_push(total, count, p, x_in[pairs[tid, k]], reach)
        x, v = apply_pushes(p, v_in[tid], total, count, inv_substeps)
        x_out[tid] = x
        v_out[tid] = v

    return pair_push
