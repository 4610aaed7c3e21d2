"""The mesh cloth's Verlet and Provot passes with each spring visited once: the CPU forward solver's form of
kernels/mesh_step.py's.

The gather pass evaluates every spring twice, once from each end, which on one CPU core doubles the square roots
and divisions that the spring forces cost (as for the grid, kernels/integrate.py). Here the pass first evaluates
every spring once, into a per-spring array, and then lets every vertex gather those forces over its adjacency
(``entry_spring``: ``s`` where the vertex is spring s's first end, ``-1 - s`` where it is its second), in the
gather pass's order; nothing is written twice, so no atomics either. One thread walks a whole copy, springs then
vertices, in one launch (the CPU runs a launch's threads one after the other): the per-spring array needs no
launch between its writes and its reads.

Provot's pass (:func:`spring_provot_kernel`) scatters instead: most springs are far from their limit, and the
gather pays a read of the other end and a dot product from either end to find that out; visiting each spring once
halves that, and the few over-stretched ones add their corrections to a per-vertex sum, in each vertex's
adjacency order, which the vertices then read (measured in docs/benchmarks.md, "Mesh cloth speed").

The two forms agree bit for bit: a spring's force on its second end is the negated force on its first
(``hooke(b, a) == -hooke(a, b)`` exactly: the difference and the length are those of the first end, negated or
not), and a vertex subtracts it where the gather adds its negation, which is the same operation.

Springs are in the adjacency's class order (warpcloth/mesh_passes.py ``MeshAdjacency``): ``[0, bending)`` pull with
ks, ``[bending, pulling)`` with the bending scale times ks.
"""


import functools

import warp as wp

from .collide import colliders_struct, sphere_hold_func
from .grid_mass import spring_correction_func, state_access_funcs
from .integrate import hooke_func
from .mesh_step import CPU_LAYOUT, integrate_func, model_reads, provot_write_func, springs_of_func
from .provot import MAX_STRETCH
from .stencil import BENDING_KS_SCALE, pinned_func, vector_type

# Forward only (the differentiable solver runs kernels/mesh_step.py); the variables a loop changes are declared as
# int(0) for Warp.
# ruff: noqa: UP018, RUF046
OPTIONS = {"enable_backward": False}


