"""What the gather kernels of a regular cloth grid compute at one mass (kernels/grid_step.py): the positions they
read, the Verlet step of a mass with its springs and colliders, and Provot's correction, in the forms the passes
need (neighbour tests or none; the state read through its pointer in the forward passes, through Warp's indexing
where the tape differentiates them).
"""


import functools
import warp as wp

from .collide import colliders_func, colliders_struct
from .integrate import KS_SCALES, hooke_func
from .provot import MAX_STRETCH, share_func, weight_func
from .stencil import DIRECTION_OFFSETS, neighbour_test_func, pinned_func, stencil_inside, vector_type

vec6 = functools.cache(lambda dtype: wp.types.vector(6, dtype))


@functools.cache
def rest_length_func(dtype, *, uniform_rest: bool):
    """``rest(rest_length, rest_uniform, d, anchor)``: the rest length of the spring ``anchor`` holds in direction d."""

    @wp.func
    def rest(rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), d: int, anchor: int):
        if wp.static(uniform_rest):
            return rest_uniform[d]
        return rest_length[d, anchor]

    return rest


@functools.cache
def position_func(dtype, *, direct: bool = False):
    """``position(xs, j)``: the position ``j`` of the state array ``xs``.

    ``direct``: read through the array's pointer. Warp's array indexing wraps a negative index and multiplies by
    the array's run-time stride in 64 bits, about eight instructions a read; a pointer offset is one, and the
    compiler folds the neighbours' constant offsets into the loads (forward kernels only: a native read has no
    adjoint)."""
    vec3 = vector_type(dtype)

    @wp.func
    def vector(xs: wp.array(dtype=vec3), j: int):
        return xs[j]

    return direct_read_func(dtype) if direct else vector


VOLATILE_READ = "const volatile auto* p = xs.data + j; return {p->c[0], p->c[1], p->c[2]};"


@functools.cache
def direct_read_func(dtype, *, again: bool = False):
    """``read(xs, j)``: ``xs[j]`` of a contiguous array of vectors, through its pointer (see :func:`position_func`).

    ``again``: a volatile read, which the compiler may neither merge with an earlier read of the same position nor
    move: for code that reads positions a second time on a rare path, so that the first reads' values need not be
    kept live until then (see :func:`provot_mean_two_step_func`)."""
    vec3 = vector_type(dtype)

    @wp.func_native("return xs.data[j];")
    def read(xs: wp.array(dtype=vec3), j: int) -> vec3: ...

    @wp.func_native(VOLATILE_READ)
    def read_again(xs: wp.array(dtype=vec3), j: int) -> vec3: ...

    return read_again if again else read


@functools.cache
def state_access_funcs(dtype, *, direct: bool):
    """``(read, write)``: ``read(xs, j)`` is ``xs[j]`` and ``write(xs, j, value)`` sets it, for the state's arrays of
    vectors; ``direct``: through the array's pointer (:func:`position_func`; forward kernels only)."""
    vec3 = vector_type(dtype)

    @wp.func
    def write(xs: wp.array(dtype=vec3), j: int, value: vec3):
        xs[j] = value

    @wp.func_native("xs.data[j] = value;")
    def write_direct(xs: wp.array(dtype=vec3), j: int, value: vec3): ...

    return position_func(dtype, direct=direct), write_direct if direct else write


