"""Provot's deformation constraint: no spring longer than 110% of its rest length.

CS184 corrects the springs one after the other, in place, so each correction sees the previous ones. In parallel
every mass gathers the corrections of its (up to twelve) springs from one snapshot and moves by their mean.
The mean, not the sum: a mass pulled by several over-stretched springs at once would overshoot with the sum, and on
pinned2 the summed form diverges. One pass of the mean form does not clamp every spring exactly to 1.1 * rest; the
tests measure how far it stays. All springs are constrained, enabled or not, as in CS184.

Two forms, as for the spring forces (see kernels/integrate.py): ``grid_provot_kernel`` (kernels/grid_step.py)
gathers per mass (CUDA and the differentiable solver); the CPU forward solver visits each spring once with
``provot_scatter_kernel``, adds its corrections and counts to both ends, and applies the means with
kernels/accumulate.py (47 us against 100 us per step at 50 x 50 on one CPU core).
"""


import functools

import warp as wp

from .stencil import DIRECTION_OFFSETS, in_grid, vector_type

MAX_STRETCH = 1.1


@functools.cache
def share_func(dtype):
    @wp.func
    def share_of(pinned_j: int):
        # Both free: half each. The other end pinned: all of it on this one.
        if pinned_j != 0:
            return dtype(1.0)
        return dtype(0.5)

    return share_of


@functools.cache
def provot_scatter_kernel(dtype):
    """Kernel adding each over-stretched spring's corrections to its free ends; one thread per grid row.

    Launched over ``K * nh`` rows (K copies). ``acc_out`` (xyz: summed correction, w: count) must start at zero;
    kernels/accumulate.py turns it into the mean. Each correction is computed as in :func:`~kernels.grid_step.grid_provot_kernel`, bit for
    bit; only the order of the sums differs.
    """
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    share_of = share_func(dtype)

    @wp.kernel(module="unique")
    def provot_scatter(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array2d(dtype=dtype),
        pinned: wp.array(dtype=wp.int32),
        # State in:
        x_in: wp.array(dtype=vec3),
        # Out (accumulated):
        acc_out: wp.array(dtype=vec4),
    ):
        row = wp.tid()
        copy = row // nh
        py = row - copy * nh
        for px in range(nw):
            tid = row * nw + px
            i = tid - copy * nw * nh
            xi = x_in[tid]
            pinned_i = pinned[i]
            for s in range(wp.static(len(DIRECTION_OFFSETS))):
                dx = wp.static(DIRECTION_OFFSETS[s][0])
                dy = wp.static(DIRECTION_OFFSETS[s][1])
                if in_grid(px + dx, py + dy, nw, nh):  # i anchors the spring towards j
                    j = tid + dy * nw + dx
                    d = x_in[j] - xi
                    limit = dtype(MAX_STRETCH) * rest_length[s, i]
                    # Most springs are not over-stretched: rule them out without a square root (0.99: rounding
                    # margin).
                    if wp.dot(d, d) > dtype(0.99) * limit * limit:
                        length = wp.length(d)
                        if length > limit:
                            pinned_j = pinned[i + dy * nw + dx]
                            excess = (length - limit) / length
                            if pinned_i == 0:
                                c = d * (share_of(pinned_j) * excess)
                                wp.atomic_add(acc_out, tid, vec4(c[0], c[1], c[2], dtype(1.0)))
                            if pinned_j == 0:
                                c = -d * (share_of(pinned_i) * excess)
                                wp.atomic_add(acc_out, j, vec4(c[0], c[1], c[2], dtype(1.0)))

    return provot_scatter
