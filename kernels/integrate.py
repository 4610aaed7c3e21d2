"""Spring forces, gravity and the CS184 Verlet step, fused in one gather kernel per mass.

The state carries the per-step displacement ``v = x - x_last`` instead of ``x_last``. CS184 writes
``x_new = x + (1 - d) * (x - x_last) + a * dt^2``; in float32 with positions near 1 both the difference
``x - x_last`` and the sum lose the gravity increment ``a * dt^2`` (about 20 ulp of x at 30 substeps, less than one
ulp from about 200). Carrying ``v`` keeps the small terms at their own scale, ``v_new = (1 - d) * v + a * dt^2``,
and ``x`` gets one rounding per step, ``x_new = x + v_new``.
"""


import functools

import warp as wp

from .stencil import DIRECTION_OFFSETS, in_grid, vector_type

BENDING_KS_SCALE = 0.2


@functools.cache
def verlet_kernel(dtype, structural: bool, shearing: bool, bending: bool):
    """Kernel computing gravity + enabled spring forces and one Verlet step, over ``K * N`` masses (K copies)."""
    vec3 = vector_type(dtype)
    kinds = (structural, structural, shearing, shearing, bending, bending)
    enabled = tuple(d for d in range(6) if kinds[d])
    scales = tuple(float(BENDING_KS_SCALE) if d >= 4 else 1.0 for d in range(6))

    @wp.func
    def hooke(xi: vec3, xj: vec3, rest: dtype, k: dtype):
        # Force on i from the spring (i, j): k * (|xj - xi| - rest) along the unit vector towards j.
        d = xj - xi
        length = wp.length(d)
        if length > dtype(0.0):
            return d * (k * (length - rest) / length)
        return vec3(dtype(0.0))

    @wp.kernel(module="unique")
    def verlet(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array2d(dtype=dtype),
        pinned: wp.array(dtype=wp.int32),
        ks: wp.array(dtype=dtype),
        damping: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        gravity: vec3,
        dt: dtype,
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
        if pinned[i] != 0:
            x_out[tid] = x_in[tid]
            v_out[tid] = vec3(dtype(0.0))
            return
        px = i % nw
        py = i // nw
        xi = x_in[tid]
        m = mass[copy]
        k = ks[copy]
        f = gravity * m
        for s in range(wp.static(len(enabled))):
            d = wp.static(enabled[s])
            dx = wp.static(DIRECTION_OFFSETS[enabled[s]][0])
            dy = wp.static(DIRECTION_OFFSETS[enabled[s]][1])
            kd = k * dtype(wp.static(scales[enabled[s]]))
            if in_grid(px + dx, py + dy, nw, nh):  # i anchors the spring towards (px+dx, py+dy)
                f += hooke(xi, x_in[tid + dy * nw + dx], rest_length[d, i], kd)
            if in_grid(px - dx, py - dy, nw, nh):  # i is the far end of the spring anchored at (px-dx, py-dy)
                f += hooke(xi, x_in[tid - dy * nw - dx], rest_length[d, i - dy * nw - dx], kd)
        # Sum the small terms first: they are far below the scale of x.
        v_new = (dtype(1.0) - damping[copy]) * v_in[tid] + f * (dt * dt / m)
        x_out[tid] = xi + v_new
        v_out[tid] = v_new

    return verlet
