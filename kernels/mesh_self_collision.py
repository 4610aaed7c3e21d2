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

from .collide import colliders_func, colliders_struct
from .self_collision import add_push_func, apply_pushes_func, near_func
from .stencil import box_funcs, vector_type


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
def queried_pushes_func(dtype):
    """``queried_pushes(grid, at, radius, n, tid, p, x_in, reach, excluded_start, excluded) -> (total, count)``: the
    pushes on vertex ``tid`` (at ``p``) of the vertices of its copy that a hash grid query of ``radius`` about
    ``at`` returns, but the excluded ones, summed in the query's order (kernels/self_collision.py
    ``grid_pushes_func``, whose query this is)."""
    vec3 = vector_type(dtype)
    add_push = add_push_func(dtype)

    @wp.func
    def queried_pushes(grid: wp.uint64, at: wp.vec3, radius: dtype, n: int, tid: int, p: vec3,
                       x_in: wp.array(dtype=vec3), reach: dtype, excluded_start: wp.array(dtype=wp.int32),
                       excluded: wp.array(dtype=wp.int32)):
        copy = tid // n
        i = tid - copy * n
        total = vec3(dtype(0.0))
        count = int(0)
        query = wp.hash_grid_query(grid, at, float(radius) * float(1.001) + float(1.0e-7))
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if j != tid and j // n == copy:
                if not is_excluded(excluded_start, excluded, i, j - copy * n):
                    total, count = add_push(total, count, p, x_in[j], reach)
        return total, count

    return queried_pushes


