"""Self-collision as CS184 does it: CS184's spatial map, then mass by mass in place; and its adjoint.

CS184 first puts every mass into a box of ``3 * width / nw`` by ``3 * height / nh`` by the larger of the two (its
spatial map, built from the positions the stage starts from); only the masses of the same box are candidates, so
a pair within reach across a box's face is not seen. Then, mass by mass in index order, each mass within
``2 * thickness`` of the mass pushes it away by ``2 * thickness - distance``, and the mass moves by the mean of its
pushes divided by the substeps, in place: a later mass sees where the earlier ones moved. This is that loop, one
cloth copy a thread (``dim = copies``), in device-agnostic Warp code. The one departure, as everywhere in
warpcloth: a pinned mass is not pushed (it still pushes the others).

A mass moves only at its own turn, so at mass i's turn a mass j < i is where its turn left it (``x_out``) and a mass
j > i where the stage started (``x_in``): the kernel reads each from there and copies nothing first. ``x_out`` must
not be ``x_in``. As in every pass, ``v_out = v_in + x_out - x_in``.

The map is a table of chained buckets (``table`` heads, a chain link a mass), written to arrays the caller keeps:
the adjoint walks the same candidates. The adjoint walks the masses back from the last, with the positions each
turn saw (the earlier masses at ``x_out``, the later ones at ``x_in``), which the tape keeps. A pushed mass moved by
``(1 / (count * substeps)) * sum_j p(x_i - x_j)`` with ``p(r) = r (2 t / |r| - 1)`` for ``0 < |r| < 2 t``, whose
Jacobian is ``(2 t / L - 1) I - (2 t / L) u u^T`` (``L = |r|``, ``u = r / L``), symmetric: mass i's adjoint ``w``
sends ``q_j = J_j w / (count * substeps)`` to itself and ``-q_j`` to each j.
"""

import functools

import warp as wp

from .provot_sequential import adjoint_seed_func
from .stencil import pinned_func, vector_type

# Earlier masses a mass's list holds (see self_collision_sequential_kernel); a mass with more walks its whole chain.
NEAR_CAPACITY = 8


@wp.func
def box_hash(c: wp.vec3i, table: int):
    # The spatial map's bucket of a box: three large primes, xor-ed (Teschner et al. 2003), masked to the table (a
    # power of two: a mask, where an integer division would cost about as much as the rest of a mass's insertion).
    # Boxes that share a bucket are told apart by their coordinates: the hash decides the cost, not the candidates.
    return ((c[0] * 73856093) ^ (c[1] * 19349663) ^ (c[2] * 83492791)) & (table - 1)


@functools.cache
def _map_funcs(dtype):
    vec3 = vector_type(dtype)

    @wp.func
    def box_of(p: vec3, box: vec3):
        return wp.vec3i(int(wp.floor(p[0] / box[0])), int(wp.floor(p[1] / box[1])), int(wp.floor(p[2] / box[2])))

    @wp.func
    def seen_position(j: int, i: int, x_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3)):
        # Where mass j was at mass i's turn (both indices in the state's arrays).
        if j < i:
            return x_out[j]
        return x_in[j]

    @wp.func
    def push_of(r: vec3, reach: dtype):
        # CS184's test: within reach and not at the same point. Returns the push and whether there is one. Most
        # candidates are well out of reach: they are ruled out without the square root (1.01: a rounding margin).
        d2 = wp.dot(r, r)
        if d2 < dtype(1.01) * reach * reach:
            dist = wp.length(r)
            if dist < reach and dist > dtype(0.0):
                return r * ((reach - dist) / dist), True
        return vec3(dtype(0.0)), False

    return box_of, seen_position, push_of


