"""The mesh cloth's Verlet pass with each spring evaluated once: the CPU forward solver's form of
kernels/mesh_step.py's.

The gather pass evaluates every spring twice, once from each end, which on one CPU core doubles the square roots
and divisions that the spring forces cost (as for the grid, kernels/integrate.py). Here the pass first evaluates
every spring once, into a per-spring array, and then lets every vertex gather those forces over its adjacency
(``entry_spring``: ``s`` where the vertex is spring s's first end, ``-1 - s`` where it is its second), in the
gather pass's order; nothing is written twice, so no atomics either. One thread walks a whole copy, springs then
vertices, in one launch (the CPU runs a launch's threads one after the other): the per-spring array needs no
launch between its writes and its reads. Provot needs no such form: most springs are far from their limit and
cost a dot product from either end, no square root.

The two forms agree bit for bit: a spring's force on its second end is the negated force on its first
(``hooke(b, a) == -hooke(a, b)`` exactly: the difference and the length are those of the first end, negated or
not), and a vertex subtracts it where the gather adds its negation, which is the same operation.

Springs are in the adjacency's class order (warpcloth/mesh_passes.py ``MeshAdjacency``): ``[0, bending)`` pull with
ks, ``[bending, pulling)`` with the bending scale times ks.
"""


import functools

import warp as wp

from .collide import colliders_struct
from .grid_mass import state_access_funcs
from .integrate import hooke_func
from .mesh_step import CPU_LAYOUT, integrate_func, model_reads, springs_of_func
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