@functools.cache
def advance_func(dtype, directions: tuple[int, ...], *, uniform_rest: bool, plane: bool, sphere: bool,
                 split: bool = False, interior: bool = False, direct: bool = False, reciprocal_root: bool = False):
    """``advance(xs, c, xi, vi, px, py, nw, nh, i, copy, ...) -> (x, v)``: one free mass's step, gravity and the
    springs of ``directions``, Verlet, then the plane and the sphere where set.

    ``xs`` holds the positions, mass (px, py) at ``c`` (its index in the state of all copies); ``i`` is the mass's
    index in one copy (rest lengths), ``copy`` its copy (material).

    ``interior``: for masses where ``stencil_inside`` holds, which need no test of their neighbours; ``split``: test
    that once per mass and take the ``interior`` form where it holds (the same sums in the same order, so the same
    result bit for bit; the forward passes). ``direct``: ``xs`` is read through its pointer (:func:`position_func`);
    ``reciprocal_root``: the springs in :func:`~warpcloth.kernels.integrate.hooke_func`'s reciprocal-root form
    (:func:`reciprocal_root_springs`).
    """
    vec3 = vector_type(dtype)
    Colliders = colliders_struct(dtype)
    if split:
        checked, inner = (advance_func(dtype, directions, uniform_rest=uniform_rest, plane=plane, sphere=sphere,
                                       interior=inside, direct=direct, reciprocal_root=reciprocal_root)
                          for inside in (False, True))

        @wp.func
        def advance_split(xs: wp.array(dtype=vec3), c: int, xi: vec3, vi: vec3, px: int, py: int, nw: int, nh: int,
                          i: int, copy: int, rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype),
                          ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype),
                          gravity: vec3, dt: dtype, colliders: Colliders, plane_friction: wp.array(dtype=dtype),
                          sphere_friction: wp.array(dtype=dtype)):
            if stencil_inside(px, py, nw, nh):
                return inner(xs, c, xi, vi, px, py, nw, nh, i, copy, rest_length, rest_uniform, ks, damping, mass,
                             gravity, dt, colliders, plane_friction, sphere_friction)
            return checked(xs, c, xi, vi, px, py, nw, nh, i, copy, rest_length, rest_uniform, ks, damping, mass,
                           gravity, dt, colliders, plane_friction, sphere_friction)

        return advance_split

    hooke = hooke_func(dtype, branch_free=interior, reciprocal_root=reciprocal_root)
    position = position_func(dtype, direct=direct)
    rest = rest_length_func(dtype, uniform_rest=uniform_rest)
    resolve_colliders = colliders_func(dtype, plane=plane, sphere=sphere)
    has_neighbour = neighbour_test_func(interior)

    @wp.func
    def advance(xs: wp.array(dtype=vec3), c: int, xi: vec3, vi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                copy: int, rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), ks: wp.array(dtype=dtype),
                damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype), gravity: vec3, dt: dtype,
                colliders: Colliders, plane_friction: wp.array(dtype=dtype), sphere_friction: wp.array(dtype=dtype)):
        m = mass[copy]
        k = ks[copy]
        f = gravity * m
        for s in range(wp.static(len(directions))):
            d = wp.static(directions[s])
            dx = wp.static(DIRECTION_OFFSETS[directions[s]][0])
            dy = wp.static(DIRECTION_OFFSETS[directions[s]][1])
            kd = k * dtype(wp.static(KS_SCALES[directions[s]]))
            if has_neighbour(px + dx, py + dy, nw, nh):  # i anchors the spring towards (px+dx, py+dy)
                f += hooke(xi, position(xs, c + dy * nw + dx), rest(rest_length, rest_uniform, d, i), kd)
            if has_neighbour(px - dx, py - dy, nw, nh):  # i is the far end of the spring anchored at (px-dx, py-dy)
                f += hooke(xi, position(xs, c - dy * nw - dx), rest(rest_length, rest_uniform, d, i - dy * nw - dx),
                           kd)
        # Sum the small terms first: they are far below the scale of x (kernels/integrate.py).
        v = (dtype(1.0) - damping[copy]) * vi + f * (dt * dt / m)
        x = xi + v
        if wp.static(plane or sphere):
            x, v = resolve_colliders(x, v, xi, copy, colliders, plane_friction, sphere_friction)
        return x, v

    return advance


@functools.cache
def spring_correction_func(dtype, *, has_pins: bool):
    """``correction(e, limit, pinned, j) -> (delta, weight)`` for a spring from a free mass to mass j along ``e``
    longer than ``limit``: the mass's share of bringing it back to ``limit`` (all of it if j is pinned, else half)
    and its weight in the mean (kernels/provot.py ``weight_func``); ``(0, 0)`` for one that is not."""
    vec3 = vector_type(dtype)
    share_of = share_func(dtype)
    is_pinned = pinned_func(has_pins)
    weight = weight_func(dtype)

    @wp.func
    def correction(e: vec3, limit: dtype, pinned: wp.array(dtype=wp.int32), j: int):
        # Most springs are not over-stretched: rule them out without a square root (0.99: a rounding margin, the
        # exact test follows).
        if wp.dot(e, e) > dtype(0.99) * limit * limit:
            length = wp.length(e)
            w = weight(length, limit)
            if length > limit:
                return e * (share_of(is_pinned(pinned, j)) * (length - limit) / length), w
            return vec3(dtype(0.0)), w
        return vec3(dtype(0.0)), dtype(0.0)

    return correction