@functools.cache
def self_collision_sequential_kernel(dtype, *, has_pins: bool = True):
    """The map and the pushes, one cloth copy a thread (``dim = copies``).

    Writes the map: ``boxes`` (each mass's box), ``bucket_head`` (``copies * table``: the last mass of each bucket,
    -1 for none) and ``bucket_next`` (the mass before it in its bucket, -1 for none); mass indices are the state's.
    ``near_count`` and ``near`` are scratch (``NEAR_CAPACITY`` slots a mass).

    A bucket's chain lists its masses last first, so a mass meets the later masses of its box first, down to
    itself. Those it measures from where they start; the earlier ones have moved at their turns, each by less than
    ``reach / substeps`` (the mean of pushes shorter than the reach, over the substeps). So an earlier mass that was
    farther than ``reach * (1 + 1 / substeps)`` from this one at its own turn is out of reach now, and one nearer
    listed itself then, in this mass's ``near`` slots: the mass walks its chain down to itself and then its list,
    not the rest of the chain (about half of it), unless more listed themselves than it holds. The pushes found
    are the same, and summed in the same order, as over the whole chain.
    """
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    box_of, _, push_of = _map_funcs(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def self_collision_sequential(
        # Model:
        n: int,  # masses a copy
        table: int,  # buckets a copy, a power of two
        pinned: wp.array(dtype=wp.int32),
        reach: dtype,  # 2 * thickness
        substeps: dtype,
        box: vec3,  # the map's box, scene units
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
        boxes: wp.array(dtype=wp.vec3i),  # (copies * n,)
        bucket_head: wp.array(dtype=int),  # (copies * table,)
        bucket_next: wp.array(dtype=int),  # (copies * n,)
        # Scratch:
        near_count: wp.array(dtype=int),  # (copies * n,)
        near: wp.array(dtype=int),  # (copies * n * NEAR_CAPACITY,)
    ):
        copy = wp.tid()
        first = copy * n
        heads = copy * table
        # 1%: a margin for the rounding of the positions the two distances are taken from.
        near_reach = reach * (dtype(1.0) + dtype(1.0) / substeps) * dtype(1.01)
        near2 = near_reach * near_reach
        for t in range(table):
            bucket_head[heads + t] = -1
        for k in range(n):
            i = first + k
            c = box_of(x_in[i], box)
            boxes[i] = c
            h = heads + box_hash(c, table)
            bucket_next[i] = bucket_head[h]
            bucket_head[h] = i
            near_count[i] = 0
        for k in range(n):
            i = first + k
            xi = x_in[i]
            free = is_pinned(pinned, k) == 0
            c = boxes[i]
            total = vec3(dtype(0.0))
            count = wp.int32(0)
            # The later masses, where they start; a near one gets this mass in its list (a pinned mass pushes too).
            j = bucket_head[heads + box_hash(c, table)]
            while j > i:
                r = xi - x_in[j]
                # Most of a chain's masses are far: the distance rules them out before their box is read (the
                # box tells the rare other box of the same bucket apart), and a mass in reach is near too.
                if wp.dot(r, r) < near2:
                    cj = boxes[j]
                    if cj[0] == c[0] and cj[1] == c[1] and cj[2] == c[2]:
                        listed = near_count[j]
                        if listed < NEAR_CAPACITY:
                            near[j * NEAR_CAPACITY + listed] = i
                        near_count[j] = listed + 1
                        if free:
                            push, hit = push_of(r, reach)
                            if hit:
                                total += push
                                count += 1
                j = bucket_next[j]
            if free:
                listed = near_count[i]
                if listed <= NEAR_CAPACITY:
                    # The earlier masses that listed themselves, where their turns left them, last first as in the
                    # chain.
                    for m in range(listed):
                        push, hit = push_of(xi - x_out[near[i * NEAR_CAPACITY + listed - 1 - m]], reach)
                        if hit:
                            total += push
                            count += 1
                else:
                    j = bucket_next[i]  # the rest of the chain: the earlier masses
                    while j >= 0:
                        cj = boxes[j]
                        if cj[0] == c[0] and cj[1] == c[1] and cj[2] == c[2]:
                            push, hit = push_of(xi - x_out[j], reach)
                            if hit:
                                total += push
                                count += 1
                        j = bucket_next[j]
            x_new = xi
            if count > 0:
                x_new = xi + total / (dtype(count) * substeps)
            x_out[i] = x_new
            v_out[i] = v_in[i] + (x_new - xi)

    return self_collision_sequential


@functools.cache
def self_collision_sequential_adjoint_kernel(dtype, *, has_pins: bool = True):
    """The adjoint of :func:`self_collision_sequential_kernel` over the map it wrote, one copy a thread.

    ``work`` is scratch of the state's size. The adjoints of the inputs are added to ``adj_x_in`` and ``adj_v_in``.
    """
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    _, seen_position, push_of = _map_funcs(dtype)
    seed = adjoint_seed_func(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def self_collision_sequential_adjoint(
        # Model:
        n: int,
        table: int,
        pinned: wp.array(dtype=wp.int32),
        reach: dtype,
        substeps: dtype,
        # The forward pass's map, its input and output, and the adjoints of its outputs:
        boxes: wp.array(dtype=wp.vec3i),
        bucket_head: wp.array(dtype=int),
        bucket_next: wp.array(dtype=int),
        x_in: wp.array(dtype=vec3),
        x_out: wp.array(dtype=vec3),
        adj_x_out: wp.array(dtype=vec3),
        adj_v_out: wp.array(dtype=vec3),
        # Scratch:
        work: wp.array(dtype=vec3),
        # Out (added to):
        adj_x_in: wp.array(dtype=vec3),
        adj_v_in: wp.array(dtype=vec3),
    ):
        copy = wp.tid()
        first = copy * n
        heads = copy * table
        seed(first, n, adj_x_out, adj_v_out, work)
        for m in range(n):
            k = n - 1 - m
            i = first + k
            if is_pinned(pinned, k) != 0:
                continue
            xi = x_in[i]
            c = boxes[i]
            head = bucket_head[heads + box_hash(c, table)]
            count = wp.int32(0)
            j = head
            while j >= 0:
                cj = boxes[j]
                if j != i and cj[0] == c[0] and cj[1] == c[1] and cj[2] == c[2]:
                    _, hit = push_of(xi - seen_position(j, i, x_in, x_out), reach)
                    if hit:
                        count += 1
                j = bucket_next[j]
            if count > 0:
                w = work[i]
                scale = dtype(1.0) / (dtype(count) * substeps)
                sent = vec3(dtype(0.0))
                j = head
                while j >= 0:
                    cj = boxes[j]
                    if j != i and cj[0] == c[0] and cj[1] == c[1] and cj[2] == c[2]:
                        r = xi - seen_position(j, i, x_in, x_out)
                        _, hit = push_of(r, reach)
                        if hit:
                            dist = wp.length(r)
                            u = r / dist
                            ratio = reach / dist
                            q = (w * (ratio - dtype(1.0)) - u * (ratio * wp.dot(u, w))) * scale
                            sent += q
                            work[j] = work[j] - q
                    j = bucket_next[j]
                work[i] = w + sent
        for k in range(n):
            i = first + k
            adj_x_in[i] = adj_x_in[i] + work[i] - adj_v_out[i]
            adj_v_in[i] = adj_v_in[i] + adj_v_out[i]

    return self_collision_sequential_adjoint
