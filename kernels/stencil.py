"""Grid-stencil helpers shared by the spring-force and Provot kernels.

Mass ``i = y * nw + x`` anchors the spring of direction ``d`` that goes to ``(x + dx, y + dy)`` and is the far end of
the spring of the same direction anchored at ``(x - dx, y - dy)``. Gathering both gives every spring incident to a
mass without atomics: each spring is evaluated twice (once per end), which costs arithmetic but no write conflicts
(CUDA, differentiable solver). The CPU forward solver scatters instead: each mass evaluates the springs it anchors,
once, and adds the result to both ends; all six directions point to lower indices (dy < 0, or dy = 0 and dx < 0).
"""


import functools

import warp as wp

# (dx, dy, kind) of the six spring directions a mass anchors, in CS184's order; kind 0 structural, 1 shearing,
# 2 bending: structural to (x-1, y) and (x, y-1), shearing to (x-1, y-1) and (x+1, y-1), bending to (x-2, y) and
# (x, y-2). The one table of the stencil: the model, the kernels and the renderer all read it.
SPRING_DIRECTIONS = ((-1, 0, 0), (0, -1, 0), (-1, -1, 1), (1, -1, 1), (-2, 0, 2), (0, -2, 2))
DIRECTION_OFFSETS = tuple((dx, dy) for dx, dy, _ in SPRING_DIRECTIONS)
BENDING_KS_SCALE = 0.2  # CS184 uses 0.2 * ks for bending springs


@functools.cache
def vector_type(dtype):
    return wp.types.vector(3, dtype)


# How far the stencil reaches from a mass: two masses (the bending springs).
STENCIL_REACH = 2


@wp.func
def in_grid(x: int, y: int, nw: int, nh: int):
    return x >= 0 and x < nw and y >= 0 and y < nh


@wp.func
def stencil_inside(x: int, y: int, nw: int, nh: int):
    """Whether every neighbour the stencil reaches from mass (x, y) is in the grid."""
    return x >= STENCIL_REACH and x < nw - STENCIL_REACH and y >= STENCIL_REACH and y < nh - STENCIL_REACH


@functools.cache
def neighbour_test_func(interior: bool):
    """``has_neighbour(x, y, nw, nh)``: :func:`in_grid`, or, for code that only runs where :func:`stencil_inside`
    holds, a constant True: the compiler then drops the tests, and with them the branches that kept it from issuing
    the stencil's loads together."""
    if not interior:
        return in_grid

    @wp.func
    def always(x: int, y: int, nw: int, nh: int):
        return True

    return always


@functools.cache
def pinned_func(has_pins: bool):
    """``is_pinned(pinned, i)``: without pins in the scene, a constant 0, and no read."""

    @wp.func
    def is_pinned(pinned: wp.array(dtype=wp.int32), i: int):
        if wp.static(has_pins):
            return pinned[i]
        return 0

    return is_pinned


@functools.cache
def box_funcs(dtype):
    """``(lower, upper)``: the componentwise minimum and maximum of two vectors, for growing a bounding box.

    By comparison, from +-inf: a NaN coordinate is skipped, as with ``wp.min`` and ``wp.max``, which also sort out
    NaNs and cost more in the CPU's box loops (docs/benchmarks.md).
    """
    vec3 = vector_type(dtype)

    @wp.func
    def lower(a: vec3, b: vec3):
        return vec3(wp.where(b[0] < a[0], b[0], a[0]), wp.where(b[1] < a[1], b[1], a[1]),
                    wp.where(b[2] < a[2], b[2], a[2]))

    @wp.func
    def upper(a: vec3, b: vec3):
        return vec3(wp.where(b[0] > a[0], b[0], a[0]), wp.where(b[1] > a[1], b[1], a[1]),
                    wp.where(b[2] > a[2], b[2], a[2]))

    return lower, upper
