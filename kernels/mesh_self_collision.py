"""Self-collision on a mesh cloth: kernels/self_collision.py's pushes, with pairs that the mesh joins left out.

On a grid every other mass within reach (``2 * thickness``) pushes, as in CS184; the grid's springs are all longer
than the reach at the shipped sizes, so neighbours push only once squeezed together. A mesh whose edges are
shorter than the reach would have its vertices push their neighbours apart at rest, against the springs. So a mesh
leaves out the pairs it joins by a spring that are within reach at rest (warpcloth/mesh_self_collision.py builds
the list): topology, not distance, decides, so that two layers of a garment lying within reach of each other still
collide. Where no pair is left out, the mesh runs the grid's kernels themselves.

``excluded_start`` (N + 1,) and ``excluded`` (X,) list, per vertex of one copy, the vertices it never pushes (each
pair from both ends, each vertex's list sorted).
"""

# Warp kernels declare the variables a loop changes as int(0), spell their literals' types, and nest their tests so
# that each runs only where the one before holds (Warp evaluates both sides of an `and`).
# ruff: noqa: UP018, RUF046, SIM102

import functools

import warp as wp

from .self_collision import add_push_func, apply_pushes_func
from .stencil import vector_type


@wp.func
def is_excluded(excluded_start: wp.array(dtype=wp.int32), excluded: wp.array(dtype=wp.int32), i: int, j: int):
    """Whether vertex i (of one copy) leaves out vertex j: a scan of i's short sorted list."""
    e = int(excluded_start[i])
    end = int(excluded_start[i + 1])
    while e < end:
        k = int(excluded[e])
        if k >= j:
            return k == j
        e += 1
    return False


@functools.cache
def mesh_self_collision_kernel(dtype):
    """Kernel: kernels/self_collision.py ``self_collision_kernel`` over a hash grid, leaving out excluded pairs."""
    vec3 = vector_type(dtype)
    add_push = add_push_func(dtype)
    apply_pushes = apply_pushes_func(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def mesh_self_collide(
        # Model:
        n: int,
        grid: wp.uint64,
        pinned: wp.array(dtype=wp.int32),
        thickness: dtype,
        inv_substeps: dtype,
        excluded_start: wp.array(dtype=wp.int32),
        excluded: wp.array(dtype=wp.int32),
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
        i = tid - copy * n
        p = x_in[tid]
        reach = dtype(2.0) * thickness
        total = vec3(dtype(0.0))
        count = int(0)
        if pinned[i] == 0:
            # The grid's query (kernels/self_collision.py grid_pushes_func), so the pairs come in its order.
            query = wp.hash_grid_query(grid, x_query[tid], float(reach) * float(1.001) + float(1.0e-7))
            j = int(0)
            while wp.hash_grid_query_next(query, j):
                if j != tid and j // n == copy:
                    if not is_excluded(excluded_start, excluded, i, j - copy * n):
                        total, count = add_push(total, count, p, x_in[j], reach)
        x, v = apply_pushes(p, v_in[tid], total, count, inv_substeps)
        x_out[tid] = x
        v_out[tid] = v

    return mesh_self_collide


@functools.cache
def mesh_candidate_pairs_kernel(dtype, max_pairs: int):
    """Kernel: kernels/diff_self_collision.py ``candidate_pairs_kernel``, leaving out excluded pairs (off the tape)."""
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def mesh_candidate_pairs(
        # Model:
        n: int,
        grid: wp.uint64,
        pinned: wp.array(dtype=wp.int32),
        radius: dtype,
        excluded_start: wp.array(dtype=wp.int32),
        excluded: wp.array(dtype=wp.int32),
        # State in:
        x_query: wp.array(dtype=wp.vec3),
        x_in: wp.array(dtype=vec3),
        # Out:
        pairs: wp.array2d(dtype=wp.int32),
        found: wp.array(dtype=wp.int32),
        most_found: wp.array(dtype=wp.int32),
    ):
        tid = wp.tid()
        copy = tid // n
        i = tid - copy * n
        p = x_in[tid]
        count = int(0)
        if pinned[i] == 0:
            query = wp.hash_grid_query(grid, x_query[tid], float(radius) * float(1.001) + float(1.0e-7))
            j = int(0)
            while wp.hash_grid_query_next(query, j):
                if j != tid and j // n == copy:
                    if wp.length(p - x_in[j]) < radius:
                        if not is_excluded(excluded_start, excluded, i, j - copy * n):
                            if count < max_pairs:
                                pairs[tid, count] = j
                            count += 1
        found[tid] = count
        wp.atomic_max(most_found, 0, count)

    return mesh_candidate_pairs
