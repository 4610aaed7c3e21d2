"""Provot's deformation constraint: no spring longer than 110% of its rest length.

CS184 corrects the springs one after the other, in place, so each correction sees the previous ones. In parallel
every mass gathers the corrections of its (up to twelve) springs from one snapshot and moves by their mean.
The mean, not the sum: a mass pulled by several over-stretched springs at once would overshoot with the sum, and on
pinned2 the summed form diverges. One pass of the mean form does not clamp every spring exactly to 1.1 * rest; the
tests measure how far it stays. All springs are constrained, enabled or not, as in CS184.

The divisor of the mean is continuous, so that the step is continuous in the positions (and so in the material):
a plain mean's divisor jumps by one when a spring crosses its limit, which moves a mass already corrected by its
other springs by a finite amount, and a loss then has a jump wherever that happens. Instead each spring counts in
the divisor with a weight that rises smoothly from 0 at ``1 - RAMP`` of its limit to 1 at the limit
(:func:`weight_func`), and the sum of the corrections is divided by the larger of 1 and the summed weights. A
spring counts fully by the time it is corrected and its correction starts from zero, so nothing jumps. The divisor
is never below the plain mean's: a form that counted an entering spring less (a weight rising past the limit)
corrects more strongly than the mean, and measured on pinned2 without damping it adds energy, where the plain
mean and CS184's own pass remove it. Where no spring of a mass is within 0.5% below its limit this is the plain
mean bit for bit (docs/gradients.md).

Two forms, as for the spring forces (see kernels/integrate.py): ``grid_provot_kernel`` (kernels/grid_step.py)
gathers per mass (CUDA and the differentiable solver); the CPU forward solver visits each spring once with
``provot_scatter_kernel``, adds its corrections and counts to both ends, and applies the means with
kernels/accumulate.py: on one CPU core that costs less than the gather, which evaluates every spring twice
(docs/benchmarks.md).
"""


import functools

import warp as wp

from .integrate import rest_lengths_type
from .stencil import pinned_func, vector_type

MAX_STRETCH = 1.1
RAMP = 0.005  # a spring counts in the mean from (1 - RAMP) * its limit, fully from its limit on


@functools.cache
def weight_func(dtype):
    """``weight(length, limit)``: a spring's weight in the mean of its masses' corrections, smoothstep from 0 at
    ``(1 - RAMP) * limit`` to 1 at ``limit`` (continuous with its derivative, so the tape sees no kink at either
    end). A caller rules out shorter springs first: every spring of length above ``0.995 * limit`` must be given
    its weight, which the callers' first test (squared length above ``0.99 * limit^2``) guarantees."""

    @wp.func
    def weight(length: dtype, limit: dtype):
        t = wp.clamp((length - (dtype(1.0) - dtype(RAMP)) * limit) / (dtype(RAMP) * limit), dtype(0.0), dtype(1.0))
        return t * t * (dtype(3.0) - dtype(2.0) * t)

    return weight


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
def provot_scatter_kernel(dtype, has_pins: bool = True):
    """Kernel adding each over-stretched spring's corrections to its free ends; one thread per grid row, in order.

    Launched over ``K * nh`` rows (K copies); ``acc_out`` gets, per mass, xyz: summed correction, w: summed weight
    (:func:`weight_func`), which kernels/accumulate.py turns into the weighted mean. Each correction is computed as in
    :func:`~kernels.grid_step.grid_provot_kernel`, bit for bit; only the order of the sums differs. As in
    :func:`~kernels.integrate.spring_force_kernel`, a thread carries along its row the positions the next masses
    read again, and reads each mass's six rest lengths as one vector. Nothing has been added to a mass when the
    thread reaches it (its springs are anchored at it or at later masses, and the CPU runs a launch's threads one
    after the other), so its own corrections are stored, not added, and ``acc_out`` needs no clearing, which saves
    a clearing pass (docs/benchmarks.md). ``has_pins``: without pins no pin flag is read.
    """
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    share_of = share_func(dtype)
    is_pinned = pinned_func(has_pins)
    weight = weight_func(dtype)

    @wp.func
    def correct(acc_out: wp.array(dtype=vec4), xi: vec3, xj: vec3, rest: dtype, pinned_i: int, pinned_j: int,
                j: int, mine: vec4):
        # The spring (i, j): i's share of the correction goes to ``mine`` (returned), j's to acc_out[j].
        d = xj - xi
        limit = dtype(MAX_STRETCH) * rest
        # Most springs are not over-stretched: rule them out without a square root (0.99: rounding margin).
        # (nor those further than RAMP below the limit, which have no weight: weight_func).
        if wp.dot(d, d) > dtype(0.99) * limit * limit:
            length = wp.length(d)
            w = weight(length, limit)
            excess = dtype(0.0)
            if length > limit:
                excess = (length - limit) / length
            if pinned_i == 0:
                c = d * (share_of(pinned_j) * excess)
                mine += vec4(c[0], c[1], c[2], w)
            if pinned_j == 0:
                c = -d * (share_of(pinned_i) * excess)
                wp.atomic_add(acc_out, j, vec4(c[0], c[1], c[2], w))
        return mine

    @wp.kernel(module="unique")
    def provot_scatter(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array(dtype=rest_lengths_type(dtype)),
        pinned: wp.array(dtype=wp.int32),
        # State in:
        x_in: wp.array(dtype=vec3),
        # Out:
        acc_out: wp.array(dtype=vec4),
    ):
        row = wp.tid()
        copy = row // nh
        py = row - copy * nh
        first = copy * nw * nh
        base = row * nw
        # Directions in the order of DIRECTION_OFFSETS: (x - 1, y), (x, y - 1), (x - 1, y - 1), (x + 1, y - 1),
        # (x - 2, y), (x, y - 2).
        x_left = vec3(dtype(0.0))  # (x - 1, y)
        x_left2 = vec3(dtype(0.0))  # (x - 2, y)
        up_left = vec3(dtype(0.0))  # (x - 1, y - 1)
        up = vec3(dtype(0.0))  # (x, y - 1)
        if py >= 1:
            up = x_in[base - nw]
        for px in range(nw):
            tid = base + px
            i = tid - first
            xi = x_in[tid]
            rest = rest_length[i]
            p = is_pinned(pinned, i)
            up_right = vec3(dtype(0.0))  # (x + 1, y - 1)
            if py >= 1 and px + 1 < nw:
                up_right = x_in[tid - nw + 1]
            mine = vec4(dtype(0.0))  # nothing has reached (x, y) yet: its springs are anchored at it or after it
            if px >= 1:
                mine = correct(acc_out, xi, x_left, rest[0], p, is_pinned(pinned, i - 1), tid - 1, mine)
            if px >= 2:
                mine = correct(acc_out, xi, x_left2, rest[4], p, is_pinned(pinned, i - 2), tid - 2, mine)
            if py >= 1:
                mine = correct(acc_out, xi, up, rest[1], p, is_pinned(pinned, i - nw), tid - nw, mine)
                if px >= 1:
                    mine = correct(acc_out, xi, up_left, rest[2], p, is_pinned(pinned, i - nw - 1), tid - nw - 1, mine)
                if px + 1 < nw:
                    mine = correct(acc_out, xi, up_right, rest[3], p, is_pinned(pinned, i - nw + 1), tid - nw + 1, mine)
            if py >= 2:
                mine = correct(acc_out, xi, x_in[tid - 2 * nw], rest[5], p, is_pinned(pinned, i - 2 * nw), tid - 2 * nw, mine)
            acc_out[tid] = mine
            x_left2 = x_left
            x_left = xi
            up_left = up
            up = up_right

    return provot_scatter
