"""Hand-written adjoints of a grid substep, run backward stage by stage (warpcloth/diff/substep_adjoint.py).

A substep maps ``(x0, v0)`` through Verlet to ``(x1, v1)``, through the self-collision pushes and the colliders to
``(x2, v2)`` and through Provot's constraint to ``(x3, v3)``. Given the adjoint of its end state, these kernels give
the adjoint of its start and add the material's derivatives, in the reverse order of the stages:

1. :func:`provot_adjoint_kernel`: at each mass, the sums S of its corrections and W of their weights at x2 (kept
   by the CPU's forward pass, else gathered again), then the adjoint of the mean and the sphere's hold; it writes
   the direct part of the adjoint of x2 and, for the springs, ``a = g / max(W, 1)`` and ``b = -(g . S) / W^2`` (g
   the adjoint of the corrected position; b is 0 where W <= 1, whose divisor is 1);
2. :func:`provot_spring_adjoint_kernel`: each spring once, from the mass that anchors it, adds the derivative of
   its two corrections and its weight (kernels/provot.py ``weight_func``, continuous with its slope) to both ends;
3. :func:`push_collide_adjoint_kernel` (with self-collision): at each mass the pushes again (its listed pairs) and
   the colliders' adjoint, which leaves the adjoint of the pushed position and of the mean push;
4. :func:`verlet_mass_adjoint_kernel`: the pushes' adjoint over each mass's pairs (or, without self-collision,
   the colliders' adjoint), then Verlet's at the mass: damping, and the adjoint of the force, kept for
5. :func:`spring_adjoint_kernel`: each spring once, from its anchor, sends the adjoint of its force through the
   spring's Jacobian to both ends and adds its derivative in ks.

On the CPU, whose threads run one after the other in index order, steps 2 and 5 run inside the passes of steps 1
and 4: a mass's springs go to lower indices, whose values are then final (``sequential``, ``springs``).

Against Warp's generated adjoints of the gather kernels this evaluates each spring once instead of twice in every
pass, writes no adjoint for the intermediate arrays a tape keeps (the running adjoint of x and v is updated in
place), and the forward pass keeps only what these kernels read. A spring of Provot's that is not near its limit
(most of them) costs a length test.

Material derivatives go to per-mass float64 accumulators (``grads``, rows :data:`GRAD_ROWS`), each thread adding
to its own entries: no atomics on one address, and a fixed order of sums. The mass per point needs none of its
own: only the springs' force over the mass enters the step (``f dt^2 / m``), so its derivative is
``-ks / m`` times that of ks (:func:`material_gradient_kernel`).

Pinned masses keep their position and a zero displacement in every stage, so the adjoint that reaches them changes
no other mass and no material derivative; it is passed on, but the self-collision's share of it is left out (the
pair lists hold no pairs of a pinned mass, see kernels/diff_self_collision.py). Where a stage switches (a spring
crosses its limit, a mass enters a collider, a pair comes within reach) the adjoint is that of the branch the
forward pass took, as the tape's is.

All kernels run on the CPU and on CUDA (one thread a mass; the springs' and pairs' contributions to other masses
are added with atomics, which on the CPU, whose threads run one after the other, are plain additions).
"""


import functools

import warp as wp

from .collide import colliders_struct, friction_at_func, plane_contact_func
from .diff_self_collision import listed_pushes_func
from .grid_mass import provot_sums_func, vec6
from .integrate import KS_SCALES, rest_lengths_type
from .provot import MAX_STRETCH, RAMP, share_func
from .self_collision import apply_pushes_func
from .stencil import DIRECTION_OFFSETS, in_grid, pinned_func, vector_type

GRAD_KS, GRAD_DAMPING, GRAD_PLANE_FRICTION, GRAD_SPHERE_FRICTION = range(4)
GRAD_ROWS = ("ks", "damping", "plane_friction", "sphere_friction")  # the rows of ``grads``, in order


