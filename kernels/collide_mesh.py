"""Contact of the cloth's masses with triangle meshes, continuous along each mass's motion over the substep.

The plane's rule (kernels/collide.py), face by face: a mass whose motion from ``last`` (its position before the step)
to ``p`` crosses a triangle, or arrives on it, is moved to ``p`` projected onto the triangle's plane, ``offset`` off
it on the side it came from, and keeps ``1 - friction`` of its motion towards that point:
``x = last + (1 - friction) * (target - last)``. A mesh made of one plane's triangles therefore moves the cloth as
the plane does. The test is the segment ``last -> p`` against every triangle, so no speed tunnels through a mesh,
however thin: a mass stops at the first triangle its segment crosses.

The projection can land behind another face (a concave corner, a thin slab); the segment to it is then tested
again and projected onto that face too, up to ``MAX_SLIDES`` times, and a mass still crossing after that stays
where it was (``last``, moved with the collider), which is outside. Every position a mass takes is thus reached
from the one before by a segment that crosses no triangle: a mass outside a closed mesh never gets in.

A moving (kinematic) mesh: each vertex moves by ``motion`` over the substep. The contact is tested in the frame of
each face, with the mass's start carried along by the face's mean motion (``last + d``), so a face that moves
into a resting mass pushes it, and friction keeps ``1 - friction`` of the mass's motion relative to the face (full
friction carries the mass along with the collider).

Precision: the broad phase is ``wp.Mesh``'s float32 BVH (an AABB query padded by float32's rounding of the
coordinates); the crossing test and the response run in the cloth's precision on the collider's vertices kept in
that precision, so a float64 cloth has float64 contact. Pinned masses are never moved.
"""

import functools

import warp as wp

from .stencil import box_funcs, pinned_func, vector_type

MAX_SLIDES = 3  # projections onto further faces before a mass that still crosses one stays put


