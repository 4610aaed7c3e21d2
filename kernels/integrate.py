"""Spring forces, gravity and the CS184 Verlet step: the CPU forward solver's kernels, and what all forms share.

The CPU forward solver evaluates each spring once: ``spring_force_kernel`` adds its Hooke force to both ends with
atomics (on the CPU the threads of a launch run one after the other, so the sums are deterministic there too), then
``verlet_update_kernel`` integrates. CUDA and the differentiable solver gather instead (kernels/grid_step.py): each
mass evaluates the (up to twelve) springs it touches, so every spring is evaluated twice, without atomics. Once per
spring halves the square roots and divisions, which dominate this stage on one CPU core (measured 70 us against
120 us per step at 50 x 50).

The state carries the per-step displacement ``v = x - x_last`` instead of ``x_last``. CS184 writes
``x_new = x + (1 - d) * (x - x_last) + a * dt^2``; in float32 with positions near 1 both the difference
``x - x_last`` and the sum lose the gravity increment ``a * dt^2`` (about 20 ulp of x at 30 substeps, less than one
ulp from about 200). Carrying ``v`` keeps the small terms at their own scale, ``v_new = (1 - d) * v + a * dt^2``,
and ``x`` gets one rounding per step, ``x_new = x + v_new``.
"""


import functools

import warp as wp

from .stencil import DIRECTION_OFFSETS, in_grid, vector_type

from warpcloth.model import BENDING_KS_SCALE


def enabled_directions(structural: bool, shearing: bool, bending: bool) -> tuple[int, ...]:
    kinds = (structural, structural, shearing, shearing, bending, bending)
    return tuple(d for d in range(6) if kinds[d])


KS_SCALES = tuple(float(BENDING_KS_SCALE) if d >= 4 else 1.0 for d in range(6))  # per direction


@functools.cache
def hooke_func(dtype):
    vec3 = vector_type(dtype)

    @wp.func
    def hooke(xi: vec3, xj: vec3, rest: dtype, k: dtype):
        # Force on i from the spring (i, j): k * (|xj - xi| - rest) along the unit vector towards j.
        d = xj - xi
        length = wp.length(d)
        if length > dtype(0.0):
            return d * (k * (length - rest) / length)
        return vec3(dtype(0.0))

    return hooke


@functools.cache
def spring_force_kernel(dtype, structural: bool, shearing: bool, bending: bool):
    """Kernel adding the Hooke force of every enabled spring to both of its ends; one thread per grid row.

    Launched over ``K * nh`` rows (K copies); ``force_out`` must start at zero. Each mass handles the springs it
    anchors, which all point to lower indices (see kernels/stencil.py), so a launch visits every spring once. A
    thread walks its row, which spares the divisions that recover (x, y) from a mass index (CPU forward solver).
    """
    vec3 = vector_type(dtype)
    enabled = enabled_directions(structural, shearing, bending)
    hooke = hooke_func(dtype)

    @wp.kernel(module="unique")
    def spring_forces(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array2d(dtype=dtype),
        ks: wp.array(dtype=dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        # Out (accumulated):
        force_out: wp.array(dtype=vec3),
    ):
        row = wp.tid()
        copy = row // nh
        py = row - copy * nh
        k = ks[copy]
        for px in range(nw):
            tid = row * nw + px
            i = tid - copy * nw * nh
            xi = x_in[tid]
            fi = vec3(dtype(0.0))
            for s in range(wp.static(len(enabled))):
                d = wp.static(enabled[s])
                dx = wp.static(DIRECTION_OFFSETS[enabled[s]][0])
                dy = wp.static(DIRECTION_OFFSETS[enabled[s]][1])
                if in_grid(px + dx, py + dy, nw, nh):
                    j = tid + dy * nw + dx
                    f = hooke(xi, x_in[j], rest_length[d, i], k * dtype(wp.static(KS_SCALES[enabled[s]])))
                    fi += f
                    wp.atomic_sub(force_out, j, f)
            wp.atomic_add(force_out, tid, fi)

    return spring_forces


@functools.cache
def verlet_update_kernel(dtype, batched: bool):
    """Kernel of one Verlet step from accumulated spring forces (see :func:`spring_force_kernel`) plus gravity.

    ``batched``: several copies, whose material is looked up per mass (a division a mass, 30% of this kernel).
    """
    vec3 = vector_type(dtype)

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
        if pinned[tid - copy * n] != 0:
            x_out[tid] = x_in[tid]
            v_out[tid] = vec3(dtype(0.0))
            return
        m = mass[copy]
        # Sum the small terms first: they are far below the scale of x.
        v_new = (dtype(1.0) - damping[copy]) * v_in[tid] + (gravity * m + force[tid]) * (dt * dt / m)
        x_out[tid] = x_in[tid] + v_new
        v_out[tid] = v_new

    return verlet_update