@functools.cache
def spring_verlet_kernel(dtype, *, has_pins: bool, uniform_mass: bool, plane: bool, sphere: bool):
    """Kernel: kernels/mesh_step.py ``mesh_verlet_kernel``'s pass with each pulling spring's force evaluated once
    (into ``force``, ``pulling`` springs a copy); one thread a copy (``dim = copies``)."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    position, write = state_access_funcs(dtype, direct=True)
    index, _, scalar = model_reads(dtype, wp.int32, direct=True)
    springs_of = springs_of_func(CPU_LAYOUT)
    hooke = hooke_func(dtype)
    integrate = integrate_func(dtype, plane=plane, sphere=sphere)

    @wp.kernel(module="unique", module_options=OPTIONS)
    def mesh_spring_verlet(
        # Model:
        n: int,  # vertices a copy
        pulling: int,  # the springs that pull, a copy
        bending: int,  # the first bending spring
        spring_a: wp.array(dtype=wp.int32),
        spring_b: wp.array(dtype=wp.int32),
        rest: wp.array(dtype=dtype),
        slice_start: wp.array(dtype=wp.int32),  # CSR (kernels/mesh_step.py)
        counts: wp.array(dtype=wp.int32),
        entry_spring: wp.array(dtype=wp.int32),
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
        # Scratch: the springs' forces, written here before the vertices read them.
        force: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        copy = wp.tid()
        base = copy * n
        forces = copy * pulling
        k = ks[copy]
        k_bending = k * dtype(wp.static(BENDING_KS_SCALE))
        s = int(0)
        while s < pulling:
            kd = k
            if s >= bending:
                kd = k_bending
            write(force, forces + s, hooke(position(x_in, base + index(spring_a, s)),
                                           position(x_in, base + index(spring_b, s)), scalar(rest, s), kd))
            s += 1
        keep = dtype(1.0) - damping[copy]
        i = int(0)
        while i < n:
            x = position(x_in, base + i)
            v = vec3(dtype(0.0))
            if is_pinned(pinned, i) == 0:
                m = mass[copy]
                if wp.static(not uniform_mass):
                    m = m * scalar(mass_weight, i)
                first, _, bending_end, _ = springs_of(slice_start, counts, i)
                f = gravity * m
                e = first
                while e < first + bending_end:  # the pulling and the bending springs
                    ref = index(entry_spring, e)
                    if ref >= 0:
                        f += position(force, forces + ref)
                    else:
                        f -= position(force, forces - 1 - ref)
                    e += 1
                x, v = integrate(x, position(v_in, base + i), f, m, keep, dt, copy, colliders, plane_friction,
                                 sphere_friction)
            write(x_out, base + i, x)
            write(v_out, base + i, v)
            i += 1

    return mesh_spring_verlet


@functools.cache
def spring_provot_kernel(dtype, *, has_pins: bool, sphere: bool, v_in_place: bool = False):
    """Kernel: kernels/mesh_step.py ``mesh_provot_kernel``'s pass with each spring visited once; one thread a copy
    (``dim = copies``).

    The thread clears ``acc`` (per vertex xyz: summed correction, w: summed weight), walks every spring in the
    class order (``spring_a``, ``spring_b``, ``spring_rest``: ``springs`` a copy) adding each over-stretched one's
    corrections to its free ends, and then moves each free vertex by its mean. A vertex's corrections arrive in
    its adjacency's order (by class, then by spring: warpcloth/mesh_passes.py ``mesh_adjacency``), each the
    gather's own (the spring's vector from each end, ``xa - xb`` the negation of ``xb - xa`` exactly), so the sums
    are the gather's bit for bit; the springs that are not near their limit add zeros there, and nothing here.
    Most springs are ruled out by one dot product instead of one from each end. ``v_in_place``, ``sphere`` as for
    ``mesh_provot_kernel``."""
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    is_pinned = pinned_func(has_pins)
    position, _ = state_access_funcs(dtype, direct=True)
    index, _, scalar = model_reads(dtype, wp.int32, direct=True)
    correction = spring_correction_func(dtype, has_pins=has_pins)
    moved = provot_write_func(dtype, direct=True, v_in_place=v_in_place)
    hold = sphere_hold_func(dtype)

    @wp.func_native("return a.data[i];")
    def acc_read(a: wp.array(dtype=vec4), i: int) -> vec4: ...

    @wp.func_native("a.data[i] = value;")
    def acc_write(a: wp.array(dtype=vec4), i: int, value: vec4): ...

    @wp.func
    def add(acc: wp.array(dtype=vec4), i: int, delta: vec3, w: dtype):
        acc_write(acc, i, acc_read(acc, i) + vec4(delta[0], delta[1], delta[2], w))

    @wp.kernel(module="unique", module_options=OPTIONS)
    def mesh_spring_provot(
        # Model:
        n: int,  # vertices a copy
        springs: int,  # springs a copy, every kind
        spring_a: wp.array(dtype=wp.int32),
        spring_b: wp.array(dtype=wp.int32),
        rest: wp.array(dtype=dtype),
        pinned: wp.array(dtype=wp.int32),
        colliders: colliders_struct(dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Scratch: each vertex's summed corrections and weights, cleared and written here before it is read.
        acc: wp.array(dtype=vec4),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        copy = wp.tid()
        base = copy * n
        i = int(0)
        while i < n:
            acc_write(acc, base + i, vec4(dtype(0.0)))
            i += 1
        s = int(0)
        while s < springs:
            a = index(spring_a, s)
            b = index(spring_b, s)
            d = position(x_in, base + b) - position(x_in, base + a)
            limit = dtype(MAX_STRETCH) * scalar(rest, s)
            # The test spring_correction_func opens with: a spring that fails it corrects neither end.
            if wp.dot(d, d) > dtype(0.99) * limit * limit:
                if is_pinned(pinned, a) == 0:
                    delta, w = correction(d, limit, pinned, b)
                    add(acc, base + a, delta, w)
                if is_pinned(pinned, b) == 0:
                    delta, w = correction(-d, limit, pinned, a)
                    add(acc, base + b, delta, w)
            s += 1
        i = int(0)
        while i < n:
            c = base + i
            x = position(x_in, c)
            delta = vec3(dtype(0.0))
            if is_pinned(pinned, i) == 0:
                t = acc_read(acc, c)
                # The divisor of kernels/mesh_step.py's mean: the summed weights, at least 1.
                delta = vec3(t[0], t[1], t[2]) / wp.max(t[3], dtype(1.0))
                if wp.static(sphere):
                    delta = hold(x + delta, colliders.sphere_origin, colliders.sphere_radius) - x
            moved(x_out, v_in, v_out, c, x, delta)
            i += 1

    return mesh_spring_provot