@functools.cache
def mesh_contact_funcs(dtype, *, moving: bool):
    """``(first_crossing, resolve)`` for one collider mesh; ``moving``: its vertices move over the substep.

    ``first_crossing(mesh, points, indices, motion, last, end, pad, tolerance) -> face``: the face whose triangle
    the segment ``last -> end`` crosses first (-1 for none). ``resolve(...)``: the contact of one free mass.
    """
    vec3 = vector_type(dtype)
    lower, upper = box_funcs(dtype)

    @wp.func
    def face_motion(motion: wp.array(dtype=vec3), indices: wp.array(dtype=wp.int32), face: int):
        if wp.static(moving):
            k = 3 * face
            return (motion[indices[k]] + motion[indices[k + 1]] + motion[indices[k + 2]]) / dtype(3.0)
        return vec3(dtype(0.0))

    @wp.func
    def edge_distance(a: vec3, b: vec3, h: vec3, unit_normal: vec3):
        # Distance of h from the line ab in the triangle's plane, positive on the triangle's side of it.
        return wp.dot(wp.cross(b - a, h - a), unit_normal) / wp.length(b - a)

    @wp.func
    def front(d: dtype, tolerance: dtype):
        # Which side of a face a distance puts a point: within the tolerance counts as the front (for a closed mesh,
        # outside), so that rounding never decides it, and a mass it left on a face is lifted off it.
        return d >= -tolerance

    @wp.func
    def crossing(points: wp.array(dtype=vec3), indices: wp.array(dtype=wp.int32), face: int, start: vec3, end: vec3,
                 tolerance: dtype):
        """Where (0 to 1) the segment ``start -> end`` crosses the face's triangle; 2 for nowhere.

        The plane's test, as a change of side (:func:`front`): an end on the other side of the face than the start,
        or within ``tolerance`` of it (so that no mass is ever left where rounding decides its side). Crossing points
        within ``tolerance`` outside an edge count as on the triangle, so that the faces of a mesh overlap along
        their shared edges by rounding instead of leaving gaps.
        """
        k = 3 * face
        a = points[indices[k]]
        b = points[indices[k + 1]]
        c = points[indices[k + 2]]
        n = wp.cross(b - a, c - a)
        area = wp.length(n)
        t = dtype(2.0)
        if area > dtype(0.0):
            u = n / area
            d0 = wp.dot(start - a, u)
            d1 = wp.dot(end - a, u)
            crosses = d1 > -tolerance
            if front(d0, tolerance):
                crosses = d1 < tolerance
            if crosses:
                s = dtype(1.0)
                if d0 != d1:
                    s = wp.clamp(d0 / (d0 - d1), dtype(0.0), dtype(1.0))
                h = start + (end - start) * s
                if (edge_distance(a, b, h, u) >= -tolerance and edge_distance(b, c, h, u) >= -tolerance
                        and edge_distance(c, a, h, u) >= -tolerance):
                    t = s
        return t

    @wp.func
    def first_crossing(mesh: wp.uint64, points: wp.array(dtype=vec3), indices: wp.array(dtype=wp.int32),
                       motion: wp.array(dtype=vec3), last: vec3, end: vec3, pad: dtype, tolerance: dtype):
        # Only the face is found here; what is differentiated is computed from it afterwards (respond).
        lo = lower(last, end) - vec3(pad, pad, pad)
        hi = upper(last, end) + vec3(pad, pad, pad)
        query = wp.mesh_query_aabb(mesh, wp.vec3(lo), wp.vec3(hi))
        face = wp.int32(0)
        best = wp.int32(-1)
        best_t = dtype(2.0)
        while wp.mesh_query_next(query, face):
            t = crossing(points, indices, face, last + face_motion(motion, indices, face), end, tolerance)
            if t < best_t:
                best_t = t
                best = face
        return best

    @wp.func
    def respond(points: wp.array(dtype=vec3), indices: wp.array(dtype=wp.int32), motion: wp.array(dtype=vec3),
                face: int, last: vec3, end: vec3, offset: dtype, keep: dtype, tolerance: dtype):
        """``(start, moved)``: CS184's plane response against the face's plane, from the start carried along with
        the face; the mass goes to ``start + moved``."""
        k = 3 * face
        a = points[indices[k]]
        n = wp.normalize(wp.cross(points[indices[k + 1]] - a, points[indices[k + 2]] - a))
        start = last + face_motion(motion, indices, face)
        side = offset
        if not front(wp.dot(start - a, n), tolerance):
            side = -offset
        target = end - n * (wp.dot(end - a, n) - side)
        return start, (target - start) * keep

    @wp.func
    def resolve(p: vec3, v: vec3, last: vec3, mesh: wp.uint64, points: wp.array(dtype=vec3),
                indices: wp.array(dtype=wp.int32), motion: wp.array(dtype=vec3), offset: dtype, keep: dtype,
                pad: dtype, tolerance: dtype):
        """``(x, v)`` of a free mass at ``p`` (displacement ``v``) that was at ``last``; unchanged without contact."""
        face = first_crossing(mesh, points, indices, motion, last, p, pad, tolerance)
        x = p
        if face >= 0:
            start, moved = respond(points, indices, motion, face, last, p, offset, keep, tolerance)
            x = start + moved
            # As the plane: v is the motion from last, so that a static mesh gives the plane's numbers exactly.
            v = (start - last) + moved
            settled = wp.int32(0)
            for _slide in range(MAX_SLIDES):
                if settled == 0:
                    other = first_crossing(mesh, points, indices, motion, last, x, pad, tolerance)
                    if other < 0:
                        settled = 1
                    else:
                        face = other
                        start, moved = respond(points, indices, motion, face, last, x, offset, dtype(1.0), tolerance)
                        x = start + moved
                        v = (start - last) + moved
            if settled == 0 and first_crossing(mesh, points, indices, motion, last, x, pad, tolerance) >= 0:
                x = last + face_motion(motion, indices, face)
                v = x - last
        return x, v

    return first_crossing, resolve


@functools.cache
def mesh_inside_func(dtype):
    """``push_out(x, mesh, points, indices, offset, max_dist) -> x``: a position inside a closed mesh (wound outward)
    moved to its closest point on the surface and ``offset`` beyond it along that face's normal; else ``x``.

    Inside is the float32 winding number's verdict (over 1/2), confirmed in the cloth's precision: behind the plane
    of the closest face, so that a mass that float32 rounds into the mesh from just outside it is left alone. The
    insurance of the hold below: it acts on masses that start inside a closed collider.
    """
    vec3 = vector_type(dtype)

    @wp.func
    def push_out(x: vec3, mesh: wp.uint64, points: wp.array(dtype=vec3), indices: wp.array(dtype=wp.int32),
                 offset: dtype, max_dist: float):
        # The closest point first (the winding number's query finds the same one, by the same search), and the
        # winding number, which costs several times more, only for a mass behind its closest face.
        query = wp.mesh_query_point_no_sign(mesh, wp.vec3(x), max_dist)
        out = x
        if query.result:
            k = 3 * query.face
            a = points[indices[k]]
            b = points[indices[k + 1]]
            c = points[indices[k + 2]]
            u = dtype(query.u)
            w = dtype(query.v)
            closest = a * u + b * w + c * (dtype(1.0) - u - w)
            normal = wp.normalize(wp.cross(b - a, c - a))
            if wp.dot(x - closest, normal) < dtype(0.0):  # noqa: SIM102 (Warp's `and` evaluates both sides)
                if wp.mesh_query_point_sign_winding_number(mesh, wp.vec3(x), max_dist).sign < 0.0:
                    out = closest + normal * offset
        return out

    return push_out


