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


def surface_offset(dt: float) -> float:
    """The plane offset for a substep of ``dt`` seconds: CS184's 1e-4 at its own substep, scaled with dt.

    CS184 moves a crossing mass to 1e-4 above the plane, which Verlet turns into a normal velocity of
    ``(1 - friction) * 1e-4 / dt``: fixed in distance, the offset kicks harder at more substeps (a resting cloth
    hops 5 cm at 240 substeps and 0.9 m at 960). Scaled with dt, the kick is the same at every substep count and
    equal to CS184's at its default, so runs at different substeps model the same contact.
    """
    from warpcloth.scene import REFERENCE_DT

    return SURFACE_OFFSET * dt / REFERENCE_DT


@functools.cache
def sphere_kernel(dtype, batched: bool = True):
    """``batched``: several copies, whose friction is looked up per mass (a division a mass; CPU copies=1 skip it)."""
    vec3 = vector_type(dtype)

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
        offset = p - origin
        dist = wp.length(offset)
        if pinned[tid - copy * n] == 0 and dist < radius and dist > dtype(0.0):
            target = origin + offset * (radius / dist)
            last = x_last[tid]
            v = (target - last) * (dtype(1.0) - friction[copy])
            x_out[tid] = last + v
            v_out[tid] = v
        else:
            x_out[tid] = p
            v_out[tid] = v_in[tid]

    return collide_sphere


@functools.cache
def plane_kernel(dtype, batched: bool = True):
    """``batched``: as for :func:`sphere_kernel`."""
    vec3 = vector_type(dtype)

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
        last = x_last[tid]
        cur = wp.dot(p - point, normal)
        prev = wp.dot(last - point, normal)
        # A crossing (or arriving on the plane from one side) is a sign change of the signed distance.
        if pinned[tid - copy * n] == 0 and cur != dtype(0.0) and cur * prev <= dtype(0.0):
            side = offset
            if prev < dtype(0.0):
                side = -side
            target = p - normal * (cur - side)
            v = (target - last) * (dtype(1.0) - friction[copy])
            x_out[tid] = last + v
            v_out[tid] = v
        else:
            x_out[tid] = p
            v_out[tid] = v_in[tid]

    return collide_plane