@functools.cache
def spring_correction_at_func(dtype, read, *, uniform_rest: bool, has_pins: bool):
    """``correction_at(xs, c, xi, nw, i, d, s, dx, dy, rest_length, rest_uniform, pinned) -> (delta, n)``:
    :func:`spring_correction_func` for the spring of direction d, offset (dx, dy), that mass i (at ``c`` in ``xs``,
    position ``xi``) anchors (``s = 1``) or is the far end of (``s = -1``), its other end's position read with
    ``read`` (a :func:`position_func` or :func:`direct_read_func`)."""
    vec3 = vector_type(dtype)
    correction = spring_correction_func(dtype, has_pins=has_pins)
    rest = rest_length_func(dtype, uniform_rest=uniform_rest)

    @wp.func
    def correction_at(xs: wp.array(dtype=vec3), c: int, xi: vec3, nw: int, i: int, d: int, s: int, dx: int, dy: int,
                      rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype),
                      pinned: wp.array(dtype=wp.int32)):
        j = i + s * (dy * nw + dx)
        anchor = i
        if s < 0:
            anchor = j
        e = read(xs, c + s * (dy * nw + dx)) - xi
        return correction(e, dtype(MAX_STRETCH) * rest(rest_length, rest_uniform, d, anchor), pinned, j)

    return correction_at


@functools.cache
def provot_mean_func(dtype, *, uniform_rest: bool, has_pins: bool, split: bool = False, interior: bool = False,
                     direct: bool = False):
    """``provot_mean(xs, c, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned) -> delta``: the mean
    correction of a free mass's over-stretched springs, its divisor continuous (kernels/provot.py; zero if none),
    positions read, and ``split`` and ``interior`` meant, as in :func:`advance_func`; ``split`` takes
    :func:`provot_mean_two_step_func`'s forms."""
    vec3 = vector_type(dtype)
    if split:
        checked, inner = (provot_mean_two_step_func(dtype, uniform_rest=uniform_rest, has_pins=has_pins,
                                                    direct=direct, interior=inside) for inside in (False, True))

        @wp.func
        def provot_mean_split(xs: wp.array(dtype=vec3), c: int, xi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                              rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype),
                              pinned: wp.array(dtype=wp.int32)):
            if stencil_inside(px, py, nw, nh):
                return inner(xs, c, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
            return checked(xs, c, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)

        return provot_mean_split

    sums = provot_sums_func(dtype, uniform_rest=uniform_rest, has_pins=has_pins, interior=interior, direct=direct)

    @wp.func
    def provot_mean(xs: wp.array(dtype=vec3), c: int, xi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                    rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32)):
        total, weights = sums(xs, c, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
        # The mean with kernels/provot.py's continuous divisor: zero where no spring is over its limit.
        return total / wp.max(weights, dtype(1.0))

    return provot_mean


@functools.cache
def provot_sums_func(dtype, *, uniform_rest: bool, has_pins: bool, interior: bool = False, direct: bool = False):
    """``provot_sums(xs, c, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned) -> (total, weights)``: the
    summed corrections of a free mass's springs and their summed weights in the mean (kernels/provot.py), which
    :func:`provot_mean_func` divides (arguments as for it); the hand-written adjoint (kernels/grid_adjoint.py)
    needs both."""
    vec3 = vector_type(dtype)
    has_neighbour = neighbour_test_func(interior)
    correction_at = spring_correction_at_func(dtype, position_func(dtype, direct=direct), uniform_rest=uniform_rest,
                                              has_pins=has_pins)

    @wp.func
    def provot_sums(xs: wp.array(dtype=vec3), c: int, xi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                    rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), pinned: wp.array(dtype=wp.int32)):
        total = vec3(dtype(0.0))
        weights = dtype(0.0)
        for d in range(wp.static(len(DIRECTION_OFFSETS))):
            dx = wp.static(DIRECTION_OFFSETS[d][0])
            dy = wp.static(DIRECTION_OFFSETS[d][1])
            for sign in range(2):
                s = 1 - 2 * sign  # +1: i anchors the spring; -1: i is its far end
                if has_neighbour(px + s * dx, py + s * dy, nw, nh):
                    delta, n = correction_at(xs, c, xi, nw, i, d, s, dx, dy, rest_length, rest_uniform, pinned)
                    total += delta
                    weights += n
        return total, weights

    return provot_sums


