"""Self-collision through a spatial hash grid (``wp.HashGrid``), in CS184's form but order independent.

Every other mass q of the same cloth copy within ``2 * thickness`` of p pushes p away by
``(2 * thickness - |p - q|) * unit(p - q)``; p moves by the mean of these pushes divided by the number of substeps
per frame. CS184 moves the masses one after the other in place; here all pushes come from one snapshot.

Two forms: ``self_collision_kernel`` queries the hash grid and applies the pushes in one pass (forward runs); the
differentiable path first lists candidate pairs with ``candidate_pairs_kernel`` (no gradient flows through the
neighbour search) and then applies the pushes over the listed pairs with ``pair_push_kernel``, which the tape can
differentiate.
"""


import functools

import warp as wp

from .stencil import vector_type


@functools.cache
def self_collision_kernel(dtype):
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique")
    def self_collide(
        # Model:
        n: int,
        grid: wp.uint64,
        pinned: wp.array(dtype=wp.int32),
        thickness: dtype,
        inv_substeps: dtype,
        # State in:
        x_query: wp.array(dtype=wp.vec3),  # float32 copy of x_in the grid was built from
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        copy = tid // n
        p = x_in[tid]
        reach = dtype(2.0) * thickness
        total = vec3(dtype(0.0))
        count = int(0)
        if pinned[tid - copy * n] == 0:
            # The grid holds float32 points; widen the query a little so a float64 neighbour at the edge is kept.
            query = wp.hash_grid_query(grid, x_query[tid], float(reach) * float(1.001) + float(1.0e-7))
            j = int(0)
            while wp.hash_grid_query_next(query, j):
                if j != tid and j // n == copy:
                    offset = p - x_in[j]
                    dist = wp.length(offset)
                    if dist < reach and dist > dtype(0.0):
                        total += offset * ((reach - dist) / dist)
                        count += 1
        if count > 0:
            delta = total * (inv_substeps / dtype(count))
            x_out[tid] = p + delta
            v_out[tid] = v_in[tid] + delta
        else:
            x_out[tid] = p
            v_out[tid] = v_in[tid]

    return self_collide


@functools.cache
def to_float32_kernel(dtype):
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique")
    def to_float32(x_in: wp.array(dtype=vec3), x_out: wp.array(dtype=wp.vec3)):
        tid = wp.tid()
        x_out[tid] = wp.vec3(x_in[tid])

    return to_float32