@wp.func
def grid_coordinates(tid: int, nw: int, n: int):
    """``(copy, i, px, py)`` of thread ``tid``: its copy, its mass's index in the copy and its grid position."""
    copy = tid // n
    i = tid - copy * n
    return copy, i, i % nw, i // nw


@functools.cache
def weight_slope_func(dtype):
    """``slope(length, limit)``: the derivative in ``length`` of kernels/provot.py ``weight_func`` (a smoothstep
    over ``[(1 - RAMP) limit, limit]``), zero outside that interval."""

    @wp.func
    def slope(length: dtype, limit: dtype):
        width = dtype(RAMP) * limit
        t = wp.clamp((length - (dtype(1.0) - dtype(RAMP)) * limit) / width, dtype(0.0), dtype(1.0))
        return dtype(6.0) * t * (dtype(1.0) - t) / width

    return slope


@functools.cache
def friction_derivatives_func(dtype):
    """``derivatives(friction, depth, ramp) -> (F, dF/dfriction, dF/ddepth)`` of kernels/collide.py
    ``friction_at_func``."""
    friction_at = friction_at_func(dtype)

    @wp.func
    def derivatives(friction: dtype, depth: dtype, ramp: dtype):
        if ramp > dtype(0.0):
            t = wp.clamp(depth / ramp, dtype(0.0), dtype(1.0))
            return (friction_at(friction, depth, ramp), t * t * (dtype(3.0) - dtype(2.0) * t),
                    friction * dtype(6.0) * t * (dtype(1.0) - t) / ramp)
        return friction, dtype(1.0), dtype(0.0)

    return derivatives


@functools.cache
def contact_adjoint_func(dtype):
    """``contact_adjoint(target, last, jacobian, depth_gradient, friction, depth, ramp, gx, gv) -> (adj_p, adj_last,
    adj_friction)``: the adjoint of a collider's response ``moved = (target - last) * (1 - F)``, ``x = last + moved``,
    ``v = moved`` (kernels/collide.py), given the adjoints ``gx``, ``gv`` of x and v, for a contact point
    ``target`` whose derivative in the mass's position p is ``jacobian`` (symmetric) and a penetration ``depth``
    whose gradient in p is ``depth_gradient``; F is the friction met at that depth. The response does not depend on
    the displacement that came in."""
    vec3 = vector_type(dtype)
    mat33 = wp.types.matrix((3, 3), dtype)
    derivatives = friction_derivatives_func(dtype)

    @wp.func
    def contact_adjoint(target: vec3, last: vec3, jacobian: mat33, depth_gradient: vec3, friction: dtype,
                        depth: dtype, ramp: dtype, gx: vec3, gv: vec3):
        f, df_dfriction, df_ddepth = derivatives(friction, depth, ramp)
        g = gx + gv
        adj_target = g * (dtype(1.0) - f)
        adj_f = -wp.dot(target - last, g)
        adj_p = jacobian * adj_target + depth_gradient * (adj_f * df_ddepth)
        return adj_p, gx - adj_target, adj_f * df_dfriction

    return contact_adjoint


