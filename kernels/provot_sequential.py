"""Provot's constraint as CS184 applies it: spring by spring, in CS184's order, in place; and its adjoint.

CS184 walks its spring list (``ClothGrid.spring_list``: by anchoring mass, then by direction in the order of
``SPRING_DIRECTIONS``) and moves the ends of every spring longer than 1.1 * rest back to that length, half each, or
all of it on the free end where the other is pinned; a later spring sees the positions the earlier ones left. The
order is part of the model: the result is not the mean form's (kernels/provot.py), so one thread walks a whole
cloth copy (``dim = copies``). It is device-agnostic Warp code: on CUDA it runs too, one thread per copy.

The walk goes over the grid stencil, mass by mass in index order and the six directions in table order, which is
the spring list's order. A list of springs would cost an index load per spring, and on the CPU the walk costs about
a third of such a list's. Every direction points to a lower index (kernels/stencil.py), so a mass is first touched
at its own turn: it is read there from ``x_in`` and written once its springs are done, its neighbours are read from
``x_out``, and no copy of the state comes first. ``x_out`` must not be ``x_in``. A correction moves the
displacement with the position (``v = x - x_last``: CS184 keeps ``x_last``), so ``v_out = v_in + x_out - x_in``.

The in-place walk has no generated adjoint worth having (each correction overwrites what the next reads), so it
has a hand-written one. A correction depends only on the spring's vector ``d = x_b - x_a`` just before it, so the
forward pass can record ``d`` of every spring (``record=True``) and the adjoint walks back, masses in reverse
order and directions last to first, carrying the positions' adjoints back through each correction:

    x_a' = x_a + s_a g(d),  x_b' = x_b - s_b g(d),  g(d) = d (1 - limit / |d|)  where |d| > limit,

with shares ``(s_a, s_b)`` of (1/2, 1/2), (0, 1) or (1, 0) by which end is pinned. The Jacobian of ``g`` is
``(1 - limit / L) I + (limit / L) u u^T`` (``L = |d|``, ``u = d / L``), symmetric, so with
``adj_d = J (s_a adj_a' - s_b adj_b')`` the adjoints before the correction are ``adj_a = adj_a' - adj_d`` and
``adj_b = adj_b' + adj_d``. A spring at or below the limit is the identity; the recorded ``d`` takes the same branch
in both passes.
"""

import functools

import warp as wp

from .collide import colliders_func, colliders_struct
from .integrate import rest_lengths_type
from .provot import MAX_STRETCH
from .stencil import pinned_func, vector_type

# A spring whose squared length is at most this fraction of its squared limit is short of it whatever the rounding:
# such springs skip the square root (most springs, most steps), as in kernels/provot.py.
SQUARED_MARGIN = 0.99
DIRECTIONS = 6  # record slots per mass: one per direction of kernels/stencil.py SPRING_DIRECTIONS


@functools.cache
def shares_func(dtype):
    """``shares(pinned_a, pinned_b)``: the fractions of a spring's correction its two ends take."""
    vec2 = wp.types.vector(2, dtype)

    @wp.func
    def shares(pinned_a: int, pinned_b: int):
        if pinned_a != 0 and pinned_b != 0:
            return vec2(dtype(0.0), dtype(0.0))
        if pinned_a != 0:
            return vec2(dtype(0.0), dtype(1.0))
        if pinned_b != 0:
            return vec2(dtype(1.0), dtype(0.0))
        return vec2(dtype(0.5), dtype(0.5))

    return shares


@functools.cache
def adjoint_seed_func(dtype):
    """``seed(first, n, adj_x_out, adj_v_out, work)``: each position's adjoint at the end of a copy's walk, into
    ``work``. A pass writes ``v_out = v_in + x_out - x_in``, so ``x_out`` enters both outputs."""
    vec3 = vector_type(dtype)

    @wp.func
    def seed(first: int, n: int, adj_x_out: wp.array(dtype=vec3), adj_v_out: wp.array(dtype=vec3),
             work: wp.array(dtype=vec3)):
        for i in range(first, first + n):
            work[i] = adj_x_out[i] + adj_v_out[i]

    return seed


