"""Spring forces, gravity and the CS184 Verlet step: the CPU forward solver's kernels, and what all forms share.

The CPU forward solver evaluates each spring once: ``spring_force_kernel`` adds its Hooke force to both ends with
atomics (on the CPU the threads of a launch run one after the other, so the sums are deterministic there too), then
``verlet_update_kernel`` integrates. CUDA and the differentiable solver gather instead (kernels/grid_step.py): each
mass evaluates the (up to twelve) springs it touches, so every spring is evaluated twice, without atomics. Once per
spring halves the square roots and divisions, which limit the spring pass on one CPU core (docs/benchmarks.md).

The state carries the per-step displacement ``v = x - x_last`` instead of ``x_last``. CS184 writes
``x_new = x + (1 - d) * (x - x_last) + a * dt^2``; in float32 with positions near 1 both the difference
``x - x_last`` and the sum lose the gravity increment ``a * dt^2`` (about 20 ulp of x at 30 substeps, less than one
ulp from about 200). Carrying ``v`` keeps the small terms at their own scale, ``v_new = (1 - d) * v + a * dt^2``,
and ``x`` gets one rounding per step, ``x_new = x + v_new``.
"""


import functools

import warp as wp

from .stencil import BENDING_KS_SCALE, SPRING_DIRECTIONS, pinned_func, vector_type


def enabled_directions(structural: bool, shearing: bool, bending: bool) -> tuple[int, ...]:
    kinds = (structural, structural, shearing, shearing, bending, bending)
    return tuple(d for d in range(6) if kinds[d])


KS_SCALES = tuple(BENDING_KS_SCALE if kind == 2 else 1.0 for _, _, kind in SPRING_DIRECTIONS)  # per direction


# nvcc does not fuse 1 / sqrt(x) into one reciprocal square root, even with fast math; CUDA's rsqrtf does (2 ulp).
RECIPROCAL_SQRT = """
#if defined(__CUDA_ARCH__)
return rsqrtf(x);
#else
return 1.0f / sqrtf(x);
#endif
"""


@wp.func_native(RECIPROCAL_SQRT)
def reciprocal_sqrt(x: wp.float32) -> wp.float32: ...


# The reciprocal-root form of a spring force clamps |d|^2 below at this before its reciprocal root, which would be
# infinite for 0 (and, with fast math's flush to zero, for any square under 1e-38). Coincident ends (d = 0) then get
# a zero force; a spring shorter than 1e-15 a force of d / 1e-15 times k * rest, at most the exact form's k * rest,
# along the same direction.
COINCIDENT_SQUARED_LENGTH = 1e-30


@functools.cache
def hooke_func(dtype, branch_free: bool = False, reciprocal_root: bool = False):
    """``hooke(xi, xj, rest, k)``: the force on i from the spring (i, j), k * (|xj - xi| - rest) along the unit
    vector towards j, and zero for coincident ends.

    ``branch_free``: the same result bit for bit, chosen by a select instead of a branch, so that a gather of many
    springs has no branch between its loads (forward kernels only: the adjoint of the unchosen quotient is 0/0 for
    coincident ends, which would poison a gradient).

    ``reciprocal_root``: the same force as d * (k - k * rest / |d|), from one reciprocal square root of |d|^2
    (clamped below at ``COINCIDENT_SQUARED_LENGTH``, so that coincident ends give d * finite = 0) where the exact
    form takes a square root, a reciprocal and a select: fewer instructions and special-function operations a
    spring in the fast-math CUDA kernels (docs/gpu.md). Different rounding (a few ulp), no branch, forward kernels
    only."""
    vec3 = vector_type(dtype)
    if reciprocal_root and dtype != wp.float32:
        raise ValueError(f"the reciprocal-root spring force is float32 only, got {dtype}")

    @wp.func
    def hooke(xi: vec3, xj: vec3, rest: dtype, k: dtype):
        d = xj - xi
        length = wp.length(d)
        if length > dtype(0.0):
            return d * (k * (length - rest) / length)
        return vec3(dtype(0.0))

    @wp.func
    def hooke_select(xi: vec3, xj: vec3, rest: dtype, k: dtype):
        d = xj - xi
        length = wp.length(d)
        # Coincident ends: d is zero, and so is d times the chosen zero.
        return d * wp.where(length > dtype(0.0), k * (length - rest) / length, dtype(0.0))

    @wp.func
    def hooke_reciprocal_root(xi: vec3, xj: vec3, rest: dtype, k: dtype):
        d = xj - xi
        inverse_length = reciprocal_sqrt(wp.max(wp.dot(d, d), dtype(COINCIDENT_SQUARED_LENGTH)))
        return d * (k - (k * rest) * inverse_length)

    if reciprocal_root:
        return hooke_reciprocal_root
    return hooke_select if branch_free else hooke


@functools.cache
def rest_lengths_type(dtype):
    """The six rest lengths a mass anchors (one per direction, 0 where it anchors none): the CPU kernels read them
    as one vector per mass, the rows of ``ClothGrid.rest_length`` transposed."""
    return wp.types.vector(6, dtype)