# (dx, dy) of the six directions, for a loop over them at run time.
DIRECTION_DX = wp.constant(wp.types.vector(6, wp.int32)(*(d[0] for d in DIRECTION_OFFSETS)))
DIRECTION_DY = wp.constant(wp.types.vector(6, wp.int32)(*(d[1] for d in DIRECTION_OFFSETS)))


@functools.cache
def provot_mean_two_step_func(dtype, *, uniform_rest: bool, has_pins: bool, direct: bool, interior: bool):
    """The forward passes' forms of :func:`provot_mean_func` (``interior``: for a mass with every neighbour in the
    grid; else for any mass): the edge form's result bit for bit, in two steps.

    First a test of every spring against a bound just below the edge form's first test, as a running maximum:
    most masses have no spring near its limit, and for them the result is zero. Only a mass with one goes on to
    the edge form's sums, in a loop over the springs that reads the positions again (from the cache, through a
    volatile read where ``direct``). Without ``interior`` (masses near the edges) only that second step runs. The
    rereads are volatile so that the compiler keeps none of the first step's twelve positions live into the second,
    which would cost registers, and with them resident threads, on every mass for the sake of a few (docs/gpu.md).
    """
    vec3 = vector_type(dtype)
    position = position_func(dtype, direct=direct)
    reread = direct_read_func(dtype, again=True) if direct else position
    has_neighbour = neighbour_test_func(interior)
    correction_at = spring_correction_at_func(dtype, reread, uniform_rest=uniform_rest, has_pins=has_pins)
    rest = rest_length_func(dtype, uniform_rest=uniform_rest)
    # The edge form's first test (squared length > 0.99 * limit^2), with a margin of 1% for the different rounding:
    # every spring that the edge form could correct passes it.
    near = dtype(0.98 * MAX_STRETCH * MAX_STRETCH)

    @wp.func
    def edge_form_sums(xs: wp.array(dtype=vec3), c: int, xi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                       rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype),
                       pinned: wp.array(dtype=wp.int32)):
        # provot_mean_func's arithmetic, in its order (directions, then the anchor before the far end).
        total = vec3(dtype(0.0))
        weights = dtype(0.0)
        k = int(0)
        while k < 12:
            d = k // 2
            s = 1 - 2 * (k - 2 * d)
            dx = DIRECTION_DX[d]
            dy = DIRECTION_DY[d]
            if has_neighbour(px + s * dx, py + s * dy, nw, nh):
                delta, n = correction_at(xs, c, xi, nw, i, d, s, dx, dy, rest_length, rest_uniform, pinned)
                total += delta
                weights += n
            k += 1
        # The mean with kernels/provot.py's continuous divisor: zero where no spring is over its limit.
        return total / wp.max(weights, dtype(1.0))

    @wp.func
    def provot_mean_two_step(xs: wp.array(dtype=vec3), c: int, xi: vec3, px: int, py: int, nw: int, nh: int, i: int,
                             rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype),
                             pinned: wp.array(dtype=wp.int32)):
        if wp.static(not interior):
            # Masses near the edges, a few in a large grid: the second step alone, which needs the fewest registers.
            return edge_form_sums(xs, c, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
        # How far the nearest spring is past the first step's bound (> 0: it may be over-stretched).
        worst = dtype(-1.0)
        for d in range(wp.static(len(DIRECTION_OFFSETS))):
            dx = wp.static(DIRECTION_OFFSETS[d][0])
            dy = wp.static(DIRECTION_OFFSETS[d][1])
            for sign in range(2):  # every neighbour is in the grid here (interior)
                s = 1 - 2 * sign
                anchor = i
                if s < 0:
                    anchor = i + s * (dy * nw + dx)
                r = rest(rest_length, rest_uniform, d, anchor)
                e = position(xs, c + s * (dy * nw + dx)) - xi
                worst = wp.max(worst, wp.dot(e, e) - near * r * r)
        if worst > dtype(0.0):
            return edge_form_sums(xs, c, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
        return vec3(dtype(0.0))

    return provot_mean_two_step


def reciprocal_root_springs(dtype, fast_math: bool) -> bool:
    """Whether a forward kernel takes the reciprocal-root form of the spring force (kernels/integrate.py
    ``hooke_func``): in float32 with fast math, whose trajectories differ from the exact ones by rounding anyway.
    Float64 keeps the exact form, so that CUDA and the CPU agree to its rounding."""
    return fast_math and dtype == wp.float32
