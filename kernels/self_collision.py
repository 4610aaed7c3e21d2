"""Self-collision, in CS184's form but order independent.

Every other mass q of the same cloth copy within ``2 * thickness`` of p pushes p away by
``(2 * thickness - |p - q|) * unit(p - q)``; p moves by the mean of these pushes divided by the number of substeps
per frame. CS184 moves the masses one after the other in place; here all pushes come from one snapshot.

Forms of the stage:

- ``self_collision_kernel`` queries a hash grid built every step and applies the pushes in one pass, without
  atomics (CUDA, where the build is cheap and graph capture keeps the step free of host decisions);
- ``listed_self_collision_kernel`` (CPU forward solver) looks only at the pairs of a neighbour list that stays
  valid over many steps (kernels/neighbour_list.py), evaluates each pair once and adds its pushes to both masses,
  and applies the means of a grid row as soon as all its pairs are done, in the same pass; ``stale_list_kernel``
  tells beforehand whether the list still holds every pair in reach, but for the pairs of a few fast masses that it
  exempts from its bound, whose pushes ``fast_pairs_kernel`` finds in the cells of the build just before the pass;
- the differentiable solver lists candidate pairs off the tape and pushes over them on it
  (kernels/diff_self_collision.py).
"""


import functools

import warp as wp

from .collide import colliders_func, colliders_struct
from .neighbour_list import cell_func, row_range, stencil_pair
from .stencil import box_funcs, pinned_func, vector_type


