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

The hand-written adjoint of a substep (kernels/grid_adjoint.py) uses the same lists, filled on the CPU from the
neighbour list kept over steps (kernels/neighbour_list.py; a hash grid built every step costs several times the
CPU's whole forward step) by ``push_collide_kernel(listed=True)``, which also pushes, and on CUDA by
``candidate_pairs`` before ``push_collide_kernel``, which resolves the colliders after the pushes in the same pass
and is not differentiated by Warp.
"""


import functools

import warp as wp

from .collide import colliders_func, colliders_struct
from .neighbour_list import row_range, stencil_pair
from .self_collision import add_push_func, apply_pushes_func
from .stencil import pinned_func, vector_type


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


@functools.cache
def listed_pairs_func(dtype, *, has_pins: bool = True):
    """``list_pairs(i, nw, nh, pinned, radius, neighbours, neighbour_count, gx, cell_rows, cell, cell_start,
    cell_sorted, x_in, pairs, found)``: the pairs of mass ``i`` with the masses after it within ``radius``
    (coincident ones included, as ``candidate_pairs``), from a neighbour list that holds every such pair
    (kernels/neighbour_list.py: its pairs at their lower mass, the grid neighbours (x + 1, y), (x, y + 1) left to
    the stencil, a mass with more pairs than the list holds found in the build's cells), each added to both masses'
    lists (a pinned mass's list stays empty), in the order found. On the CPU, whose threads run one after the other
    in index order, a pass of it over the masses (``found`` zero at its start) fills every list, and a mass's list
    is whole once its own call is done: its pairs with lower masses were added before."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)

    @wp.func
    def add(pairs: wp.array2d(dtype=wp.int32), found: wp.array(dtype=wp.int32), i: int, j: int):
        k = found[i]
        if k < pairs.shape[1]:
            pairs[i, k] = j
        found[i] = k + 1

    @wp.func
    def consider(pairs: wp.array2d(dtype=wp.int32), found: wp.array(dtype=wp.int32), pinned: wp.array(dtype=wp.int32),
                 n: int, i: int, j: int, p: vec3, q: vec3, radius: dtype):
        d = p - q
        if wp.dot(d, d) < radius * radius:  # no square root: the pushes test the distance itself
            first = (i // n) * n
            if is_pinned(pinned, i - first) == 0:
                add(pairs, found, i, j)
            if is_pinned(pinned, j - first) == 0:
                add(pairs, found, j, i)

    @wp.func
    def list_pairs(i: int, nw: int, nh: int, pinned: wp.array(dtype=wp.int32), radius: dtype,
                   neighbours: wp.array2d(dtype=int), neighbour_count: wp.array(dtype=int), gx: int, cell_rows: int,
                   cell: wp.array(dtype=wp.vec4i), cell_start: wp.array(dtype=int), cell_sorted: wp.array(dtype=int),
                   x_in: wp.array(dtype=vec3), pairs: wp.array2d(dtype=wp.int32), found: wp.array(dtype=wp.int32)):
        n = nw * nh
        local = i - (i // n) * n
        p = x_in[i]
        if local % nw + 1 < nw:
            consider(pairs, found, pinned, n, i, i + 1, p, x_in[i + 1], radius)
        if local // nw + 1 < nh:
            consider(pairs, found, pinned, n, i, i + nw, p, x_in[i + nw], radius)
        count = neighbour_count[i]
        if count <= neighbours.shape[1]:
            for k in range(count):
                j = neighbours[i, k]
                consider(pairs, found, pinned, n, i, j, p, x_in[j], radius)
        else:  # more than the list holds: every mass after i in its 27 cells but the stencil pairs, as the listed pass
            c3 = cell[i]
            for r in range(9):
                span = row_range(cell_start, c3, r // 3 - 1, r % 3 - 1, gx, cell_rows)
                for m in range(span[0], span[1]):
                    j = cell_sorted[m]
                    if j > i and not stencil_pair(i, j, nw):
                        consider(pairs, found, pinned, n, i, j, p, x_in[j], radius)

    return list_pairs


@functools.cache
def listed_pushes_func(dtype):
    """``listed_pushes(pairs, found, tid, p, x_in, reach) -> (total, count)``: the pushes on mass ``tid`` (at p) of
    the masses its list holds, summed in the list's order, and their number (``add_push_func``)."""
    vec3 = vector_type(dtype)
    add_push = add_push_func(dtype)

    @wp.func
    def listed_pushes(pairs: wp.array2d(dtype=wp.int32), found: wp.array(dtype=wp.int32), tid: int, p: vec3,
                      x_in: wp.array(dtype=vec3), reach: dtype):
        total = vec3(dtype(0.0))
        count = int(0)
        for k in range(wp.min(found[tid], pairs.shape[1])):
            total, count = add_push(total, count, p, x_in[pairs[tid, k]], reach)
        return total, count

    return listed_pushes


@functools.cache
def push_collide_func(dtype, *, self_collision: bool, plane: bool, sphere: bool, has_pins: bool):
    """``push_collide(tid, n, pinned, thickness, inv_substeps, colliders, plane_friction, sphere_friction, pairs,
    found, most_found, seen, slot, x_last, x_in, v_in, x_out, v_out)``: mass ``tid``, if free, moved by the mean
    push of its listed pairs (``self_collision``), then by the plane and the sphere where the scene has them
    (kernels/collide.py ``colliders_func``, CS184's order after the self-collision). With ``self_collision`` it
    first sorts the mass's list by index, so that the pushes are summed in an order that does not depend on how the
    pairs were found, and keeps the most pairs a mass had in ``most_found[0]`` and ``seen[slot]`` (which tells the
    backward pass whether a substep had any)."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    listed_pushes = listed_pushes_func(dtype)
    apply_pushes = apply_pushes_func(dtype)
    resolve = colliders_func(dtype, plane=plane, sphere=sphere)

    @wp.func
    def push_collide(tid: int, n: int, pinned: wp.array(dtype=wp.int32), thickness: dtype, inv_substeps: dtype,
                     colliders: colliders_struct(dtype), plane_friction: wp.array(dtype=dtype),
                     sphere_friction: wp.array(dtype=dtype), pairs: wp.array2d(dtype=wp.int32),
                     found: wp.array(dtype=wp.int32), most_found: wp.array(dtype=wp.int32),
                     seen: wp.array(dtype=wp.int32), slot: int, x_last: wp.array(dtype=vec3),
                     x_in: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3),
                     v_out: wp.array(dtype=vec3)):
        copy = tid // n
        x = x_in[tid]
        v = v_in[tid]
        if is_pinned(pinned, tid - copy * n) == 0:
            if wp.static(self_collision):
                count = found[tid]
                if count > 0:
                    wp.atomic_max(most_found, 0, count)
                    wp.atomic_max(seen, slot, count)
                listed = wp.min(count, pairs.shape[1])
                for k in range(1, listed):  # insertion sort: most lists hold no pair, a few one or two
                    j = pairs[tid, k]
                    m = k
                    while m > 0 and pairs[tid, m - 1] > j:
                        pairs[tid, m] = pairs[tid, m - 1]
                        m -= 1
                    pairs[tid, m] = j
                total, count = listed_pushes(pairs, found, tid, x, x_in, dtype(2.0) * thickness)
                x, v = apply_pushes(x, v, total, count, inv_substeps)
            if wp.static(plane or sphere):
                x, v = resolve(x, v, x_last[tid], copy, colliders, plane_friction, sphere_friction)
        x_out[tid] = x
        v_out[tid] = v

    return push_collide


@functools.cache
def push_collide_kernel(dtype, *, self_collision: bool, plane: bool, sphere: bool, has_pins: bool,
                        listed: bool = False):
    """Kernel: :func:`push_collide_func` at every mass, its pairs listed before (``found`` final); ``listed`` (the
    CPU, with self-collision): at each mass in index order its pairs are listed first (:func:`listed_pairs_func`),
    and then, its list whole, it is pushed: the listing and the pushes in one pass (``found`` zero at the launch).
    Without ``listed`` the neighbour list's arguments are not read."""
    vec3 = vector_type(dtype)
    list_pairs = listed_pairs_func(dtype, has_pins=has_pins)
    push_collide = push_collide_func(dtype, self_collision=self_collision, plane=plane, sphere=sphere,
                                     has_pins=has_pins)

    @wp.kernel(module="unique", enable_backward=False)
    def push_collide_all(
        # Model, and the neighbour list with the cells of its build:
        nw: int,
        nh: int,
        pinned: wp.array(dtype=wp.int32),
        radius: dtype,
        neighbours: wp.array2d(dtype=int),
        neighbour_count: wp.array(dtype=int),
        gx: int,
        cell_rows: int,
        cell: wp.array(dtype=wp.vec4i),
        cell_start: wp.array(dtype=int),
        cell_sorted: wp.array(dtype=int),
        # Pushes and colliders:
        thickness: dtype,
        inv_substeps: dtype,
        colliders: colliders_struct(dtype),
        plane_friction: wp.array(dtype=dtype),
        sphere_friction: wp.array(dtype=dtype),
        # Pairs (sorted here), and what they were:
        pairs: wp.array2d(dtype=wp.int32),
        found: wp.array(dtype=wp.int32),
        most_found: wp.array(dtype=wp.int32),
        seen: wp.array(dtype=wp.int32),
        slot: int,
        # State in:
        x_last: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        if wp.static(listed):
            list_pairs(i, nw, nh, pinned, radius, neighbours, neighbour_count, gx, cell_rows, cell, cell_start,
                       cell_sorted, x_in, pairs, found)
        push_collide(i, nw * nh, pinned, thickness, inv_substeps, colliders, plane_friction, sphere_friction, pairs,
                     found, most_found, seen, slot, x_last, x_in, v_in, x_out, v_out)

    return push_collide_all
