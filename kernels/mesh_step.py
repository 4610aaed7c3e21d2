"""The gather kernels of a mesh cloth: a step in two passes over the vertices, each reading its incident springs.

A mesh has no stencil, so each vertex finds its springs in a per-vertex adjacency (CSR): vertex ``i``'s entries are
``ranges[i] = (begin, bending, passive, end)`` into ``other`` (the spring's other end, a vertex of the same copy)
and ``rest`` (the spring's rest length), ordered so that ``[begin, bending)`` holds the springs that pull with
``ks``, ``[bending, passive)`` those that pull with ``BENDING_KS_SCALE * ks``, and ``[passive, end)`` those of a
kind the scene disables, which only Provot constrains (CS184 constrains every spring). The spring forces read the
first two ranges, Provot all of them; neither reads a spring kind.

The passes are the grid's (kernels/grid_step.py), with the same arithmetic per spring: ``mesh_verlet_kernel``
(gravity, springs, Verlet with damping and, where no self-collision comes between, the plane and the sphere), then
``mesh_provot_kernel`` (every free vertex moved by the mean of its springs' corrections, then held out of the
sphere). Each spring is evaluated twice, once from each end, and every vertex writes only itself: no atomics, the
sums in a fixed order, the same on every device. A spring's force and correction are the grid's functions
(kernels/integrate.py ``hooke_func``, kernels/grid_mass.py ``spring_correction_func``), so they agree with the
grid's bit for bit; only the order in which a vertex sums them differs from the grid's, so a grid stepped as a mesh
follows the grid to rounding.

Masses are per vertex: ``mass[copy] * mass_weight[i]``, the copy's mean vertex mass times the vertex's share of it
(1 everywhere for a uniform mesh, which then reads no weights: ``uniform_mass``). Written for batches as the grid's
kernels are: thread ``tid`` is vertex ``tid % n`` of copy ``tid // n``; or, with ``walk`` (the CPU's forward
passes), one thread a copy walks its vertices in order: the CPU runs a launch's threads one after the other anyway,
and a thread's start (a call, its index) would otherwise be paid once a vertex.

Two loop forms: forward kernels walk each vertex's range in a loop of run-time length, reading the model's arrays
through their pointers (kernels/grid_mass.py ``position_func``); the differentiable solver's kernels (``unroll``:
the most entries a vertex has) unroll a loop of that static length with a test per entry, because Warp's adjoint
of a dynamic loop does not replay sums carried from one iteration to the next, and read through Warp's indexing,
which has an adjoint.
"""


import functools

import warp as wp

from .collide import colliders_func, colliders_struct, sphere_hold_func
from .grid_mass import position_func, spring_correction_func, state_access_funcs
from .integrate import hooke_func
from .provot import MAX_STRETCH
from .stencil import BENDING_KS_SCALE, pinned_func, vector_type

# Forward kernels declare the variables their loops change as int(0), for Warp.
# ruff: noqa: UP018, RUF046


def module_options(unroll: int) -> dict:
    """The kernels' module options: an adjoint only for the differentiable form (``unroll`` > 0), whose loop Warp
    must unroll whatever its length."""
    if unroll:
        return {"enable_backward": True, "max_unroll": max(16, unroll)}
    return {"enable_backward": False}


@functools.cache
def model_reads(dtype, *, direct: bool):
    """``(index, scalar, ranges)``: ``a[i]`` of an int32, a ``dtype`` and a vec4i array, through the array's pointer
    where ``direct`` (forward kernels), else through Warp's indexing."""

    @wp.func_native("return a.data[i];")
    def index_direct(a: wp.array(dtype=wp.int32), i: int) -> int: ...

    @wp.func_native("return a.data[i];")
    def scalar_direct(a: wp.array(dtype=dtype), i: int) -> dtype: ...

    @wp.func_native("return a.data[i];")
    def ranges_direct(a: wp.array(dtype=wp.vec4i), i: int) -> wp.vec4i: ...

    @wp.func
    def index(a: wp.array(dtype=wp.int32), i: int):
        return a[i]

    @wp.func
    def scalar(a: wp.array(dtype=dtype), i: int):
        return a[i]

    @wp.func
    def ranges(a: wp.array(dtype=wp.vec4i), i: int):
        return a[i]

    if direct:
        return index_direct, scalar_direct, ranges_direct
    return index, scalar, ranges