@functools.cache
def mesh_collider_kernel(dtype, *, moving: bool, hold: bool, closed: bool, batched: bool = True,
                         has_pins: bool = True):
    """The contact of every free mass with one collider mesh.

    ``hold``: the pass after Provot: the contact again along the whole step (``last`` to Provot's result), without
    friction (the contact pass took it), which changes nothing where Provot moved no mass across the mesh, and,
    for a ``closed`` mesh, a mass found inside pushed out (:func:`mesh_inside_func`). ``moving``: the mesh's
    vertices move over the substep (``motion``). ``batched``: several copies (masses ``copy * n + i``).
    """
    vec3 = vector_type(dtype)
    _, resolve = mesh_contact_funcs(dtype, moving=moving)
    push_out = mesh_inside_func(dtype)
    is_pinned = pinned_func(has_pins)

    @wp.func
    def inside_box(p: vec3, lo: vec3, hi: vec3):
        return (p[0] >= lo[0] and p[1] >= lo[1] and p[2] >= lo[2] and p[0] <= hi[0] and p[1] <= hi[1]
                and p[2] <= hi[2])

    @wp.kernel(module="unique")
    def collide_mesh(
        # Model:
        n: int,
        pinned: wp.array(dtype=wp.int32),
        mesh: wp.uint64,
        points: wp.array(dtype=vec3),  # the collider's vertices at the end of the substep, scene units
        indices: wp.array(dtype=wp.int32),  # 3 per triangle
        motion: wp.array(dtype=vec3),  # each vertex's displacement over the substep (read when moving)
        keep: dtype,  # 1 - friction
        offset: dtype,  # how far off the surface a crossing mass is left, scene units
        pad: dtype,  # the broad phase's margin: float32 rounding and the collider's motion, scene units
        tolerance: dtype,  # how far outside an edge a crossing still counts, scene units
        bounds_lo: vec3,  # a box holding the collider (read for a closed one)
        bounds_hi: vec3,
        max_dist: float,  # the box's diagonal: the reach of the closest-point query
        # State in:
        x_last: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        i = tid
        if wp.static(batched):
            i = tid % n
        p = x_in[tid]
        v = v_in[tid]
        if is_pinned(pinned, i) == 0:
            p, v = resolve(p, v, x_last[tid], mesh, points, indices, motion, offset, keep, pad, tolerance)
            if wp.static(hold and closed):
                out = p
                if inside_box(p, bounds_lo, bounds_hi):
                    out = push_out(p, mesh, points, indices, offset, max_dist)
                v = v + (out - p)
                p = out
        x_out[tid] = p
        v_out[tid] = v

    return collide_mesh


@functools.cache
def collider_pose_kernel(dtype):
    """The collider's vertices at the end of the next substep, and their motion over it, from its frames.

    ``frames`` holds the vertices at frames 0 to F (held after F); substep ``c`` of the run (``clock``, counted
    from 0) goes from ``c / S`` to ``(c + 1) / S`` frames, linearly between two frames.
    """
    vec3 = vector_type(dtype)

    @wp.func
    def at(frames: wp.array2d(dtype=vec3), last_frame: int, substeps: int, step: int, i: int):
        k = step // substeps
        if k >= last_frame:
            return frames[last_frame, i]
        a = dtype(step - k * substeps) / dtype(substeps)
        return frames[k, i] * (dtype(1.0) - a) + frames[k + 1, i] * a

    @wp.kernel(module="unique")
    def collider_pose(
        # Model:
        frames: wp.array2d(dtype=vec3),
        last_frame: int,
        substeps: int,  # per frame
        clock: wp.array(dtype=wp.int32),  # substeps done
        # Out:
        points: wp.array(dtype=vec3),
        points32: wp.array(dtype=wp.vec3),
        motion: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        c = clock[0]
        now = at(frames, last_frame, substeps, c + 1, i)
        points[i] = now
        points32[i] = wp.vec3(now)
        motion[i] = now - at(frames, last_frame, substeps, c, i)

    return collider_pose


@wp.kernel
def advance_clock_kernel(clock: wp.array(dtype=wp.int32)):
    clock[0] = clock[0] + 1