@functools.cache
def mesh_self_collision_kernel(dtype):
    """Kernel: kernels/self_collision.py ``self_collision_kernel`` over a hash grid, leaving out excluded pairs."""
    vec3 = vector_type(dtype)
    queried_pushes = queried_pushes_func(dtype)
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
        p = x_in[tid]
        reach = dtype(2.0) * thickness
        total = vec3(dtype(0.0))
        count = int(0)
        if pinned[tid - (tid // n) * n] == 0:
            total, count = queried_pushes(grid, x_query[tid], reach, n, tid, p, x_in, reach, excluded_start,
                                          excluded)
        x, v = apply_pushes(p, v_in[tid], total, count, inv_substeps)
        x_out[tid] = x
        v_out[tid] = v

    return mesh_self_collide


@functools.cache
def mesh_candidate_pairs_kernel(dtype, max_pairs: int):
    """Kernel: kernels/diff_self_collision.py ``candidate_pairs_kernel``, leaving out excluded pairs: per free vertex
    the other vertices of its copy within ``radius`` of it, in the hash grid's query order, the first ``max_pairs``
    listed and all counted. The differentiable solver's candidate pairs (off the tape, within reach) and the CPU
    stage's list (within reach + skin, at the build's positions)."""
    vec3 = vector_type(dtype)
    near = near_func(dtype)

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
        first = tid - i  # the copy's vertices: first .. first + n - 1
        p = x_in[tid]
        count = int(0)
        if pinned[i] == 0:
            query = wp.hash_grid_query(grid, x_query[tid], float(radius) * float(1.001) + float(1.0e-7))
            j = int(0)
            while wp.hash_grid_query_next(query, j):
                if j != tid and j >= first and j < first + n:
                    q = x_in[j]
                    if near(p, q, radius):  # Warp evaluates both sides of an `and`: the root only behind this
                        if wp.length(p - q) < radius:
                            if not is_excluded(excluded_start, excluded, i, j - first):
                                if count < max_pairs:
                                    pairs[tid, count] = j
                                count += 1
        found[tid] = count
        wp.atomic_max(most_found, 0, count)

    return mesh_candidate_pairs


# --- the CPU forward stage: a Verlet list with a skin -------------------------------------------------------------


@functools.cache
def spread_func(dtype):
    """``spread(a, b, h) -> s``: for the vectors d_i = a[i] + h b[i], the sum of the two largest distances from the
    centre c of their box, a bound on how far any two of them differ (|d_i - d_j| <= |d_i - c| + |d_j - c|)."""
    vec3 = vector_type(dtype)
    lower, upper = box_funcs(dtype)

    @wp.func
    def spread(a: wp.array(dtype=vec3), b: wp.array(dtype=vec3), h: dtype):
        lo = vec3(dtype(wp.inf))
        hi = vec3(dtype(-wp.inf))
        i = int(0)
        while i < a.shape[0]:
            d = a[i] + h * b[i]
            lo = lower(lo, d)
            hi = upper(hi, d)
            i += 1
        c = dtype(0.5) * (lo + hi)
        first = dtype(0.0)  # the largest squared distance from c, and the second largest
        second = dtype(0.0)
        i = int(0)
        while i < a.shape[0]:
            e = a[i] + h * b[i] - c
            q = wp.dot(e, e)
            if q > second:
                if q > first:
                    second = first
                    first = q
                else:
                    second = q
            i += 1
        return wp.sqrt(first) + wp.sqrt(second)

    return spread


@functools.cache
def stale_list_kernel(dtype):
    """One-thread kernel: ``stale_out[0] = 1`` if the list may miss a pair within reach, else 0.

    A pair not listed was at least ``reach + skin`` apart at the build's positions; it can have come within reach
    only if the two masses' displacements from those positions differ by ``skin`` or more, which
    :func:`spread_func` bounds. Its centre is that of the displacements' box, so that a cloth that falls or slides
    as a whole keeps its list (kernels/self_collision.py ``stale_list_kernel`` is the grid's form of the same bound,
    with fast masses exempted). A NaN displacement is skipped by the box and fails every comparison: a diverged
    state keeps its list.
    """
    vec3 = vector_type(dtype)
    spread = spread_func(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def mesh_stale_list(
        # Model:
        skin: dtype,
        # State in:
        x_built: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        # Out:
        stale_out: wp.array(dtype=wp.int32),
    ):
        stale_out[0] = wp.where(spread(x_in, x_built, dtype(-1.0)) < skin, 0, 1)

    return mesh_stale_list


@functools.cache
def lead_kernel(dtype):
    """One-thread kernel: the positions a build lists the pairs at, ``x_built = x + h v`` (and their float32 copy,
    which the hash grid takes), h steps on at each mass's present displacement per step v: as many as keep the
    displacements' spread (:func:`spread_func`) within ``limit`` (a share of the skin), at most ``lead``, so that
    the list is valid when built and stays valid as long as the masses keep their motion."""
    vec3 = vector_type(dtype)
    spread = spread_func(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def mesh_lead(
        # Model:
        lead: dtype,
        limit: dtype,
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_built: wp.array(dtype=vec3),
        x_query: wp.array(dtype=wp.vec3),
    ):
        h = lead
        moving = spread(v_in, v_in, dtype(0.0))  # the displacements' spread over one step
        if moving * lead > limit:
            h = limit / moving
        i = int(0)
        while i < x_in.shape[0]:
            p = x_in[i] + h * v_in[i]
            x_built[i] = p
            x_query[i] = wp.vec3(p)
            i += 1

    return mesh_lead


@functools.cache
def listed_pushes_kernel(dtype, capacity: int, *, plane: bool = False, sphere: bool = False):
    """Kernel: every free vertex moved by the mean push of its listed neighbours within reach; a vertex with more
    neighbours than the list holds finds them again in the build's hash grid (around its build position, within
    reach + skin: where every vertex now within reach was then). Then, where ``plane``/``sphere`` are set, each free
    vertex's contact with them (kernels/collide.py ``colliders_func``: the stages CS184 runs next, each vertex's
    own, so they need no pass of their own). One thread walks a copy's vertices (``dim = copies``; the CPU runs a
    launch's threads one after the other, and a thread's start would otherwise be paid once a vertex)."""
    vec3 = vector_type(dtype)
    add_push = add_push_func(dtype)
    queried_pushes = queried_pushes_func(dtype)
    apply_pushes = apply_pushes_func(dtype)
    near = near_func(dtype)
    resolve_colliders = colliders_func(dtype, plane=plane, sphere=sphere)

    @wp.kernel(module="unique", enable_backward=False)
    def mesh_listed_pushes(
        # Model:
        n: int,
        grid: wp.uint64,
        pinned: wp.array(dtype=wp.int32),
        thickness: dtype,
        radius: dtype,
        inv_substeps: dtype,
        excluded_start: wp.array(dtype=wp.int32),
        excluded: wp.array(dtype=wp.int32),
        colliders: colliders_struct(dtype),
        # Material, per copy (read for the colliders present):
        plane_friction: wp.array(dtype=dtype),
        sphere_friction: wp.array(dtype=dtype),
        # The list (pinned vertices list none):
        neighbours: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        x_query: wp.array(dtype=wp.vec3),  # the build's float32 positions, which the grid holds
        # State in:
        x_last: wp.array(dtype=vec3),  # the step's start (read for the colliders)
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        copy = wp.tid()
        reach = dtype(2.0) * thickness
        i = int(0)
        while i < n:
            tid = copy * n + i
            p = x_in[tid]
            total = vec3(dtype(0.0))
            pushes = int(0)
            listed = count[tid]
            if listed <= capacity:
                k = int(0)
                while k < listed:
                    q = x_in[neighbours[tid, k]]
                    if near(p, q, reach):  # most listed neighbours are beyond reach: no square root for them
                        total, pushes = add_push(total, pushes, p, q, reach)
                    k += 1
            else:
                total, pushes = queried_pushes(grid, x_query[tid], radius, n, tid, p, x_in, reach, excluded_start,
                                               excluded)
            x, v = apply_pushes(p, v_in[tid], total, pushes, inv_substeps)
            if wp.static(plane or sphere):
                if pinned[i] == 0:
                    x, v = resolve_colliders(x, v, x_last[tid], copy, colliders, plane_friction, sphere_friction)
            x_out[tid] = x
            v_out[tid] = v
            i += 1

    return mesh_listed_pushes
