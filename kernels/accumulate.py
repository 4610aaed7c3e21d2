"""Applying accumulated corrections: every mass moves by the mean of the corrections added to it.

The CPU forward solver's Provot kernel adds each correction and its weight to a ``vec4`` per mass (xyz: sum, w:
summed weights; the self-collision's weights are 1, a count). This kernel turns those sums into the
order-independent mean, the sum divided by the larger of 1 and the weights (see kernels/provot.py). Masses that
must not move (pinned ones) are never given a correction, so they keep ``w = 0``. The self-collision over its
neighbour list takes the same means inside its own pass (kernels/self_collision.py); Provot's in a pass of their
own, which is cheaper than taking them inside the scatter kernel (docs/benchmarks.md).
"""

import functools

import warp as wp

from .collide import colliders_struct, sphere_hold_func
from .stencil import pinned_func, vector_type


@functools.cache
def apply_mean_kernel(dtype, *, sphere: bool = False, has_pins: bool = True):
    """``sphere``: then every free mass inside the sphere is moved onto it (kernels/collide.py ``sphere_hold_func``),
    the corrections applied; ``has_pins``: without pins no pin flag is read."""
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    hold = sphere_hold_func(dtype)
    is_pinned = pinned_func(has_pins)

    @wp.kernel(module="unique")
    def apply_mean(
        # Model:
        scale: dtype,  # the mean is multiplied by this (self-collision: 1 / substeps)
        n: int,  # masses a copy
        pinned: wp.array(dtype=wp.int32),
        colliders: colliders_struct(dtype),
        # State in:
        acc: wp.array(dtype=vec4),
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        a = acc[tid]
        x = x_in[tid]
        v = v_in[tid]
        if a[3] > dtype(0.0):
            delta = vec3(a[0], a[1], a[2]) * (scale / wp.max(a[3], dtype(1.0)))
            x = x + delta
            v = v + delta
        if wp.static(sphere):
            if is_pinned(pinned, tid % n) == 0:
                held = hold(x, colliders.sphere_origin, colliders.sphere_radius)
                v = v + (held - x)
                x = held
        x_out[tid] = x
        v_out[tid] = v

    return apply_mean
