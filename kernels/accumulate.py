"""Applying accumulated corrections: every mass moves by the mean of the corrections added to it.

The CPU forward solver's Provot kernel adds each correction and a count of 1 to a ``vec4`` per mass (xyz: sum,
w: count). This kernel turns those sums into the order-independent mean (see kernels/provot.py). Masses that must
not move (pinned ones) are never given a correction, so they keep ``count = 0``. The self-collision over its
neighbour list takes the same means inside its own pass (kernels/self_collision.py); Provot's in a pass of their
own, which is cheaper than taking them inside the scatter kernel (docs/benchmarks.md).
"""

import functools

import warp as wp

from .stencil import vector_type


@functools.cache
def apply_mean_kernel(dtype):
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)

    @wp.kernel(module="unique")
    def apply_mean(
        # Model:
        scale: dtype,  # the mean is multiplied by this (self-collision: 1 / substeps)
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
        if a[3] > dtype(0.0):
            delta = vec3(a[0], a[1], a[2]) * (scale / a[3])
            x_out[tid] = x_in[tid] + delta
            v_out[tid] = v_in[tid] + delta
        else:
            x_out[tid] = x_in[tid]
            v_out[tid] = v_in[tid]

    return apply_mean
