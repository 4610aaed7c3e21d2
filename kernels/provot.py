"""Provot's deformation constraint: no spring longer than 110% of its rest length.

CS184 corrects the springs one after the other, in place, so each correction sees the previous ones. In parallel
every mass gathers the corrections of its (up to twelve) springs from one snapshot and moves by their mean.
The mean, not the sum: a mass pulled by several over-stretched springs at once would overshoot with the sum, and on
pinned2 the summed form diverges. One pass of the mean form does not clamp every spring exactly to 1.1 * rest; the
tests measure how far it stays. All springs are constrained, enabled or not, as in CS184.
"""


import functools

import warp as wp

from .stencil import DIRECTION_OFFSETS, in_grid, vector_type

MAX_STRETCH = 1.1


@functools.cache
def provot_kernel(dtype):
    vec3 = vector_type(dtype)

    @wp.func
    def correction(xi: vec3, xj: vec3, rest: dtype, share: dtype):
        # Moves i towards j by its share of the excess length beyond MAX_STRETCH * rest; zero if not over-stretched.
        d = xj - xi
        length = wp.length(d)
        limit = dtype(MAX_STRETCH) * rest
        if length > limit:
            return d * (share * (length - limit) / length)
        return vec3(dtype(0.0))

    @wp.func
    def share_of(pinned_j: int):
        # Both free: half each. The other end pinned: all of it on this one.
        if pinned_j != 0:
            return dtype(1.0)
        return dtype(0.5)

    @wp.kernel(module="unique")
    def provot(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array2d(dtype=dtype),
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
        total = vec3(dtype(0.0))
        count = int(0)
        if pinned[i] == 0:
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
                        c = correction(xi, x_in[tid + j - i], rest_length[d, anchor], share_of(pinned[j]))
                        if wp.length_sq(c) > dtype(0.0):
                            total += c
                            count += 1
        if count > 0:
            delta = total / dtype(count)
            x_out[tid] = xi + delta
            v_out[tid] = v_in[tid] + delta
        else:
            x_out[tid] = xi
            v_out[tid] = v_in[tid]

    return provot
