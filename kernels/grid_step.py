"""The gather kernels of a regular cloth grid: a step in two passes over the masses (CUDA, differentiable solver).

A step must see every mass's new position before Provot can compare spring lengths, so it takes at least two
passes: ``grid_verlet_kernel`` (gravity, springs, Verlet and, where the scene has them and no self-collision comes
between, the plane and sphere responses) and ``grid_provot_kernel``. Each pass reads x and v once and writes them
once; the neighbours' positions come from the cache (the stencil reaches two rows either way). Against one kernel
per stage (verlet, plane, provot: 216 bytes a mass, each pass also reading six rest lengths and the pin flags), this
moves 96 bytes a mass on a scene without pins and with uniform rest lengths, the only extra bytes being what a scene
needs:

- ``uniform_rest``: on a flat grid every spring of a direction has the same rest length, passed as six numbers
  instead of read per spring (a vertical CS184 cloth has a random z offset per mass, so its rest lengths differ and
  are read from the (6, N) array);
- ``has_pins``: a scene without pins reads no pin flags.

The springs are gathered per mass: each mass evaluates the (up to twelve) springs it touches, so every spring is
evaluated twice, once per end, without atomics (deterministic). Provot moves each free mass by the mean of its
springs' corrections (see kernels/provot.py for why the mean). The differentiable solver runs the same kernels
stage by stage (colliders in their own launches, see warpcloth/solver.py), so that each stage's gradient can be
checked alone. Written for batches: thread ``tid`` is mass ``tid % N`` of copy ``tid // N``, with material values
per copy.
"""


import functools

import warp as wp

from .collide import plane_contact_func, sphere_contact_func
from .integrate import KS_SCALES, hooke_func
from .provot import MAX_STRETCH, share_func
from .stencil import DIRECTION_OFFSETS, in_grid, vector_type

vec6 = functools.cache(lambda dtype: wp.types.vector(6, dtype))


@functools.cache
def rest_length_func(dtype, uniform_rest: bool):
    """``rest(rest_length, rest_uniform, d, anchor)``: the rest length of the spring ``anchor`` holds in direction d."""

    @wp.func
    def rest(rest_length: wp.array2d(dtype=dtype), rest_uniform: vec6(dtype), d: int, anchor: int):
        if wp.static(uniform_rest):
            return rest_uniform[d]
        return rest_length[d, anchor]

    return rest


@functools.cache
def pinned_func(has_pins: bool):
    """``is_pinned(pinned, i)``: without pins in the scene, a constant, and no read."""

    @wp.func
    def is_pinned(pinned: wp.array(dtype=wp.int32), i: int):
        if wp.static(has_pins):
            return pinned[i]
        return 0

    return is_pinned


@functools.cache
def grid_verlet_kernel(dtype, directions: tuple[int, ...], uniform_rest: bool, has_pins: bool, plane: bool,
                       sphere: bool):
    """Kernel: gravity and the springs of the enabled ``directions``, Verlet, then the plane and the sphere (CS184's
    order) where ``plane``/``sphere`` are set; over ``K * N`` masses."""
    vec3 = vector_type(dtype)
    hooke = hooke_func(dtype)
    rest = rest_length_func(dtype, uniform_rest)
    is_pinned = pinned_func(has_pins)
    plane_contact = plane_contact_func(dtype)
    sphere_contact = sphere_contact_func(dtype)

    @wp.kernel(module="unique")
    def grid_verlet(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array2d(dtype=dtype),
        rest_uniform: vec6(dtype),
        pinned: wp.array(dtype=wp.int32),
        ks: wp.array(dtype=dtype),
        damping: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        gravity: vec3,
        dt: dtype,
        # Colliders (unused where the scene has none):
        plane_point: vec3,
        plane_normal: vec3,
        plane_offset: dtype,
        plane_friction: wp.array(dtype=dtype),
        sphere_origin: vec3,
        sphere_radius: dtype,
        sphere_friction: wp.array(dtype=dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        n = nw * nh
        copy = tid // n
        i = tid - copy * n
        xi = x_in[tid]
        if is_pinned(pinned, i) != 0:
            x_out[tid] = xi
            v_out[tid] = vec3(dtype(0.0))
            return
        px = i % nw
        py = i // nw
        m = mass[copy]
        k = ks[copy]
        f = gravity * m
        for s in range(wp.static(len(directions))):
            d = wp.static(directions[s])
            dx = wp.static(DIRECTION_OFFSETS[directions[s]][0])
            dy = wp.static(DIRECTION_OFFSETS[directions[s]][1])
            kd = k * dtype(wp.static(KS_SCALES[directions[s]]))
            if in_grid(px + dx, py + dy, nw, nh):  # i anchors the spring towards (px+dx, py+dy)
                f += hooke(xi, x_in[tid + dy * nw + dx], rest(rest_length, rest_uniform, d, i), kd)
            if in_grid(px - dx, py - dy, nw, nh):  # i is the far end of the spring anchored at (px-dx, py-dy)
                f += hooke(xi, x_in[tid - dy * nw - dx], rest(rest_length, rest_uniform, d, i - dy * nw - dx), kd)
        # Sum the small terms first: they are far below the scale of x (kernels/integrate.py).
        v = (dtype(1.0) - damping[copy]) * v_in[tid] + f * (dt * dt / m)
        x = xi + v
        if wp.static(plane):
            x, v = plane_contact(x, v, xi, plane_point, plane_normal, plane_offset, dtype(1.0) - plane_friction[copy])
        if wp.static(sphere):
            x, v = sphere_contact(x, v, xi, sphere_origin, sphere_radius, dtype(1.0) - sphere_friction[copy])
        x_out[tid] = x
        v_out[tid] = v

    return grid_verlet


@functools.cache
def grid_provot_kernel(dtype, uniform_rest: bool, has_pins: bool):
    """Kernel: Provot's constraint on every spring (enabled or not), each free mass moved by the mean correction."""
    vec3 = vector_type(dtype)
    share_of = share_func(dtype)
    rest = rest_length_func(dtype, uniform_rest)
    is_pinned = pinned_func(has_pins)

    @wp.kernel(module="unique")
    def grid_provot(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array2d(dtype=dtype),
        rest_uniform: vec6(dtype),
        pinned: wp.array(dtype=wp.int32),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        n = nw * nh
        i = tid - (tid // n) * n
        xi = x_in[tid]
        vi = v_in[tid]
        total = vec3(dtype(0.0))
        count = int(0)
        if is_pinned(pinned, i) == 0:
            px = i % nw
            py = i // nw
            for d in range(wp.static(len(DIRECTION_OFFSETS))):
                dx = wp.static(DIRECTION_OFFSETS[d][0])
                dy = wp.static(DIRECTION_OFFSETS[d][1])
                for sign in range(2):
                    s = 1 - 2 * sign  # +1: i anchors the spring; -1: i is its far end
                    if in_grid(px + s * dx, py + s * dy, nw, nh):
                        j = i + s * (dy * nw + dx)
                        anchor = i
                        if s < 0:
                            anchor = j
                        e = x_in[tid + j - i] - xi
                        length = wp.length(e)
                        limit = dtype(MAX_STRETCH) * rest(rest_length, rest_uniform, d, anchor)
                        if length > limit:
                            total += e * (share_of(is_pinned(pinned, j)) * (length - limit) / length)
                            count += 1
        if count > 0:
            delta = total / dtype(count)
            xi = xi + delta
            vi = vi + delta
        x_out[tid] = xi
        v_out[tid] = vi

    return grid_provot
