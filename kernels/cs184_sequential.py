"""CS184's own step, sequential and in place, as one single-threaded kernel: the reference warpcloth is held to.

This is a line-by-line port of the CS184 ClothSim ``Cloth::simulate`` loop: forces, Verlet, CS184's spatial map
(boxes of 3 * width / nw by 3 * height / nh by the larger of the two; only masses in the same box are candidates),
self-collision mass by mass in place, collisions, then Provot spring by spring in place, so that each correction
sees the previous ones. It runs with ``dim = 1``: one CPU thread compiled to C++, like the homework's solution.
It serves two purposes: the resting shapes and behaviour of the parallel solver are compared against it, and the
CPU benchmark measures it as the single-threaded CS184 baseline in the same run.

The only departure from the homework: pinned masses are skipped by the collisions, as everywhere in warpcloth.
"""

import functools

import warp as wp


from .collide import SURFACE_OFFSET
from .provot import MAX_STRETCH
from .stencil import BENDING_KS_SCALE, vector_type



@functools.cache
def cs184_step_kernel(dtype, structural: bool, shearing: bool, bending: bool, has_plane: bool, has_sphere: bool,
                      self_collision: bool):
    vec3 = vector_type(dtype)
    enabled = (structural, shearing, bending)

    @wp.func
    def box_of(p: vec3, box: vec3):
        return wp.vec3i(int(wp.floor(p[0] / box[0])), int(wp.floor(p[1] / box[1])), int(wp.floor(p[2] / box[2])))

    @wp.kernel(module="unique")
    def cs184_step(
        # Model:
        spring_a: wp.array(dtype=int),
        spring_b: wp.array(dtype=int),
        spring_kind: wp.array(dtype=int),
        rest_length: wp.array(dtype=dtype),
        pinned: wp.array(dtype=wp.int32),
        ks: dtype,
        damping: dtype,
        mass: dtype,
        gravity: vec3,
        dt: dtype,
        thickness: dtype,
        substeps: dtype,
        box: vec3,
        plane_point: vec3,
        plane_normal: vec3,
        plane_friction: dtype,
        sphere_origin: vec3,
        sphere_radius: dtype,
        sphere_friction: dtype,
        # Scratch (sized N; the map is a table of chained buckets):
        forces: wp.array(dtype=vec3),
        boxes: wp.array(dtype=wp.vec3i),
        bucket_head: wp.array(dtype=int),
        bucket_next: wp.array(dtype=int),
        # State, updated in place as CS184 does:
        position: wp.array(dtype=vec3),
        last_position: wp.array(dtype=vec3),
    ):
        n = position.shape[0]
        for i in range(n):
            forces[i] = gravity * mass
        for s in range(spring_a.shape[0]):
            kind = spring_kind[s]
            on = False
            k = ks
            if kind == 0:
                on = wp.static(enabled[0])
            elif kind == 1:
                on = wp.static(enabled[1])
            else:
                on = wp.static(enabled[2])
                k = ks * dtype(BENDING_KS_SCALE)
            if on:
                a = spring_a[s]
                b = spring_b[s]
                d = position[b] - position[a]
                length = wp.length(d)
                if length > dtype(0.0):
                    f = d * (k * (length - rest_length[s]) / length)
                    forces[a] = forces[a] + f
                    forces[b] = forces[b] - f
        for i in range(n):
            if pinned[i] == 0:
                p = position[i]
                position[i] = p + (dtype(1.0) - damping) * (p - last_position[i]) + forces[i] * (dt * dt / mass)
                last_position[i] = p

        if wp.static(self_collision):
            # CS184's spatial map: one bucket per box, filled before any mass moves.
            table = bucket_head.shape[0]
            for t in range(table):
                bucket_head[t] = -1
            for i in range(n):
                c = box_of(position[i], box)
                boxes[i] = c
                h = ((c[0] * 73856093) ^ (c[1] * 19349663) ^ (c[2] * 83492791)) % table
                if h < 0:
                    h += table
                bucket_next[i] = bucket_head[h]
                bucket_head[h] = i
            for i in range(n):
                c = boxes[i]
                h = ((c[0] * 73856093) ^ (c[1] * 19349663) ^ (c[2] * 83492791)) % table
                if h < 0:
                    h += table
                total = vec3(dtype(0.0))
                count = int(0)
                j = bucket_head[h]
                while j >= 0:
                    if j != i and boxes[j][0] == c[0] and boxes[j][1] == c[1] and boxes[j][2] == c[2]:
                        d = position[i] - position[j]
                        dist = wp.length(d)
                        if dist < dtype(2.0) * thickness and dist > dtype(0.0):
                            total += d * ((dtype(2.0) * thickness - dist) / dist)
                            count += 1
                    j = bucket_next[j]
                if count > 0:
                    position[i] = position[i] + total / (dtype(count) * substeps)

        for i in range(n):
            if pinned[i] == 0:
                if wp.static(has_plane):
                    p = position[i]
                    last = last_position[i]
                    cur = wp.dot(p - plane_point, plane_normal)
                    prev = wp.dot(last - plane_point, plane_normal)
                    if cur != dtype(0.0) and cur * prev <= dtype(0.0):
                        side = dtype(SURFACE_OFFSET)
                        if prev < dtype(0.0):
                            side = -side
                        target = p - plane_normal * (cur - side)
                        position[i] = last + (target - last) * (dtype(1.0) - plane_friction)
                if wp.static(has_sphere):
                    p = position[i]
                    offset = p - sphere_origin
                    dist = wp.length(offset)
                    if dist < sphere_radius and dist > dtype(0.0):
                        target = sphere_origin + offset * (sphere_radius / dist)
                        last = last_position[i]
                        position[i] = last + (target - last) * (dtype(1.0) - sphere_friction)

        for s in range(spring_a.shape[0]):
            a = spring_a[s]
            b = spring_b[s]
            d = position[b] - position[a]
            length = wp.length(d)
            limit = dtype(MAX_STRETCH) * rest_length[s]
            if length > limit:
                u = d / length
                excess = length - limit
                pa = pinned[a] != 0
                pb = pinned[b] != 0
                if pa and not pb:
                    position[b] = position[b] - u * excess
                elif pb and not pa:
                    position[a] = position[a] + u * excess
                elif not pa and not pb:
                    position[a] = position[a] + u * (dtype(0.5) * excess)
                    position[b] = position[b] - u * (dtype(0.5) * excess)

    return cs184_step