@functools.cache
def self_collision_kernel(dtype):
    vec3 = vector_type(dtype)
    apply_pushes = apply_pushes_func(dtype)
    grid_pushes = grid_pushes_func(dtype)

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
        p = x_in[tid]
        reach = dtype(2.0) * thickness
        total = vec3(dtype(0.0))
        count = int(0)
        if pinned[tid - (tid // n) * n] == 0:
            total, count = grid_pushes(grid, x_query[tid], reach, n, tid, p, x_in, reach)
        x, v = apply_pushes(p, v_in[tid], total, count, inv_substeps)
        x_out[tid] = x
        v_out[tid] = v

    return self_collide


@functools.cache
def add_push_func(dtype):
    """``add_push(total, count, p, q, reach) -> (total, count)``: q's push on p and one more count, where q is in
    reach (and not at p itself)."""
    vec3 = vector_type(dtype)

    @wp.func
    def add_push(total: vec3, count: int, p: vec3, q: vec3, reach: dtype):
        offset = p - q
        dist = wp.length(offset)
        if dist < reach and dist > dtype(0.0):
            return total + offset * ((reach - dist) / dist), count + 1
        return total, count

    return add_push


@functools.cache
def grid_pushes_func(dtype):
    """``grid_pushes(grid, at, radius, n, tid, p, x_in, reach) -> (total, count)``: the pushes on mass ``tid`` (at
    ``p``) of the masses of its copy that a hash grid query of ``radius`` about ``at`` returns, summed in the query's
    order."""
    vec3 = vector_type(dtype)
    add_push = add_push_func(dtype)

    @wp.func
    def grid_pushes(grid: wp.uint64, at: wp.vec3, radius: dtype, n: int, tid: int, p: vec3,
                    x_in: wp.array(dtype=vec3), reach: dtype):
        total = vec3(dtype(0.0))
        count = int(0)
        # The grid holds float32 points; widen the query a little so a float64 neighbour at the edge is kept.
        query = wp.hash_grid_query(grid, at, float(radius) * float(1.001) + float(1.0e-7))
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if j != tid and j // n == tid // n:
                total, count = add_push(total, count, p, x_in[j], reach)
        return total, count

    return grid_pushes


@functools.cache
def apply_pushes_func(dtype):
    """``apply_pushes(p, v, total, count, inv_substeps) -> (x, v)``: p and v moved by the mean of ``count`` pushes
    summed in ``total``, divided by the substeps (unmoved without pushes)."""
    vec3 = vector_type(dtype)

    @wp.func
    def apply_pushes(p: vec3, v: vec3, total: vec3, count: int, inv_substeps: dtype):
        if count > 0:
            delta = total * (inv_substeps / dtype(count))
            return p + delta, v + delta
        return p, v

    return apply_pushes


@functools.cache
def to_float32_kernel(dtype):
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique")
    def to_float32(x_in: wp.array(dtype=vec3), x_out: wp.array(dtype=wp.vec3)):
        tid = wp.tid()
        x_out[tid] = wp.vec3(x_in[tid])

    return to_float32


@functools.cache
def push_func(dtype):
    """``push(p, q, reach)``: how far q pushes p, by the overlap (reach - |p - q|) along unit(p - q).

    Zero out of reach, and at q itself. Most pairs are out of reach: the passes rule them out first, without a
    square root (:func:`near_func`).
    """
    vec3 = vector_type(dtype)

    @wp.func
    def push(p: vec3, q: vec3, reach: dtype):
        offset = p - q
        dist = wp.length(offset)
        if dist < reach and dist > dtype(0.0):
            return offset * ((reach - dist) / dist)
        return vec3(dtype(0.0))

    return push


@functools.cache
def near_func(dtype):
    """``near(p, q, reach)``: whether q may be within reach of p (1.01: a margin for the rounding of |p - q|).

    The pair passes test this first, before a pair's push and fast flags: most of the pairs they look at are out of
    reach, and a branch on it alone, with the pair's other loads behind it, makes the listed pass cheaper, which the
    same test inside ``push`` does not (docs/benchmarks.md).
    """
    vec3 = vector_type(dtype)

    @wp.func
    def near(p: vec3, q: vec3, reach: dtype):
        offset = p - q
        return wp.dot(offset, offset) < dtype(1.01) * reach * reach

    return near


@functools.cache
def add_pair_func(dtype, *, has_pins: bool):
    """``add_pair(pinned, first, i, j, c, acc)``: the push c on i and -c on j, each with a count of 1, into ``acc``.

    Only to the masses that may move; nothing for c = 0 (out of reach). ``first``: index of the copy's first mass.
    """
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    is_pinned = pinned_func(has_pins)

    @wp.func
    def add_pair(pinned: wp.array(dtype=wp.int32), first: int, i: int, j: int, c: vec3, acc: wp.array(dtype=vec4)):
        if wp.length_sq(c) > dtype(0.0):
            if is_pinned(pinned, i - first) == 0:
                wp.atomic_add(acc, i, vec4(c[0], c[1], c[2], dtype(1.0)))
            if is_pinned(pinned, j - first) == 0:
                wp.atomic_add(acc, j, vec4(-c[0], -c[1], -c[2], dtype(1.0)))

    return add_pair


@functools.cache
def listed_self_collision_kernel(dtype, capacity: int, *, plane: bool = False, sphere: bool = False,
                                 has_pins: bool = True):
    """Kernel moving every mass by the mean push of the pairs within reach; one thread per grid row, in order.

    Launched over ``K * nh`` rows (K copies). A thread first checks the grid neighbours (x + 1, y) and (x, y + 1) of
    each mass of its row, then the row's listed pairs (``pairs[row_start[row]:row_start[row + 1]]``, each (i, j)
    with i in the row and j > i; (i, -1) for a mass with more pairs than the list holds, which are looked up in the
    cells of the build instead), adding each push to both masses in ``acc`` (xyz: summed push, w: count), which
    must start at zero or hold only pushes of other pairs (``fast_pairs_kernel``'s: the listed pairs and cell
    lookups skip every pair with a mass flagged in ``is_fast``; the grid neighbours are checked for all masses).
    Every pair of a row's masses is then in: the others have the lower mass in an earlier row, whose thread came
    before (the CPU runs a launch's threads one after the other). So the next row's thread moves the row, in its
    loop over the grid neighbours (the copy's last row moves itself at the end), and clears its entries of ``acc``
    for the next call: one launch instead of zeroing, scattering and applying the means in three, and no loop of
    its own for the means. The row's pairs are one flat range rather than a list per mass, which spares a loop exit
    per mass (docs/benchmarks.md gives what each of these saves).

    ``plane``, ``sphere``: the colliders that follow the self-collision in CS184's step are resolved in the same
    pass, as each row is moved (``x_last``: the positions before the step), which spares their own launch and pass
    over the masses. ``has_pins``: without pins no pin flag is read.
    """
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    is_pinned = pinned_func(has_pins)
    resolve_colliders = colliders_func(dtype, plane=plane, sphere=sphere)
    push = push_func(dtype)
    near = near_func(dtype)
    add_pair = add_pair_func(dtype, has_pins=has_pins)

    @wp.func
    def move(i: int, first: int, copy: int, pinned: wp.array(dtype=wp.int32), inv_substeps: dtype,
             colliders: colliders_struct(dtype), plane_friction: wp.array(dtype=dtype),
             sphere_friction: wp.array(dtype=dtype),
             x_last: wp.array(dtype=vec3), x_in: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3),
             acc: wp.array(dtype=vec4), x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3)):
        # Mass i by the mean of its pushes, then the colliders; clears its entry of acc for the next call.
        a = acc[i]
        acc[i] = vec4(dtype(0.0))
        x = x_in[i]
        v = v_in[i]
        if a[3] > dtype(0.0):
            delta = vec3(a[0], a[1], a[2]) * (inv_substeps / a[3])
            x = x + delta
            v = v + delta
        if wp.static(plane or sphere):
            if is_pinned(pinned, i - first) == 0:
                x, v = resolve_colliders(x, v, x_last[i], copy, colliders, plane_friction, sphere_friction)
        x_out[i] = x
        v_out[i] = v

    @wp.kernel(module="unique")
    def listed_self_collide(
        # Model:
        nw: int,
        nh: int,
        pinned: wp.array(dtype=wp.int32),
        thickness: dtype,
        inv_substeps: dtype,
        # Neighbour list (and the cells it was built from, for masses with more neighbours than it holds):
        pairs: wp.array(dtype=wp.vec2i),
        row_start: wp.array(dtype=int),
        gx: int,
        cell_rows: int,
        cell: wp.array(dtype=wp.vec4i),
        cell_start: wp.array(dtype=int),
        cell_sorted: wp.array(dtype=int),
        # 1 for a mass exempted from the list's bound (``stale_list_kernel``): its pairs are done before this pass.
        is_fast: wp.array(dtype=wp.int32),
        # Colliders (unused where the scene has none, or the stage does not resolve them):
        colliders: colliders_struct(dtype),
        plane_friction: wp.array(dtype=dtype),
        sphere_friction: wp.array(dtype=dtype),
        # State in:
        x_last: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Scratch: pushes added until the pass moves a mass, cleared then.
        acc: wp.array(dtype=vec4),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        row = wp.tid()
        copy = row // nh
        py = row - copy * nh
        first = copy * nw * nh
        base = row * nw
        reach = dtype(2.0) * thickness
        # The grid neighbours: few are in reach, so their pushes go straight to acc, as the listed pairs' do, and
        # the loop only loads the positions (each once: (x + 1, y) is the next mass's own). The same loop moves the
        # row before, whose pairs are all in (see above): one loop over the row instead of two.
        right = x_in[base]
        for px in range(nw):
            i = base + px
            p = right
            if px + 1 < nw:
                right = x_in[i + 1]
                if near(p, right, reach):
                    add_pair(pinned, first, i, i + 1, push(p, right, reach), acc)
            if py + 1 < nh:
                down = x_in[i + nw]
                if near(p, down, reach):
                    add_pair(pinned, first, i, i + nw, push(p, down, reach), acc)
            if py >= 1:
                move(i - nw, first, copy, pinned, inv_substeps, colliders, plane_friction, sphere_friction,
                     x_last, x_in, v_in, acc, x_out, v_out)
        k = row_start[row]
        end = row_start[row + 1]
        while k < end:  # a while loop: range() steps either way, which costs instructions here
            ij = pairs[k]
            i = ij[0]
            j = ij[1]
            if j >= 0:
                p = x_in[i]
                q = x_in[j]
                if near(p, q, reach):
                    if (is_fast[i] | is_fast[j]) == 0:
                        add_pair(pinned, first, i, j, push(p, q, reach), acc)
            elif is_fast[i] == 0:  # more pairs than the list holds: all the masses after i in its 27 cells
                p = x_in[i]
                c3 = cell[i]
                for r in range(9):
                    span = row_range(cell_start, c3, r // 3 - 1, r % 3 - 1, gx, cell_rows)
                    for m in range(span[0], span[1]):
                        j = cell_sorted[m]
                        q = x_in[j]
                        if j > i and near(p, q, reach):
                            if is_fast[j] == 0 and not stencil_pair(i, j, nw):
                                add_pair(pinned, first, i, j, push(p, q, reach), acc)
            k += 1
        if py == nh - 1:  # the copy's last row: no thread comes after it to move it
            for px in range(nw):
                move(base + px, first, copy, pinned, inv_substeps, colliders, plane_friction, sphere_friction,
                     x_last, x_in, v_in, acc, x_out, v_out)

    return listed_self_collide


@functools.cache
def stale_list_kernel(dtype, fast_capacity: int):
    """One-thread kernel: 1 if the neighbour list may miss a pair within reach, else 0; and the masses it exempts.

    A pair (i, j) not listed was at least ``reach + skin`` apart at the build; it can have come within reach only if
    |d_i - d_j| >= skin for their displacements d since then. The list is kept for every pair of masses outside a
    "fast" set F (the pushes of F's pairs are then found in the cells: ``fast_pairs_kernel``) if one of these holds:

    - the box of all displacements has a diagonal under ``skin`` (F empty);
    - with the masses in decreasing order of r_i = |d_i - c|, for one vector c: F is the first m masses, where m is
      the number with r_i >= skin / 2, or m - 1 if r_m + r_(m + 1) < skin still; at most ``fast_capacity`` of them.
      Any two masses outside F then have r_i + r_j < skin, and |d_i - d_j| <= r_i + r_j. (m - 1 = 0 is the bound
      of the two largest r_i, which F extends to masses that move much more than the rest.)

    c is the box's centre extrapolated from the last two checks (the box of this check is only known at its end;
    a build sets them as for a cloth moving at its displacements' centre, see ``sort_cells_kernel``), which keeps a
    cloth that falls or slides as a whole from spoiling the second bound. Otherwise the list is stale and F empty
    (the list is rebuilt). Room in F spares rebuilds (builds that look ahead, kernels/neighbour_list.py, spare
    more), and the check costs little more than the bound of the two largest r_i alone (docs/benchmarks.md gives
    the rebuild counts and the check's cost).

    ``fast``: F's masses (``fast_count`` of them), kept from the last check, whose flags ``is_fast`` (1 in F)
    are cleared first; ``centre[2]``: this check's c.
    """
    vec3 = vector_type(dtype)
    lower, upper = box_funcs(dtype)  # a NaN displacement is skipped

    @wp.func
    def add_fast(fast: wp.array(dtype=wp.int32), i: int, q: dtype, count: int, least: dtype, least_at: int):
        # Mass i, with r^2 = q >= skin^2 / 4, into F while there is room (fast_capacity + 1 slots: one for the
        # bound's m - 1); returns F's new size and its smallest r^2 and where that is.
        if count <= wp.static(fast_capacity):
            fast[count] = i
            if q < least:
                least = q
                least_at = count
        return count + 1, least, least_at

    @wp.kernel(module="unique")
    def stale_list(
        # Model:
        skin: dtype,
        # State in:
        x_built: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        # Carried from check to check (set at each build): the box centres of the last two checks; out: c.
        centre: wp.array(dtype=vec3),
        # Carried from check to check: F (fast_capacity + 1 slots), its size, and a flag per mass.
        fast: wp.array(dtype=wp.int32),
        fast_count: wp.array(dtype=wp.int32),
        is_fast: wp.array(dtype=wp.int32),
        # Out:
        stale_out: wp.array(dtype=wp.int32),
    ):
        k = int(0)
        while k < fast_count[0]:  # the last check's flags, the only ones set
            is_fast[fast[k]] = 0
            k += 1
        c = dtype(2.0) * centre[0] - centre[1]
        half_sq = dtype(0.25) * skin * skin
        lo = x_in[0] - x_built[0]
        hi = lo
        slow = dtype(0.0)  # the largest r^2 below half_sq
        least = dtype(wp.inf)  # the smallest r^2 of the masses in F, at fast[least_at]
        least_at = int(0)
        count = int(0)
        # Two masses a round, each into its own box and largest r^2 (merged after the loop): each minimum and maximum
        # waits for the one before it, and two chains of them overlap (docs/benchmarks.md). F keeps the masses'
        # index order.
        lo2 = lo
        hi2 = hi
        slow2 = dtype(0.0)
        masses = x_in.shape[0]
        i = int(0)
        while i < masses:
            i2 = wp.min(i + 1, masses - 1)  # past the end: the last mass again, which changes no bound below
            d = x_in[i] - x_built[i]
            d2 = x_in[i2] - x_built[i2]
            lo = lower(lo, d)
            hi = upper(hi, d)
            lo2 = lower(lo2, d2)
            hi2 = upper(hi2, d2)
            e = d - c
            q = wp.dot(e, e)
            e2 = d2 - c
            q2 = wp.dot(e2, e2)
            if q >= half_sq or q2 >= half_sq:  # rare: a branch that is predicted
                if q >= half_sq:
                    count, least, least_at = add_fast(fast, i, q, count, least, least_at)
                else:
                    slow = wp.where(q > slow, q, slow)
                if i2 > i:
                    if q2 >= half_sq:
                        count, least, least_at = add_fast(fast, i2, q2, count, least, least_at)
                    else:
                        slow2 = wp.where(q2 > slow2, q2, slow2)
            else:
                slow = wp.where(q > slow, q, slow)
                slow2 = wp.where(q2 > slow2, q2, slow2)
            i += 2
        lo = lower(lo, lo2)
        hi = upper(hi, hi2)
        slow = wp.where(slow2 > slow, slow2, slow)
        centre[1] = centre[0]
        centre[0] = dtype(0.5) * (lo + hi)
        centre[2] = c
        stale = 0
        if wp.length_sq(hi - lo) < skin * skin:
            count = 0
        else:
            if count >= 1 and count <= wp.static(fast_capacity + 1):
                if wp.sqrt(least) + wp.sqrt(slow) < skin:  # the slowest of F can stay with the others
                    count -= 1
                    fast[least_at] = fast[count]
            if count > wp.static(fast_capacity):
                stale = 1
                count = 0
        k = int(0)
        while k < count:
            is_fast[fast[k]] = 1
            k += 1
        fast_count[0] = count
        stale_out[0] = stale

    return stale_list


@functools.cache
def fast_pairs_kernel(dtype, *, has_pins: bool = True):
    """One-thread kernel adding the pushes of every pair with a mass in F (``stale_list_kernel``) into ``acc``.

    For the pushes of :func:`listed_self_collision_kernel`, which skips these pairs, launched before it (it moves each
    mass by what ``acc`` holds when its row is done). Each pair of two F masses once, from the first in ``fast``;
    the other masses j of the copy through the build's cells around (p_i - c): j is within reach of i only if
    |(p_i - c) - x_built_j| <= |p_i - p_j| + |d_j - c| < reach + skin, within the build's radius, so x_built_j lies
    in the 3 x 3 rows around the cell of (p_i - c) and within two (half-width) cells of it along x
    (kernels/neighbour_list.py; clamping x to the grid keeps that). The stencil pairs (x + 1, y), (x, y + 1) are
    left to the row kernel, as for the other masses. Each pair tests its distance first, as in the listed pass
    (:func:`near_func`); the kernel's cost per mass in F is in docs/benchmarks.md.
    """
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    push = push_func(dtype)
    near = near_func(dtype)
    add_pair = add_pair_func(dtype, has_pins=has_pins)
    cell_of = cell_func(dtype)

    @wp.func
    def not_stencil(i: int, j: int, nw: int):
        return not stencil_pair(wp.min(i, j), wp.max(i, j), nw)

    @wp.kernel(module="unique")
    def fast_pairs(
        # Model:
        nw: int,
        n: int,  # masses per copy
        pinned: wp.array(dtype=wp.int32),
        thickness: dtype,
        # The build's cells:
        gx: int,
        cell_rows: int,
        inv_width: vec3,
        lo: wp.array(dtype=vec3),
        cell_start: wp.array(dtype=int),
        cell_sorted: wp.array(dtype=int),
        # F, and the centre its displacements were measured from (centre[2]):
        centre: wp.array(dtype=vec3),
        fast: wp.array(dtype=wp.int32),
        fast_count: wp.array(dtype=wp.int32),
        is_fast: wp.array(dtype=wp.int32),
        # State in:
        x_in: wp.array(dtype=vec3),
        # Out (added to):
        acc: wp.array(dtype=vec4),
    ):
        count = fast_count[0]
        reach = dtype(2.0) * thickness
        a = int(0)
        while a < count:
            i = int(fast[a])
            copy = i // n
            first = copy * n
            p = x_in[i]
            b = a + 1
            while b < count:
                j = int(fast[b])
                q = x_in[j]
                if near(p, q, reach):
                    if j >= first and j < first + n and not_stencil(i, j, nw):  # the same copy, without a division
                        add_pair(pinned, first, i, j, push(p, q, reach), acc)
                b += 1
            cq = cell_of(p - centre[2], lo[0], inv_width, gx, copy)
            for r in range(9):
                span = row_range(cell_start, cq, r // 3 - 1, r % 3 - 1, gx, cell_rows)
                m = span[0]
                while m < span[1]:
                    j = cell_sorted[m]
                    q = x_in[j]
                    if near(p, q, reach):
                        if is_fast[j] == 0 and not_stencil(i, j, nw):  # F masses (i too) done above
                            add_pair(pinned, first, i, j, push(p, q, reach), acc)
                    m += 1
            a += 1

    return fast_pairs