@functools.cache
def colliders_adjoint_func(dtype, *, plane: bool, sphere: bool):
    """``colliders_adjoint(p, last, copy, colliders, plane_friction, sphere_friction, gx, gv) -> (adj_p, adj_v,
    adj_last, adj_plane_friction, adj_sphere_friction)``: the adjoint of kernels/collide.py ``colliders_func`` (the
    plane, then the sphere) at a free mass that entered it at ``p``, given the adjoints of its outputs."""
    vec3 = vector_type(dtype)
    Colliders = colliders_struct(dtype)
    plane_contact = plane_contact_func(dtype)
    contact_adjoint = contact_adjoint_func(dtype)

    @wp.func
    def colliders_adjoint(p: vec3, last: vec3, copy: int, colliders: Colliders, plane_friction: wp.array(dtype=dtype),
                          sphere_friction: wp.array(dtype=dtype), gx: vec3, gv: vec3):
        adj_last = vec3(dtype(0.0))
        adj_plane = dtype(0.0)
        adj_sphere = dtype(0.0)
        identity = wp.identity(n=3, dtype=dtype)
        after_plane = p
        if wp.static(plane):
            after_plane, _unused = plane_contact(p, vec3(dtype(0.0)), last, colliders.plane_point,
                                                 colliders.plane_normal, colliders.plane_offset,
                                                 plane_friction[copy], colliders.friction_ramp)
        if wp.static(sphere):
            offset = after_plane - colliders.sphere_origin
            dist = wp.length(offset)
            radius = colliders.sphere_radius
            if dist < radius and dist > dtype(0.0):
                u = offset / dist
                jacobian = (identity - wp.outer(u, u)) * (radius / dist)
                gx, adj_last, adj_sphere = contact_adjoint(colliders.sphere_origin + u * radius, last, jacobian, -u,
                                                           sphere_friction[copy], radius - dist,
                                                           colliders.friction_ramp, gx, gv)
                gv = vec3(dtype(0.0))
        if wp.static(plane):
            normal = colliders.plane_normal
            cur = wp.dot(p - colliders.plane_point, normal)
            prev = wp.dot(last - colliders.plane_point, normal)
            if cur != dtype(0.0) and cur * prev <= dtype(0.0):  # plane_contact_func's test
                side = colliders.plane_offset
                if prev < dtype(0.0):
                    side = -side
                sign = dtype(1.0)
                if cur < dtype(0.0):
                    sign = dtype(-1.0)
                adj_p, adj_last_plane, adj_plane = contact_adjoint(p - normal * (cur - side), last,
                                                                   identity - wp.outer(normal, normal),
                                                                   normal * sign, plane_friction[copy], wp.abs(cur),
                                                                   colliders.friction_ramp, gx, gv)
                return adj_p, vec3(dtype(0.0)), adj_last + adj_last_plane, adj_plane, adj_sphere
        return gx, gv, adj_last, adj_plane, adj_sphere

    return colliders_adjoint


@functools.cache
def provot_springs_adjoint_func(dtype, *, has_pins: bool):
    """``springs(tid, i, px, py, nw, nh, rest, pinned, x_in, mean_adj, adj_x_in) -> total``: the springs that mass
    ``tid`` (``i`` in its copy, at (px, py)) anchors, backward (step 2 of the module's list): the derivative of
    their two corrections and their weight, added to the far ends' adjoint (``adj_x_in``) and returned for the
    anchor's."""
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    share_of = share_func(dtype)
    is_pinned = pinned_func(has_pins)
    slope = weight_slope_func(dtype)

    @wp.func
    def springs(tid: int, i: int, px: int, py: int, nw: int, nh: int, rest: wp.array(dtype=rest_lengths_type(dtype)),
                pinned: wp.array(dtype=wp.int32), x_in: wp.array(dtype=vec3), mean_adj: wp.array(dtype=vec4),
                adj_x_in: wp.array(dtype=vec3)):
        xi = x_in[tid]
        lengths = rest[i]
        mine = mean_adj[tid]
        total = vec3(dtype(0.0))
        for d in range(wp.static(len(DIRECTION_OFFSETS))):
            dx = wp.static(DIRECTION_OFFSETS[d][0])
            dy = wp.static(DIRECTION_OFFSETS[d][1])
            if in_grid(px + dx, py + dy, nw, nh):
                o = dy * nw + dx
                e = x_in[tid + o] - xi
                limit = dtype(MAX_STRETCH) * lengths[d]
                # The forward form's first test: a spring it ruled out has no weight and no correction.
                if wp.dot(e, e) > dtype(0.99) * limit * limit:
                    length = wp.length(e)
                    inverse = dtype(1.0) / length
                    theirs = mean_adj[tid + o]
                    q = vec3(dtype(0.0))
                    if length > limit:  # its weight is 1 there, flat: the correction's derivative alone
                        m = (vec3(mine[0], mine[1], mine[2]) * share_of(is_pinned(pinned, i + o))
                             - vec3(theirs[0], theirs[1], theirs[2]) * share_of(is_pinned(pinned, i)))
                        ratio = limit * inverse
                        q = m * (dtype(1.0) - ratio) + e * (ratio * inverse * inverse * wp.dot(e, m))
                    else:  # no correction yet, its weight rising
                        q = e * ((mine[3] + theirs[3]) * slope(length, limit) * inverse)
                    wp.atomic_add(adj_x_in, tid + o, q)
                    total -= q
        return total

    return springs