@functools.cache
def spring_force_kernel(dtype, structural: bool, shearing: bool, bending: bool):
    """Kernel adding the Hooke force of every enabled spring to both of its ends; one thread per grid row, in order.

    Launched over ``K * nh`` rows (K copies). Each mass handles the springs it anchors, which all point to lower
    indices (see kernels/stencil.py), so a launch visits every spring once. A thread walks its row, which spares the
    divisions that recover (x, y) from a mass index (CPU forward solver), and carries along the row what the next
    masses need again: the positions of (x - 1, y), (x - 2, y), (x - 1, y - 1) and (x, y - 1), each loaded once, and
    the forces on (x - 1, y) and (x - 2, y) so far. A mass's springs from its own row are all in once the thread is
    two masses past it; the rows after it, whose threads come later (the CPU runs a launch's threads one after the
    other), only add to it. So it is stored then, not added, and ``force_out`` needs no clearing: both the loads
    carried along and the clearing pass saved make the pass cheaper (docs/benchmarks.md, with what else was tried).
    """
    vec3 = vector_type(dtype)
    on = tuple(d in enabled_directions(structural, shearing, bending) for d in range(6))
    hooke = hooke_func(dtype)

    @wp.kernel(module="unique")
    def spring_forces(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array(dtype=rest_lengths_type(dtype)),
        ks: wp.array(dtype=dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        # Out:
        force_out: wp.array(dtype=vec3),
    ):
        row = wp.tid()
        copy = row // nh
        py = row - copy * nh
        first = copy * nw * nh
        base = row * nw
        k = ks[copy]
        k_bend = k * dtype(wp.static(KS_SCALES[4]))
        x_left = vec3(dtype(0.0))  # (x - 1, y)
        x_left2 = vec3(dtype(0.0))  # (x - 2, y)
        up_left = vec3(dtype(0.0))  # (x - 1, y - 1)
        up = vec3(dtype(0.0))  # (x, y - 1)
        if py >= 1:
            up = x_in[base - nw]
        f_left = vec3(dtype(0.0))
        f_left2 = vec3(dtype(0.0))
        for px in range(nw):
            tid = base + px
            xi = x_in[tid]
            rest = rest_length[tid - first]
            up_right = vec3(dtype(0.0))  # (x + 1, y - 1)
            if py >= 1 and px + 1 < nw:
                up_right = x_in[tid - nw + 1]
            fi = vec3(dtype(0.0))
            if wp.static(on[0]):
                if px >= 1:
                    f = hooke(xi, x_left, rest[0], k)
                    fi += f
                    f_left -= f
            if wp.static(on[4]):
                if px >= 2:
                    f = hooke(xi, x_left2, rest[4], k_bend)
                    fi += f
                    f_left2 -= f
            if py >= 1:
                if wp.static(on[1]):
                    f = hooke(xi, up, rest[1], k)
                    fi += f
                    wp.atomic_sub(force_out, tid - nw, f)
                if wp.static(on[2]):
                    if px >= 1:
                        f = hooke(xi, up_left, rest[2], k)
                        fi += f
                        wp.atomic_sub(force_out, tid - nw - 1, f)
                if wp.static(on[3]):
                    if px + 1 < nw:
                        f = hooke(xi, up_right, rest[3], k)
                        fi += f
                        wp.atomic_sub(force_out, tid - nw + 1, f)
            if wp.static(on[5]):
                if py >= 2:
                    f = hooke(xi, x_in[tid - 2 * nw], rest[5], k_bend)
                    fi += f
                    wp.atomic_sub(force_out, tid - 2 * nw, f)
            if px >= 2:
                force_out[tid - 2] = f_left2
            f_left2 = f_left
            f_left = fi
            x_left2 = x_left
            x_left = xi
            up_left = up
            up = up_right
        if nw >= 2:
            force_out[base + nw - 2] = f_left2
        force_out[base + nw - 1] = f_left

    return spring_forces


@functools.cache
def verlet_update_kernel(dtype, batched: bool, has_pins: bool = True):
    """Kernel of one Verlet step from accumulated spring forces (see :func:`spring_force_kernel`) plus gravity.

    ``batched``: several copies, whose material is looked up per mass (a division a mass, a large share of this
    kernel: docs/benchmarks.md); ``has_pins``: without pins no pin flag is read.
    """
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)

    @wp.kernel(module="unique")
    def verlet_update(
        # Model:
        n: int,
        pinned: wp.array(dtype=wp.int32),
        damping: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        gravity: vec3,
        dt: dtype,
        # State in:
        force: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        copy = int(0)
        if wp.static(batched):
            copy = tid // n
        if is_pinned(pinned, tid - copy * n) != 0:
            x_out[tid] = x_in[tid]
            v_out[tid] = vec3(dtype(0.0))
            return
        m = mass[copy]
        # Sum the small terms first: they are far below the scale of x.
        v_new = (dtype(1.0) - damping[copy]) * v_in[tid] + (gravity * m + force[tid]) * (dt * dt / m)
        x_out[tid] = x_in[tid] + v_new
        v_out[tid] = v_new

    return verlet_update

