"""Collisions with the scene's sphere and plane, as CS184 resolves them.

Both move a penetrating mass to a point on the surface and then keep only ``1 - friction`` of its motion from the
pre-step position: ``x = x_last + (1 - friction) * (target - x_last)``. The state's displacement is set to match.

CS184's friction acts in full on the step in which a mass enters: a mass that just touches loses ``friction`` of
its whole step's motion, so the step, and a loss over a rollout, jumps where a mass starts touching. The scene
option ``simulation.friction_ramp`` (a depth, scene units; 0, CS184's form, by default) lets the friction grow
smoothly with the penetration depth instead, from none at the surface to all of it at that depth
(:func:`friction_at_func`), which makes the contact continuous for gradient-based fits (docs/gradients.md).
Pinned masses are never moved. Each kernel reads ``x_last`` (the positions before this step), ``x_in`` and writes
new arrays, so that a differentiable rollout can keep every intermediate on the tape.
"""


import functools

import warp as wp

from .stencil import vector_type

SURFACE_OFFSET = 1e-4  # CS184 leaves a mass this far off the plane, on the side it came from, at its 1/2700 s step


@functools.cache
def friction_at_func(dtype):
    """``friction_at(friction, depth, ramp)``: the friction a mass penetrating ``depth`` deep meets: all of it where
    ``ramp`` is 0 (CS184), else rising as a smoothstep from none at the surface to all at ``depth = ramp``."""

    @wp.func
    def friction_at(friction: dtype, depth: dtype, ramp: dtype):
        if ramp > dtype(0.0):
            t = wp.clamp(depth / ramp, dtype(0.0), dtype(1.0))
            return friction * (t * t * (dtype(3.0) - dtype(2.0) * t))
        return friction

    return friction_at


@functools.cache
def sphere_contact_func(dtype):
    """``contact(p, v, last, origin, radius, friction, ramp) -> (x, v)``: CS184's sphere response of one free mass.

    ``p``/``v``: position and displacement after the stages before; ``last``: position before the step;
    ``ramp``: the friction ramp's depth (:func:`friction_at_func`). Returns them unchanged outside the sphere.
    Shared by the stage kernel below and the fused GPU step (kernels/grid_step.py), so both resolve contact the
    same way.
    """
    vec3 = vector_type(dtype)
    friction_at = friction_at_func(dtype)

    @wp.func
    def sphere_contact(p: vec3, v: vec3, last: vec3, origin: vec3, radius: dtype, friction: dtype, ramp: dtype):
        offset = p - origin
        dist = wp.length(offset)
        if dist < radius and dist > dtype(0.0):
            target = origin + offset * (radius / dist)
            moved = (target - last) * (dtype(1.0) - friction_at(friction, radius - dist, ramp))
            return last + moved, moved
        return p, v

    return sphere_contact


@functools.cache
def sphere_hold_func(dtype):
    """``hold(p, origin, radius) -> p``: a position inside the sphere moved radially onto its surface, else ``p``.

    What keeps the sphere's inside empty at the end of a step: Provot runs after the sphere's contact (CS184's
    order), and at a fast impact the masses stopped on the sphere are pulled back into it by their falling
    neighbours faster than one Provot pass per substep limits the stretch (CS184's own step lets them through).
    Applied to Provot's result, it changes nothing where Provot leaves the sphere empty, so slow contacts are
    CS184's; no friction is taken here, as the contact of this step already took it.
    """
    vec3 = vector_type(dtype)

    @wp.func
    def hold(p: vec3, origin: vec3, radius: dtype):
        offset = p - origin
        dist = wp.length(offset)
        if dist < radius and dist > dtype(0.0):
            return origin + offset * (radius / dist)
        return p

    return hold


@functools.cache
def plane_contact_func(dtype):
    """``contact(p, v, last, point, normal, offset, friction, ramp) -> (x, v)``: CS184's plane response of one free
    mass.

    Arguments as for :func:`sphere_contact_func`; ``offset``: how far off the plane a crossing mass is left, on the
    side it came from (see ``warpcloth.model.surface_offset``); the penetration depth is how far past the plane the
    step took it. The offset is CS184's and stays a jump of its size on entry, ramp or not.
    """
    vec3 = vector_type(dtype)
    friction_at = friction_at_func(dtype)

    @wp.func
    def plane_contact(p: vec3, v: vec3, last: vec3, point: vec3, normal: vec3, offset: dtype, friction: dtype,
                      ramp: dtype):
        cur = wp.dot(p - point, normal)
        prev = wp.dot(last - point, normal)
        # A crossing (or arriving on the plane from one side) is a sign change of the signed distance.
        if cur != dtype(0.0) and cur * prev <= dtype(0.0):
            side = offset
            if prev < dtype(0.0):
                side = -side
            target = p - normal * (cur - side)
            moved = (target - last) * (dtype(1.0) - friction_at(friction, wp.abs(cur), ramp))
            return last + moved, moved
        return p, v

    return plane_contact