@functools.cache
def provot_adjoint_kernel(dtype, *, has_pins: bool, sphere: bool, recorded: bool = False, sequential: bool = False):
    """Kernel: Provot's mean and the sphere's hold at each mass, backward (step 1 of the module's list), and the
    loss of the substep's end where ``weight`` is not 0 (``weight * |x - target|^2`` per mass, the loss kernel's
    form, kernels/diff_loss.py).

    ``recorded``: the forward pass kept each mass's sums (``sums``: xyz the summed corrections, w the summed
    weights, as the CPU's kernels/provot.py ``provot_scatter_kernel`` leaves them), which spares gathering them
    again over the mass's twelve springs. ``sequential`` (the CPU, whose threads run one after the other in index
    order): step 2 too, in the same pass. A mass's springs go to lower indices, whose (a, b) are then done, and
    no later mass has added to its adjoint yet, so it writes it whole; without, :func:`provot_spring_adjoint_kernel`
    follows."""
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    provot_sums = provot_sums_func(dtype, uniform_rest=False, has_pins=has_pins)
    is_pinned = pinned_func(has_pins)
    springs = provot_springs_adjoint_func(dtype, has_pins=has_pins)

    @wp.kernel(module="unique", enable_backward=False)
    def provot_adjoint(
        # Model:
        nw: int,
        nh: int,
        rest_length: wp.array2d(dtype=dtype),
        rest_uniform: vec6(dtype),
        rest: wp.array(dtype=rest_lengths_type(dtype)),
        pinned: wp.array(dtype=wp.int32),
        colliders: colliders_struct(dtype),
        # Loss at the substep's end (weight 0: none):
        weight: dtype,
        target: wp.array(dtype=vec3),
        # Record: the stage's input (and its sums, where recorded) and the substep's end.
        x_in: wp.array(dtype=vec3),
        sums: wp.array(dtype=vec4),
        x_end: wp.array(dtype=vec3),
        # Adjoint of the substep's end:
        adj_x: wp.array(dtype=vec3),
        adj_v: wp.array(dtype=vec3),
        # Out: the adjoint of x_in (without ``sequential``, its direct part), and (a, b) per mass for the springs.
        adj_x_in: wp.array(dtype=vec3),
        mean_adj: wp.array(dtype=vec4),
    ):
        tid = wp.tid()
        _copy, i, px, py = grid_coordinates(tid, nw, nw * nh)
        gx = adj_x[tid]
        if weight != dtype(0.0):
            gx += (x_end[tid] - target[i]) * (dtype(2.0) * weight)
        direct = gx
        mine = vec4(dtype(0.0))
        if is_pinned(pinned, i) == 0:
            gv = adj_v[tid]
            xi = x_in[tid]
            total = vec3(dtype(0.0))
            weights = dtype(0.0)
            if wp.static(recorded):
                kept = sums[tid]
                total = vec3(kept[0], kept[1], kept[2])
                weights = kept[3]
            else:
                total, weights = provot_sums(x_in, tid, xi, px, py, nw, nh, i, rest_length, rest_uniform, pinned)
            divisor = wp.max(weights, dtype(1.0))
            g = gx + gv  # the corrected position is both x and, less x_in, the change of v
            if wp.static(sphere):
                offset = xi + total / divisor - colliders.sphere_origin
                dist = wp.length(offset)
                if dist < colliders.sphere_radius and dist > dtype(0.0):
                    u = offset / dist
                    g = (g - u * wp.dot(u, g)) * (colliders.sphere_radius / dist)
            b = dtype(0.0)
            if weights > dtype(1.0):
                b = -wp.dot(total, g) / (divisor * divisor)
            a = g / divisor
            direct = g - gv
            mine = vec4(a[0], a[1], a[2], b)
        mean_adj[tid] = mine
        if wp.static(sequential):
            direct += springs(tid, i, px, py, nw, nh, rest, pinned, x_in, mean_adj, adj_x_in)
        adj_x_in[tid] = direct

    return provot_adjoint