@functools.cache
def _spring_funcs(dtype, record: bool):
    vec3 = vector_type(dtype)
    shares = shares_func(dtype)

    @wp.func
    def correct(rest: dtype, pinned_a: int, pinned_b: int, b: int, slot: int, xa: vec3,
                x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3), record_out: wp.array(dtype=vec3)):
        # The spring (a, b), a's position in the register xa (returned, corrected), b's in x_out.
        d = x_out[b] - xa
        if wp.static(record):
            record_out[slot] = d
        limit = dtype(MAX_STRETCH) * rest
        if wp.dot(d, d) > dtype(SQUARED_MARGIN) * limit * limit:
            length = wp.length(d)
            if length > limit:
                share = shares(pinned_a, pinned_b)
                # CS184's arithmetic: the unit vector times the excess, times the share.
                u = d / length
                excess = length - limit
                if share[0] > dtype(0.0):
                    xa = xa + u * (share[0] * excess)
                if share[1] > dtype(0.0):
                    c = u * (share[1] * excess)
                    x_out[b] = x_out[b] - c
                    v_out[b] = v_out[b] - c
        return xa

    @wp.func
    def correct_adjoint(rest: dtype, pinned_a: int, pinned_b: int, b: int, d: vec3, wa: vec3,
                        work: wp.array(dtype=vec3)):
        # The spring's correction walked back: a's adjoint in the register wa (returned), b's in work.
        limit = dtype(MAX_STRETCH) * rest
        if wp.dot(d, d) > dtype(SQUARED_MARGIN) * limit * limit:
            length = wp.length(d)
            if length > limit:
                share = shares(pinned_a, pinned_b)
                g = wa * share[0] - work[b] * share[1]
                u = d / length
                r = limit / length
                adj_d = g * (dtype(1.0) - r) + u * (r * wp.dot(u, g))
                wa = wa - adj_d
                work[b] = work[b] + adj_d
        return wa

    return correct, correct_adjoint


@functools.cache
def provot_sequential_kernel(dtype, *, has_pins: bool = True, record: bool = False, plane: bool = False,
                             sphere: bool = False):
    """The sequential pass, one cloth copy a thread (``dim = copies``).

    ``record``: write each spring's ``d`` before its correction to ``record_out[(copy * N + a) * 6 + direction]``
    (what the adjoint needs); otherwise ``record_out`` is not touched and may be any array of the type.
    ``plane``, ``sphere``: resolve these colliders first (kernels/collide.py ``colliders_func``), each mass at its
    turn, where the walk first reads it: the same as a collider pass before the walk, without the pass. Otherwise
    ``x_last``, ``colliders`` and the frictions are not read. ``has_pins``: without pins no pin flag is read.
    """
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    correct, _ = _spring_funcs(dtype, record)
    collide = colliders_func(dtype, plane=plane, sphere=sphere)

    @wp.kernel(module="unique", enable_backward=False)
    def provot_sequential(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array(dtype=rest_lengths_type(dtype)),  # (N,) the six rest lengths of each mass
        pinned: wp.array(dtype=wp.int32),  # (N,)
        colliders: colliders_struct(dtype),
        plane_friction: wp.array(dtype=dtype),  # (copies,)
        sphere_friction: wp.array(dtype=dtype),  # (copies,)
        # State in:
        x_last: wp.array(dtype=vec3),  # positions before the step (the colliders' friction)
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
        record_out: wp.array(dtype=vec3),  # (copies * N * 6,) with ``record``
    ):
        copy = wp.tid()
        first = copy * nw * nh
        for py in range(nh):
            for px in range(nw):
                i = py * nw + px
                a = first + i
                x0 = x_in[a]
                v0 = v_in[a]
                p = is_pinned(pinned, i)
                if wp.static(plane or sphere) and p == 0:
                    x0, v0 = collide(x0, v0, x_last[a], copy, colliders, plane_friction, sphere_friction)
                xa = x0
                rest = rest_length[i]
                slot = a * 6
                # SPRING_DIRECTIONS' order: (x - 1, y), (x, y - 1), (x - 1, y - 1), (x + 1, y - 1), (x - 2, y),
                # (x, y - 2).
                if px >= 1:
                    xa = correct(rest[0], p, is_pinned(pinned, i - 1), a - 1, slot, xa, x_out, v_out, record_out)
                if py >= 1:
                    xa = correct(rest[1], p, is_pinned(pinned, i - nw), a - nw, slot + 1, xa, x_out, v_out,
                                 record_out)
                    if px >= 1:
                        xa = correct(rest[2], p, is_pinned(pinned, i - nw - 1), a - nw - 1, slot + 2, xa, x_out,
                                     v_out, record_out)
                    if px + 1 < nw:
                        xa = correct(rest[3], p, is_pinned(pinned, i - nw + 1), a - nw + 1, slot + 3, xa, x_out,
                                     v_out, record_out)
                if px >= 2:
                    xa = correct(rest[4], p, is_pinned(pinned, i - 2), a - 2, slot + 4, xa, x_out, v_out, record_out)
                if py >= 2:
                    xa = correct(rest[5], p, is_pinned(pinned, i - 2 * nw), a - 2 * nw, slot + 5, xa, x_out, v_out,
                                 record_out)
                x_out[a] = xa
                v_out[a] = v0 + (xa - x0)

    return provot_sequential