@functools.cache
def colliders_struct(dtype):
    """The scene's collider geometry as one kernel argument (zeros for a collider the scene lacks, never read then).

    Attributes:
        plane_point: a point of the plane, scene units.
        plane_normal: the plane's unit normal.
        plane_offset: how far off the plane a crossing mass is left, scene units (``warpcloth.model.surface_offset``).
        sphere_origin: the sphere's centre, scene units.
        sphere_radius: scene units.
        friction_ramp: the depth over which the colliders' friction ramps in, scene units (0: CS184's, in full on
            entry; :func:`friction_at_func`).
    """
    vec3 = vector_type(dtype)

    @wp.struct
    class Colliders:
        plane_point: vec3
        plane_normal: vec3
        plane_offset: dtype
        sphere_origin: vec3
        sphere_radius: dtype
        friction_ramp: dtype

    return Colliders


@functools.cache
def colliders_func(dtype, *, plane: bool, sphere: bool):
    """``resolve(x, v, last, copy, colliders, plane_friction, sphere_friction) -> (x, v)``: the plane, then the
    sphere (CS184's order), for the colliders a scene has (decided when the kernel is built); a fused pass calls it
    for each free mass.

    ``colliders`` is a :func:`colliders_struct`; the frictions are per-copy arrays, read only for the colliders
    present.
    """
    vec3 = vector_type(dtype)
    plane_contact = plane_contact_func(dtype)
    sphere_contact = sphere_contact_func(dtype)

    @wp.func
    def resolve(x: vec3, v: vec3, last: vec3, copy: int, colliders: colliders_struct(dtype),
                plane_friction: wp.array(dtype=dtype), sphere_friction: wp.array(dtype=dtype)):
        if wp.static(plane):
            x, v = plane_contact(x, v, last, colliders.plane_point, colliders.plane_normal, colliders.plane_offset,
                                 plane_friction[copy], colliders.friction_ramp)
        if wp.static(sphere):
            x, v = sphere_contact(x, v, last, colliders.sphere_origin, colliders.sphere_radius,
                                  sphere_friction[copy], colliders.friction_ramp)
        return x, v

    return resolve


@functools.cache
def sphere_kernel(dtype, *, batched: bool = True):
    """``batched``: several copies, whose friction is looked up per mass (a division a mass; CPU copies=1 skip it)."""
    vec3 = vector_type(dtype)
    contact = sphere_contact_func(dtype)

    @wp.kernel(module="unique")
    def collide_sphere(
        # Model:
        n: int,
        pinned: wp.array(dtype=wp.int32),
        origin: vec3,
        radius: dtype,
        friction: wp.array(dtype=dtype),
        ramp: dtype,  # the friction ramp's depth (friction_at_func)
        # State in:
        x_last: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        copy = int(0)
        if wp.static(batched):
            copy = tid // n
        p = x_in[tid]
        v = v_in[tid]
        if pinned[tid - copy * n] == 0:
            p, v = contact(p, v, x_last[tid], origin, radius, friction[copy], ramp)
        x_out[tid] = p
        v_out[tid] = v

    return collide_sphere


@functools.cache
def plane_kernel(dtype, *, batched: bool = True):
    """``batched``: as for :func:`sphere_kernel`."""
    vec3 = vector_type(dtype)
    contact = plane_contact_func(dtype)

    @wp.kernel(module="unique")
    def collide_plane(
        # Model:
        n: int,
        pinned: wp.array(dtype=wp.int32),
        point: vec3,
        normal: vec3,
        offset: dtype,
        friction: wp.array(dtype=dtype),
        ramp: dtype,  # the friction ramp's depth (friction_at_func)
        # State in:
        x_last: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        copy = int(0)
        if wp.static(batched):
            copy = tid // n
        p = x_in[tid]
        v = v_in[tid]
        if pinned[tid - copy * n] == 0:
            p, v = contact(p, v, x_last[tid], point, normal, offset, friction[copy], ramp)
        x_out[tid] = p
        v_out[tid] = v

    return collide_plane