@functools.cache
def provot_spring_adjoint_kernel(dtype, *, has_pins: bool):
    """Kernel: each spring's corrections and weight backward, from the mass that anchors it (step 2), added to the
    adjoint of both ends' positions."""
    vec3 = vector_type(dtype)
    vec4 = wp.types.vector(4, dtype)
    springs = provot_springs_adjoint_func(dtype, has_pins=has_pins)

    @wp.kernel(module="unique", enable_backward=False)
    def provot_spring_adjoint(
        # Model:
        nw: int,
        nh: int,
        rest: wp.array(dtype=rest_lengths_type(dtype)),
        pinned: wp.array(dtype=wp.int32),
        # Record: the stage's input.
        x_in: wp.array(dtype=vec3),
        # (a, b) per mass (provot_adjoint_kernel):
        mean_adj: wp.array(dtype=vec4),
        # Out (added to):
        adj_x_in: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        _copy, i, px, py = grid_coordinates(tid, nw, nw * nh)
        wp.atomic_add(adj_x_in, tid, springs(tid, i, px, py, nw, nh, rest, pinned, x_in, mean_adj, adj_x_in))

    return provot_spring_adjoint


@functools.cache
def push_collide_adjoint_kernel(dtype, *, plane: bool, sphere: bool, has_pins: bool):
    """Kernel: the colliders backward at each mass, after its pushes again from its listed pairs (step 3). Writes
    the adjoint of the pushed position (``adj_x_in``), of the start position the colliders read (``adj_x_last``,
    which it initialises), the mean push's ``(adj_x + adj_v) / count / substeps`` (``push_adj``), and replaces
    ``adj_v`` (of the stage's output) by that of its input."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    listed_pushes = listed_pushes_func(dtype)
    apply_pushes = apply_pushes_func(dtype)
    colliders_adjoint = colliders_adjoint_func(dtype, plane=plane, sphere=sphere)

    @wp.kernel(module="unique", enable_backward=False)
    def push_collide_adjoint(
        # Model:
        n: int,
        pinned: wp.array(dtype=wp.int32),
        colliders: colliders_struct(dtype),
        plane_friction: wp.array(dtype=dtype),
        sphere_friction: wp.array(dtype=dtype),
        thickness: dtype,
        inv_substeps: dtype,
        # Record: the stage's pairs and input, the substep's start positions.
        pairs: wp.array2d(dtype=wp.int32),
        found: wp.array(dtype=wp.int32),
        x_last: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        # Adjoint of the stage's output:
        adj_x_out: wp.array(dtype=vec3),
        adj_v: wp.array(dtype=vec3),  # replaced by that of the stage's input
        # Out:
        adj_x_in: wp.array(dtype=vec3),
        push_adj: wp.array(dtype=vec3),
        adj_x_last: wp.array(dtype=vec3),
        grads: wp.array2d(dtype=wp.float64),  # added to
    ):
        tid = wp.tid()
        copy = tid // n
        gx = adj_x_out[tid]
        if is_pinned(pinned, tid - copy * n) != 0:
            adj_x_in[tid] = gx
            push_adj[tid] = vec3(dtype(0.0))
            adj_x_last[tid] = vec3(dtype(0.0))
            return
        p = x_in[tid]
        total, count = listed_pushes(pairs, found, tid, p, x_in, dtype(2.0) * thickness)
        pushed, _unused = apply_pushes(p, vec3(dtype(0.0)), total, count, inv_substeps)
        gx, gv, adj_last, adj_plane, adj_sphere = colliders_adjoint(pushed, x_last[tid], copy, colliders,
                                                                    plane_friction, sphere_friction, gx, adj_v[tid])
        a = vec3(dtype(0.0))
        if count > 0:
            a = (gx + gv) * (inv_substeps / dtype(count))
        adj_x_in[tid] = gx
        adj_v[tid] = gv
        push_adj[tid] = a
        adj_x_last[tid] = adj_last
        if wp.static(plane):
            grads[GRAD_PLANE_FRICTION, tid] += wp.float64(adj_plane)
        if wp.static(sphere):
            grads[GRAD_SPHERE_FRICTION, tid] += wp.float64(adj_sphere)

    return push_collide_adjoint


@functools.cache
def springs_adjoint_func(dtype, directions: tuple[int, ...]):
    """``springs(tid, i, px, py, nw, nh, rest, k_force, x_in, displacement_adj, adj_x) -> (total, dk)``: the
    enabled springs that mass ``tid`` anchors, backward (step 5): the adjoint of the forces on their ends
    (``displacement_adj * dt^2 / mass``; ``k_force`` is ks times that factor) through each spring's Jacobian, added
    to the far ends' adjoint (``adj_x``) and returned for the anchor's, with the springs' derivative in ks over
    the factor."""
    vec3 = vector_type(dtype)

    @wp.func
    def springs(tid: int, i: int, px: int, py: int, nw: int, nh: int, rest: wp.array(dtype=rest_lengths_type(dtype)),
                k_force: dtype, x_in: wp.array(dtype=vec3), displacement_adj: wp.array(dtype=vec3),
                adj_x: wp.array(dtype=vec3)):
        xi = x_in[tid]
        lengths = rest[i]
        mine = displacement_adj[tid]
        total = vec3(dtype(0.0))
        dk = dtype(0.0)
        for s in range(wp.static(len(directions))):
            d = wp.static(directions[s])
            dx = wp.static(DIRECTION_OFFSETS[directions[s]][0])
            dy = wp.static(DIRECTION_OFFSETS[directions[s]][1])
            scale = dtype(wp.static(KS_SCALES[directions[s]]))
            if in_grid(px + dx, py + dy, nw, nh):
                o = dy * nw + dx
                e = x_in[tid + o] - xi
                length_sq = wp.dot(e, e)
                if length_sq > dtype(0.0):  # hooke_func's coincident ends have no force
                    # a: the adjoint of the force on i less that on j, over dt^2 / mass. The force is
                    # k (1 - r / |e|) e; its Jacobian k ((1 - r / |e|) I + r e e^T / |e|^3), one reciprocal root.
                    a = mine - displacement_adj[tid + o]
                    inverse = dtype(1.0) / wp.sqrt(length_sq)
                    ratio = lengths[d] * inverse
                    stretch = dtype(1.0) - ratio
                    ea = wp.dot(e, a)
                    q = (a * stretch + e * (ratio * inverse * inverse * ea)) * (k_force * scale)
                    wp.atomic_add(adj_x, tid + o, q)
                    total -= q
                    dk += scale * stretch * ea
        return total, dk

    return springs


@functools.cache
def verlet_mass_adjoint_kernel(dtype, *, self_collision: bool, plane: bool, sphere: bool, has_pins: bool,
                               springs: tuple[int, ...] | None = None):
    """Kernel: at each mass, the pushes of its pairs backward (with ``self_collision``; else the colliders, which
    then come right after Verlet), then Verlet's step at the mass (step 4): the adjoint of x and v at the
    substep's start, less the springs' share, and the adjoint of the mass's displacement, kept for the springs.

    With ``self_collision``, ``adj_x`` holds the colliders' share of the start positions
    (:func:`push_collide_adjoint_kernel`), added to; without, it is replaced. ``springs`` (the enabled directions,
    on the CPU whose threads run one after the other in index order): step 5 too, in the same pass, as
    :func:`provot_adjoint_kernel`'s ``sequential``; without, :func:`spring_adjoint_kernel` follows."""
    vec3 = vector_type(dtype)
    is_pinned = pinned_func(has_pins)
    colliders_adjoint = colliders_adjoint_func(dtype, plane=plane, sphere=sphere)
    spring_terms = springs_adjoint_func(dtype, springs or ())

    @wp.kernel(module="unique", enable_backward=False)
    def verlet_mass_adjoint(
        # Model:
        nw: int,
        nh: int,
        rest: wp.array(dtype=rest_lengths_type(dtype)),
        pinned: wp.array(dtype=wp.int32),
        dt: dtype,
        colliders: colliders_struct(dtype),
        thickness: dtype,
        # Material, per copy:
        ks: wp.array(dtype=dtype),
        damping: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        plane_friction: wp.array(dtype=dtype),
        sphere_friction: wp.array(dtype=dtype),
        # Record: the pairs, the substep's start and Verlet's output.
        pairs: wp.array2d(dtype=wp.int32),
        found: wp.array(dtype=wp.int32),
        x_last: wp.array(dtype=vec3),
        v_last: wp.array(dtype=vec3),
        x_in: wp.array(dtype=vec3),
        # Adjoints of the next stage: of its input position (with self-collision its direct part) and mean push.
        adj_x_next: wp.array(dtype=vec3),
        push_adj: wp.array(dtype=vec3),
        # In and out: the adjoint of the start positions (see above) and of v (Verlet's output in, start out).
        adj_x: wp.array(dtype=vec3),
        adj_v: wp.array(dtype=vec3),
        # Out:
        displacement_adj: wp.array(dtype=vec3),
        grads: wp.array2d(dtype=wp.float64),  # added to
    ):
        tid = wp.tid()
        copy, i, px, py = grid_coordinates(tid, nw, nw * nh)
        free = is_pinned(pinned, i) == 0
        x_adj = adj_x_next[tid]
        v_adj = adj_v[tid]
        start = vec3(dtype(0.0))
        if wp.static(self_collision):
            start = adj_x[tid]
            if free:
                p = x_in[tid]
                a = push_adj[tid]
                reach = dtype(2.0) * thickness
                for k in range(wp.min(found[tid], pairs.shape[1])):
                    j = pairs[tid, k]
                    offset = p - x_in[j]
                    dist = wp.length(offset)
                    if dist < reach and dist > dtype(0.0):  # add_push's test
                        u = offset / dist
                        ratio = reach / dist
                        m = a - push_adj[j]
                        x_adj += m * (ratio - dtype(1.0)) - u * (ratio * wp.dot(u, m))
        elif wp.static(plane or sphere) and free:
            x_adj, v_adj, start, adj_plane, adj_sphere = colliders_adjoint(x_in[tid], x_last[tid], copy, colliders,
                                                                           plane_friction, sphere_friction, x_adj,
                                                                           v_adj)
            if wp.static(plane):
                grads[GRAD_PLANE_FRICTION, tid] += wp.float64(adj_plane)
            if wp.static(sphere):
                grads[GRAD_SPHERE_FRICTION, tid] += wp.float64(adj_sphere)
        u = vec3(dtype(0.0))  # a pinned mass keeps x and a zero v
        if free:
            u = v_adj + x_adj  # Verlet's v, which x = x_last + v also carries
            grads[GRAD_DAMPING, tid] += -wp.float64(wp.dot(u, v_last[tid]))
        adj_v[tid] = u * (dtype(1.0) - damping[copy])
        displacement_adj[tid] = u
        total = start + x_adj
        if wp.static(springs is not None):
            to_force = dt * dt / mass[copy]
            own, dk = spring_terms(tid, i, px, py, nw, nh, rest, ks[copy] * to_force, x_last, displacement_adj,
                                   adj_x)
            total += own
            grads[GRAD_KS, tid] += wp.float64(dk * to_force)
        adj_x[tid] = total

    return verlet_mass_adjoint


@functools.cache
def spring_adjoint_kernel(dtype, directions: tuple[int, ...]):
    """Kernel: each enabled spring's force backward, from the mass that anchors it (step 5): the adjoint of the
    forces on its ends (``displacement_adj * dt^2 / mass``) through the spring's Jacobian to both ends' positions,
    and its derivative in ks."""
    vec3 = vector_type(dtype)
    springs = springs_adjoint_func(dtype, directions)

    @wp.kernel(module="unique", enable_backward=False)
    def spring_adjoint(
        # Model:
        nw: int,
        nh: int,
        rest: wp.array(dtype=rest_lengths_type(dtype)),
        dt: dtype,
        # Material, per copy:
        ks: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        # Record: the substep's start positions.
        x_in: wp.array(dtype=vec3),
        displacement_adj: wp.array(dtype=vec3),
        # Out (added to):
        adj_x: wp.array(dtype=vec3),
        grads: wp.array2d(dtype=wp.float64),
    ):
        tid = wp.tid()
        copy, i, px, py = grid_coordinates(tid, nw, nw * nh)
        to_force = dt * dt / mass[copy]
        total, dk = springs(tid, i, px, py, nw, nh, rest, ks[copy] * to_force, x_in, displacement_adj, adj_x)
        wp.atomic_add(adj_x, tid, total)
        grads[GRAD_KS, tid] += wp.float64(dk * to_force)

    return spring_adjoint


@functools.cache
def material_partials_kernel():
    """Kernel: the first of two passes of :func:`material_gradient_kernel`'s sums on CUDA, where one thread a copy
    summing a large cloth's masses would take longer than the substeps' adjoint: thread ``c`` of a copy's ``chunks``
    sums the masses ``c, c + chunks, ...`` of ``grads`` (neighbouring threads read neighbouring entries) into column
    ``copy * chunks + c`` of ``partials``, which the gradient kernel then sums as it sums masses. A fixed order, as
    there."""

    @wp.kernel(module="unique", enable_backward=False)
    def material_partials(n: int, chunks: int, grads: wp.array2d(dtype=wp.float64),
                          partials: wp.array2d(dtype=wp.float64)):
        t = wp.tid()
        copy = t // chunks
        sums = wp.vector(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
        for tid in range(copy * n + t - copy * chunks, (copy + 1) * n, chunks):
            for row in range(4):
                sums[row] += grads[row, tid]
        for row in range(4):
            partials[row, t] = sums[row]

    return material_partials


@functools.cache
def material_gradient_kernel(dtype):
    """Kernel: one thread a copy sums its masses' accumulated derivatives (``grads``) into the material's gradient
    arrays, the mass's from that of ks (see the module's docstring)."""

    @wp.kernel(module="unique", enable_backward=False)
    def material_gradient(
        # Model:
        n: int,
        grads: wp.array2d(dtype=wp.float64),
        # Material, per copy:
        ks: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        # Out:
        ks_grad: wp.array(dtype=dtype),
        damping_grad: wp.array(dtype=dtype),
        mass_grad: wp.array(dtype=dtype),
        plane_friction_grad: wp.array(dtype=dtype),
        sphere_friction_grad: wp.array(dtype=dtype),
    ):
        copy = wp.tid()
        sums = wp.vector(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
        for tid in range(copy * n, (copy + 1) * n):
            for row in range(4):
                sums[row] += grads[row, tid]
        ks_grad[copy] = dtype(sums[GRAD_KS])
        damping_grad[copy] = dtype(sums[GRAD_DAMPING])
        mass_grad[copy] = dtype(-sums[GRAD_KS] * wp.float64(ks[copy]) / wp.float64(mass[copy]))
        plane_friction_grad[copy] = dtype(sums[GRAD_PLANE_FRICTION])
        sphere_friction_grad[copy] = dtype(sums[GRAD_SPHERE_FRICTION])

    return material_gradient