@functools.cache
def vertex_of_thread_func(batched: bool):
    """``vertex_of(tid, n) -> (copy, i)``: thread ``tid``'s copy and vertex; one copy needs no division."""

    @wp.func
    def vertex_of(tid: int, n: int):
        if wp.static(batched):
            copy = tid // n
            return copy, tid - copy * n
        return 0, tid

    return vertex_of


@functools.cache
def spring_forces_func(dtype, unroll: int):
    """``forces(f, xi, xs, base, other, rest, begin, end, k) -> f``: ``f`` plus the Hooke forces on a vertex at
    ``xi`` of its springs in ``[begin, end)`` (stiffness ``k``), the other ends read from ``xs`` at ``base +
    other[e]``. ``unroll``: a static loop of that many entries (see the module's docstring), else a loop of
    run-time length over arrays read through their pointers."""
    vec3 = vector_type(dtype)
    hooke = hooke_func(dtype)
    direct = unroll == 0
    position = position_func(dtype, direct=direct)
    index, scalar, _ = model_reads(dtype, direct=direct)

    @wp.func
    def forces_loop(f: vec3, xi: vec3, xs: wp.array(dtype=vec3), base: int, other: wp.array(dtype=wp.int32),
                    rest: wp.array(dtype=dtype), begin: int, end: int, k: dtype):
        e = begin
        while e < end:
            f += hooke(xi, position(xs, base + index(other, e)), scalar(rest, e), k)
            e += 1
        return f

    @wp.func
    def forces_unrolled(f: vec3, xi: vec3, xs: wp.array(dtype=vec3), base: int, other: wp.array(dtype=wp.int32),
                        rest: wp.array(dtype=dtype), begin: int, end: int, k: dtype):
        for s in range(wp.static(unroll)):
            e = begin + s
            if e < end:
                f += hooke(xi, position(xs, base + index(other, e)), scalar(rest, e), k)
        return f

    return forces_unrolled if unroll else forces_loop


@functools.cache
def provot_mean_func(dtype, *, has_pins: bool, unroll: int):
    """``provot_mean(xs, base, xi, other, rest, pinned, begin, end) -> delta``: the mean correction of the
    over-stretched springs in ``[begin, end)`` of a free vertex at ``xi`` (zero if none), each spring's correction
    the grid's (kernels/grid_mass.py ``spring_correction_func``), their mean taken as the grid takes it;
    ``unroll`` as for :func:`spring_forces_func`."""
    vec3 = vector_type(dtype)
    correction = spring_correction_func(dtype, has_pins=has_pins)
    direct = unroll == 0
    position = position_func(dtype, direct=direct)
    index, scalar, _ = model_reads(dtype, direct=direct)

    @wp.func
    def provot_loop(xs: wp.array(dtype=vec3), base: int, xi: vec3, other: wp.array(dtype=wp.int32),
                    rest: wp.array(dtype=dtype), pinned: wp.array(dtype=wp.int32), begin: int, end: int):
        total = vec3(dtype(0.0))
        weights = dtype(0.0)
        e = begin
        while e < end:
            j = index(other, e)
            delta, w = correction(position(xs, base + j) - xi, dtype(MAX_STRETCH) * scalar(rest, e), pinned, j)
            total += delta
            weights += dtype(w)
            e += 1
        # The divisor of kernels/grid_mass.py's mean: the corrections' summed weights, at least 1 (zero stays zero).
        return total / wp.max(weights, dtype(1.0))

    @wp.func
    def provot_unrolled(xs: wp.array(dtype=vec3), base: int, xi: vec3, other: wp.array(dtype=wp.int32),
                        rest: wp.array(dtype=dtype), pinned: wp.array(dtype=wp.int32), begin: int, end: int):
        total = vec3(dtype(0.0))
        weights = dtype(0.0)
        for s in range(wp.static(unroll)):
            e = begin + s
            if e < end:
                j = index(other, e)
                delta, w = correction(position(xs, base + j) - xi, dtype(MAX_STRETCH) * scalar(rest, e), pinned, j)
                total += delta
                weights += dtype(w)
        return total / wp.max(weights, dtype(1.0))

    return provot_unrolled if unroll else provot_loop


