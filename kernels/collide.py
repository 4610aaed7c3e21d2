"""Collisions with the scene's sphere and plane, as CS184 resolves them.

Both move a penetrating mass to a point on the surface and then keep only ``1 - friction`` of its motion from the
pre-step position: ``x = x_last + (1 - friction) * (target - x_last)``. The state's displacement is set to match.
Pinned masses are never moved. Each kernel reads ``x_last`` (the positions before this step), ``x_in`` and writes
new arrays, so that a differentiable rollout can keep every intermediate on the tape.
"""


import functools

import warp as wp

from .stencil import vector_type

SURFACE_OFFSET = 1e-4  # CS184 leaves a mass this far off the plane, on the side it came from, at its 1/2700 s step


@functools.cache
def sphere_contact_func(dtype):
    """``contact(p, v, last, origin, radius, keep) -> (x, v)``: CS184's sphere response of one free mass.

    ``p``/``v``: position and displacement after the stages before; ``last``: position before the step; ``keep``:
    ``1 - friction``. Returns them unchanged outside the sphere. Shared by the stage kernel below and the fused
    GPU step (kernels/grid_step.py), so both resolve contact the same way.
    """
    vec3 = vector_type(dtype)

    @wp.func
    def sphere_contact(p: vec3, v: vec3, last: vec3, origin: vec3, radius: dtype, keep: dtype):
        offset = p - origin
        dist = wp.length(offset)
        if dist < radius and dist > dtype(0.0):
            target = origin + offset * (radius / dist)
            moved = (target - last) * keep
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
    """``contact(p, v, last, point, normal, offset, keep) -> (x, v)``: CS184's plane response of one free mass.

    Arguments as for :func:`sphere_contact_func`; ``offset``: how far off the plane a crossing mass is left, on the
    side it came from (see ``warpcloth.model.surface_offset``).
    """
    vec3 = vector_type(dtype)

    @wp.func
    def plane_contact(p: vec3, v: vec3, last: vec3, point: vec3, normal: vec3, offset: dtype, keep: dtype):
        cur = wp.dot(p - point, normal)
        prev = wp.dot(last - point, normal)
        # A crossing (or arriving on the plane from one side) is a sign change of the signed distance.
        if cur != dtype(0.0) and cur * prev <= dtype(0.0):
            side = offset
            if prev < dtype(0.0):
                side = -side
            target = p - normal * (cur - side)
            moved = (target - last) * keep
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
    """
    vec3 = vector_type(dtype)

    @wp.struct
    class Colliders:
        plane_point: vec3
        plane_normal: vec3
        plane_offset: dtype
        sphere_origin: vec3
        sphere_radius: dtype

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
                                 dtype(1.0) - plane_friction[copy])
        if wp.static(sphere):
            x, v = sphere_contact(x, v, last, colliders.sphere_origin, colliders.sphere_radius,
                                  dtype(1.0) - sphere_friction[copy])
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
            p, v = contact(p, v, x_last[tid], origin, radius, dtype(1.0) - friction[copy])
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
            p, v = contact(p, v, x_last[tid], point, normal, offset, dtype(1.0) - friction[copy])
        x_out[tid] = p
        v_out[tid] = v

    return collide_plane