@functools.cache
def provot_sequential_adjoint_kernel(dtype, *, has_pins: bool = True):
    """The adjoint of :func:`provot_sequential_kernel` from its record, one copy a thread.

    ``work`` is scratch of the state's size: the adjoint of each position as the walk goes back. The adjoints of the
    inputs are added to ``adj_x_in`` and ``adj_v_in``, as the tape accumulates them.
    """
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    _, correct_adjoint = _spring_funcs(dtype, False)
    seed = adjoint_seed_func(dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def provot_sequential_adjoint(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array(dtype=rest_lengths_type(dtype)),
        pinned: wp.array(dtype=wp.int32),
        # The forward pass's record, and the adjoints of its outputs:
        record: wp.array(dtype=vec3),
        adj_x_out: wp.array(dtype=vec3),
        adj_v_out: wp.array(dtype=vec3),
        # Scratch:
        work: wp.array(dtype=vec3),
        # Out (added to):
        adj_x_in: wp.array(dtype=vec3),
        adj_v_in: wp.array(dtype=vec3),
    ):
        copy = wp.tid()
        first = copy * nw * nh
        seed(first, nw * nh, adj_x_out, adj_v_out, work)
        for ry in range(nh):
            py = nh - 1 - ry
            for rx in range(nw):
                px = nw - 1 - rx
                i = py * nw + px
                a = first + i
                wa = work[a]  # with what the springs of later masses sent back to a
                rest = rest_length[i]
                p = is_pinned(pinned, i)
                slot = a * 6
                if py >= 2:
                    wa = correct_adjoint(rest[5], p, is_pinned(pinned, i - 2 * nw), a - 2 * nw, record[slot + 5], wa,
                                         work)
                if px >= 2:
                    wa = correct_adjoint(rest[4], p, is_pinned(pinned, i - 2), a - 2, record[slot + 4], wa, work)
                if py >= 1:
                    if px + 1 < nw:
                        wa = correct_adjoint(rest[3], p, is_pinned(pinned, i - nw + 1), a - nw + 1, record[slot + 3],
                                             wa, work)
                    if px >= 1:
                        wa = correct_adjoint(rest[2], p, is_pinned(pinned, i - nw - 1), a - nw - 1, record[slot + 2],
                                             wa, work)
                    wa = correct_adjoint(rest[1], p, is_pinned(pinned, i - nw), a - nw, record[slot + 1], wa, work)
                if px >= 1:
                    wa = correct_adjoint(rest[0], p, is_pinned(pinned, i - 1), a - 1, record[slot], wa, work)
                # Mass a is first read at its own turn of the forward walk: wa is now the adjoint of x_in[a].
                adj_x_in[a] = adj_x_in[a] + wa - adj_v_out[a]
                adj_v_in[a] = adj_v_in[a] + adj_v_out[a]

    return provot_sequential_adjoint