@functools.cache
def integrate_func(dtype, *, plane: bool, sphere: bool):
    """``integrate(x, vi, f, m, keep, dt, copy, colliders, plane_friction, sphere_friction) -> (x, v)``: a free
    vertex's Verlet step from its force ``f`` (``keep``: 1 - damping), then the plane and the sphere where set."""
    vec3 = vector_type(dtype)
    resolve_colliders = colliders_func(dtype, plane=plane, sphere=sphere)

    @wp.func
    def integrate(x: vec3, vi: vec3, f: vec3, m: dtype, keep: dtype, dt: dtype, copy: int,
                  colliders: colliders_struct(dtype), plane_friction: wp.array(dtype=dtype),
                  sphere_friction: wp.array(dtype=dtype)):
        # Sum the small terms first: they are far below the scale of x (kernels/integrate.py).
        v = keep * vi + f * (dt * dt / m)
        x_new = x + v
        if wp.static(plane or sphere):
            return resolve_colliders(x_new, v, x, copy, colliders, plane_friction, sphere_friction)
        return x_new, v

    return integrate


@functools.cache
def mesh_verlet_kernel(dtype, *, has_pins: bool, uniform_mass: bool, plane: bool, sphere: bool, batched: bool,
                       unroll: int = 0, walk: bool = False):
    """Kernel: gravity and the springs of every vertex, Verlet, then the plane and the sphere (CS184's order) where
    ``plane``/``sphere`` are set; over ``copies * n`` threads, or ``copies`` with ``walk``. A pinned vertex keeps its
    position with a zero displacement. ``unroll``: the differentiable form (the most springs a vertex has), else
    the forward form."""
    vec3 = vector_type(dtype)
    vertex_of = vertex_of_thread_func(batched)
    is_pinned = pinned_func(has_pins)
    direct = unroll == 0
    forces = spring_forces_func(dtype, unroll)
    read, write = state_access_funcs(dtype, direct=direct)
    _, scalar, ranges_of = model_reads(dtype, direct=direct)
    integrate = integrate_func(dtype, plane=plane, sphere=sphere)

    @wp.func
    def verlet_vertex(c: int, i: int, copy: int, ranges: wp.array(dtype=wp.vec4i), other: wp.array(dtype=wp.int32),
                      rest: wp.array(dtype=dtype), mass_weight: wp.array(dtype=dtype),
                      pinned: wp.array(dtype=wp.int32), gravity: vec3, dt: dtype, colliders: colliders_struct(dtype),
                      ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype), mass: wp.array(dtype=dtype),
                      plane_friction: wp.array(dtype=dtype), sphere_friction: wp.array(dtype=dtype),
                      x_in: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3),
                      v_out: wp.array(dtype=vec3)):
        x = read(x_in, c)
        v = vec3(dtype(0.0))
        if is_pinned(pinned, i) == 0:
            m = mass[copy]
            if wp.static(not uniform_mass):
                m = m * scalar(mass_weight, i)
            k = ks[copy]
            r = ranges_of(ranges, i)
            base = c - i
            f = gravity * m
            f = forces(f, x, x_in, base, other, rest, r[0], r[1], k)
            f = forces(f, x, x_in, base, other, rest, r[1], r[2], k * dtype(wp.static(BENDING_KS_SCALE)))
            x, v = integrate(x, read(v_in, c), f, m, dtype(1.0) - damping[copy], dt, copy, colliders,
                             plane_friction, sphere_friction)
        write(x_out, c, x)
        write(v_out, c, v)

    @wp.kernel(module="unique", module_options=module_options(unroll))
    def mesh_verlet(
        # Model:
        n: int,
        ranges: wp.array(dtype=wp.vec4i),
        other: wp.array(dtype=wp.int32),
        rest: wp.array(dtype=dtype),
        mass_weight: wp.array(dtype=dtype),
        pinned: wp.array(dtype=wp.int32),
        gravity: vec3,
        dt: dtype,
        colliders: colliders_struct(dtype),
        # Material, per copy:
        ks: wp.array(dtype=dtype),
        damping: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        plane_friction: wp.array(dtype=dtype),
        sphere_friction: wp.array(dtype=dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        if wp.static(walk):
            copy = wp.tid()
            i = int(0)
            while i < n:
                verlet_vertex(copy * n + i, i, copy, ranges, other, rest, mass_weight, pinned, gravity, dt, colliders,
                              ks, damping, mass, plane_friction, sphere_friction, x_in, v_in, x_out, v_out)
                i += 1
        else:
            tid = wp.tid()
            copy, i = vertex_of(tid, n)
            verlet_vertex(tid, i, copy, ranges, other, rest, mass_weight, pinned, gravity, dt, colliders, ks,
                          damping, mass, plane_friction, sphere_friction, x_in, v_in, x_out, v_out)

    return mesh_verlet


@functools.cache
def mesh_provot_kernel(dtype, *, has_pins: bool, sphere: bool, batched: bool, v_in_place: bool = False,
                       unroll: int = 0, walk: bool = False):
    """Kernel: Provot's constraint on every spring, each free vertex moved by the mean correction, then, with
    ``sphere``, onto the sphere if it is inside (kernels/collide.py ``sphere_hold_func``).

    ``v_in_place``: launched with ``v_out`` the same array as ``v_in``, which it reads and writes only where a
    vertex is corrected (a vertex's v is its own; never on a tape, which keeps each state). ``unroll``, ``walk`` as
    for :func:`mesh_verlet_kernel`."""
    vec3 = vector_type(dtype)
    vertex_of = vertex_of_thread_func(batched)
    is_pinned = pinned_func(has_pins)
    direct = unroll == 0
    provot_mean = provot_mean_func(dtype, has_pins=has_pins, unroll=unroll)
    read, write = state_access_funcs(dtype, direct=direct)
    _, _, ranges_of = model_reads(dtype, direct=direct)
    hold = sphere_hold_func(dtype)

    @wp.func
    def provot_vertex(c: int, i: int, ranges: wp.array(dtype=wp.vec4i), other: wp.array(dtype=wp.int32),
                      rest: wp.array(dtype=dtype), pinned: wp.array(dtype=wp.int32),
                      colliders: colliders_struct(dtype), x_in: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3),
                      x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3)):
        x = read(x_in, c)
        delta = vec3(dtype(0.0))
        if is_pinned(pinned, i) == 0:
            r = ranges_of(ranges, i)
            delta = provot_mean(x_in, c - i, x, other, rest, pinned, r[0], r[3])
            if wp.static(sphere):
                delta = hold(x + delta, colliders.sphere_origin, colliders.sphere_radius) - x
        write(x_out, c, x + delta)
        if wp.static(v_in_place):
            if delta[0] != dtype(0.0) or delta[1] != dtype(0.0) or delta[2] != dtype(0.0):
                write(v_out, c, read(v_out, c) + delta)
        else:
            write(v_out, c, read(v_in, c) + delta)

    @wp.kernel(module="unique", module_options=module_options(0 if v_in_place else unroll))
    def mesh_provot(
        # Model:
        n: int,
        ranges: wp.array(dtype=wp.vec4i),
        other: wp.array(dtype=wp.int32),
        rest: wp.array(dtype=dtype),
        pinned: wp.array(dtype=wp.int32),
        colliders: colliders_struct(dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        if wp.static(walk):
            copy = wp.tid()
            i = int(0)
            while i < n:
                provot_vertex(copy * n + i, i, ranges, other, rest, pinned, colliders, x_in, v_in, x_out, v_out)
                i += 1
        else:
            tid = wp.tid()
            _, i = vertex_of(tid, n)
            provot_vertex(tid, i, ranges, other, rest, pinned, colliders, x_in, v_in, x_out, v_out)

    return mesh_provot
