"""Self-collision, in CS184's form but order independent.

Every other mass q of the same cloth copy within ``2 * thickness`` of p pushes p away by
``(2 * thickness - |p - q|) * unit(p - q)``; p moves by the mean of these pushes divided by the number of substeps
per frame. CS184 moves the masses one after the other in place; here all pushes come from one snapshot.

Forms of the stage:

- ``self_collision_kernel`` queries a hash grid built every step and applies the pushes in one pass, without
  atomics (CUDA, where the build is cheap and graph capture keeps the step free of host decisions);
- ``listed_self_collision_kernel`` (CPU forward solver) looks only at the pairs of a neighbour list that stays
  valid over many steps (kernels/neighbour_list.py), evaluates each pair once and adds its pushes to both masses;
  kernels/accumulate.py then applies the means. The same kernel tells whether the list has gone stale;
- the differentiable solver lists candidate pairs off the tape and pushes over them on it
  (kernels/diff_self_collision.py).
"""


import functools

import warp as wp

from .neighbour_list import grid_neighbours, half_shell_range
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


@functools.cache
def listed_self_collision_kernel(dtype, capacity: int):
    """Kernel adding the pushes of every pair within reach to both masses; one thread per grid row.

    Launched over ``K * nh`` rows (K copies). ``acc_out`` (xyz: summed push, w: count) must start at zero. Each
    mass checks its grid neighbours (x + 1, y) and (x, y + 1) and its listed pairs; a mass with more pairs than the
    list holds looks them up in the cells of the build instead. Each row also reports how far its masses have moved
    since the build (the largest distance, and the box of the displacements), from which
    :func:`stale_list_kernel` tells whether the list still holds every pair in reach.
    """
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)

    @wp.func
    def push(p: vec3, q: vec3, reach: dtype):
        # How far q pushes p: by the overlap (reach - |p - q|) along unit(p - q); zero out of reach or at q itself.
        offset = p - q
        # Most listed pairs are out of reach: rule them out without a square root (1.01: rounding margin).
        if wp.dot(offset, offset) < dtype(1.01) * reach * reach:
            dist = wp.length(offset)
            if dist < reach and dist > dtype(0.0):
                return offset * ((reach - dist) / dist)
        return vec3(dtype(0.0))

    @wp.func
    def add_pair(acc_out: wp.array(dtype=vec4), pinned: wp.array(dtype=wp.int32), first: int, i: int, j: int,
                 c: vec3):
        # p_i gets c and p_j gets -c, each counted once: a pair is listed or checked once. ``first``: index of the
        # copy's first mass.
        if wp.length_sq(c) > dtype(0.0):
            if pinned[i - first] == 0:
                wp.atomic_add(acc_out, i, vec4(c[0], c[1], c[2], dtype(1.0)))
            if pinned[j - first] == 0:
                wp.atomic_add(acc_out, j, vec4(-c[0], -c[1], -c[2], dtype(1.0)))

    @wp.kernel(module="unique")
    def listed_self_collide(
        # Model:
        nw: int,
        nh: int,
        pinned: wp.array(dtype=wp.int32),
        thickness: dtype,
        # Neighbour list (and the cells it was built from, for masses with more neighbours than it holds):
        x_built: wp.array(dtype=vec3),
        neighbours: wp.array2d(dtype=int),
        neighbour_count: wp.array(dtype=int),
        gx: int,
        cell_rows: int,
        cell: wp.array(dtype=wp.vec3i),
        cell_start: wp.array(dtype=int),
        cell_sorted: wp.array(dtype=int),
        cell_position: wp.array(dtype=int),
        # State in:
        x_in: wp.array(dtype=vec3),
        # Out:
        acc_out: wp.array(dtype=vec4),  # accumulated
        moved_lo_out: wp.array(dtype=vec3),  # per row: component-wise least displacement since the build
        moved_hi_out: wp.array(dtype=vec3),  # per row: component-wise largest displacement
        moved_far_out: wp.array(dtype=dtype),  # per row: largest squared distance moved
    ):
        row = wp.tid()
        copy = row // nh
        py = row - copy * nh
        first = copy * nw * nh
        reach = dtype(2.0) * thickness
        lo = vec3(dtype(0.0))
        hi = vec3(dtype(0.0))
        far = dtype(0.0)
        for px in range(nw):
            i = row * nw + px
            p = x_in[i]
            moved = p - x_built[i]
            if px == 0:
                lo = moved
                hi = moved
            lo = wp.min(lo, moved)
            hi = wp.max(hi, moved)
            far = wp.max(far, wp.dot(moved, moved))
            if px + 1 < nw:
                add_pair(acc_out, pinned, first, i, i + 1, push(p, x_in[i + 1], reach))
            if py + 1 < nh:
                add_pair(acc_out, pinned, first, i, i + nw, push(p, x_in[i + nw], reach))
            count = neighbour_count[i]
            if count <= wp.static(capacity):
                for k in range(count):
                    j = neighbours[i, k]
                    add_pair(acc_out, pinned, first, i, j, push(p, x_in[j], reach))
            else:
                c = cell[i]
                for r in range(5):
                    span = half_shell_range(cell_start, c, cell_position[i], r, copy, gx, cell_rows)
                    for k in range(span[0], span[1]):
                        j = cell_sorted[k]
                        if not grid_neighbours(i, j, nw, nh):
                            add_pair(acc_out, pinned, first, i, j, push(p, x_in[j], reach))
        moved_lo_out[row] = lo
        moved_hi_out[row] = hi
        moved_far_out[row] = far

    return listed_self_collide


@functools.cache
def stale_list_kernel(dtype):
    """One-thread kernel: 1 if the neighbour list may miss a pair within reach, else 0.

    A pair (i, j) not listed was at least ``reach + skin`` apart at the build; it can have come within reach only if
    |d_i - d_j| >= skin for their displacements d. Both bounds below rule that out: every mass moved less than
    ``skin / 2`` (|d_i - d_j| <= |d_i| + |d_j|), or the box of all displacements has a diagonal under ``skin`` (a
    cloth that falls or slides as a whole keeps its list however far it goes).
    """
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique")
    def stale_list(
        # Model:
        rows: int,
        skin: dtype,
        # In:
        moved_lo: wp.array(dtype=vec3),
        moved_hi: wp.array(dtype=vec3),
        moved_far: wp.array(dtype=dtype),
        # Out:
        stale_out: wp.array(dtype=wp.int32),
    ):
        lo = moved_lo[0]
        hi = moved_hi[0]
        far = moved_far[0]
        for r in range(1, rows):
            lo = wp.min(lo, moved_lo[r])
            hi = wp.max(hi, moved_hi[r])
            far = wp.max(far, moved_far[r])
        stale = 0
        if far >= dtype(0.25) * skin * skin and wp.length_sq(hi - lo) >= skin * skin:
            stale = 1
        stale_out[0] = stale

    return stale_list
