"""The gather kernels of a mesh cloth: a step in two passes over the vertices, each reading its incident springs.

A mesh has no stencil, so each vertex finds its springs in a per-vertex adjacency: vertex ``i``'s spring ``s``
(``0 <= s < count``) is entry ``first + s * stride`` of ``offset`` (the spring's other end, ``i + offset``, a
vertex of the same copy) and ``rest`` (its rest length), with ``first = slice_start[i // stride] + i % stride``:
CSR where the stride is 1, and where it is the width of a CUDA warp, the springs of a warp's vertices interleaved
so that its threads read consecutive entries (:class:`MeshLayout`). A vertex's ``counts`` word packs how many of
its springs pull with ``ks`` (the first ones), where those that pull with ``BENDING_KS_SCALE * ks`` end, and how
many there are: the rest are of a kind the scene disables, which only Provot constrains (CS184 constrains every
spring). The spring forces read the pulling ones, Provot all of them; neither reads a spring kind. The passes are
bound by the bytes they move, so the adjacency is kept small: the counts in one word, the other ends as 16-bit
offsets where the mesh's vertex order allows (``short_offsets``).

The passes are the grid's (kernels/grid_step.py), with the same arithmetic per spring: ``mesh_verlet_kernel``
(gravity, springs, Verlet with damping and, where no self-collision comes between, the plane and the sphere), then
``mesh_provot_kernel`` (every free vertex moved by the mean of its springs' corrections, then held out of the
sphere). Each spring is evaluated twice, once from each end, and every vertex writes only itself: no atomics, the
sums in a fixed order, the same on every device. A spring's force and correction are the grid's functions
(kernels/integrate.py ``hooke_func``, kernels/grid_mass.py ``spring_correction_func``), so they agree with the
grid's bit for bit; only the order in which a vertex sums them differs from the grid's, so a grid stepped as a mesh
follows the grid to rounding.

Masses are per vertex: ``mass[copy] * mass_weight[i]``, the copy's mean vertex mass times the vertex's share of it
(1 everywhere for a uniform mesh, which then reads no weights: ``uniform_mass``). Written for batches as the grid's
kernels are: thread ``tid`` is vertex ``tid % n`` of copy ``tid // n``. The CPU's forward passes are
kernels/mesh_springs.py's, which visit each spring once.

Two loop forms: forward kernels walk each vertex's springs in a loop of run-time length, reading the arrays
through their pointers (kernels/grid_mass.py ``position_func``); the differentiable solver's kernels (``unroll``:
the most springs a vertex has) unroll a loop of that static length with a test per spring, because Warp's adjoint
of a dynamic loop does not replay sums carried from one iteration to the next, and read through Warp's indexing,
which has an adjoint.
"""


import functools
from dataclasses import dataclass

import warp as wp

from .collide import colliders_func, colliders_struct, sphere_hold_func
from .grid_mass import position_func, spring_correction_func, state_access_funcs
from .integrate import hooke_func
from .provot import MAX_STRETCH
from .stencil import BENDING_KS_SCALE, pinned_func, vector_type

# Forward kernels declare the variables their loops change as int(0), for Warp.
# ruff: noqa: UP018, RUF046

COUNT_BITS = 10  # each of a vertex's three counts in its packed ``counts`` word: at most 1023 springs a vertex
# A spring no longer than this fraction of its Provot limit fails Provot's first test (kernels/grid_mass.py
# ``spring_correction_func``: longer than sqrt(0.99) = 0.995 of the limit) with a margin far above float32 rounding.
PROVOT_ROOM = 0.98
SHORT_OFFSET = 2**15  # 16-bit offsets hold other ends less than this many vertices away


@dataclass(frozen=True)
class MeshLayout:
    """How the adjacency lies in memory and how a kernel walks it.

    Attributes:
        stride: entries between a vertex's consecutive springs: 1 for CSR (each vertex's springs together), or the
            width of a slice of vertices whose springs are interleaved (spring s of the slice's vertex l at
            ``slice start + s * stride + l``), so that the threads of a CUDA warp read consecutive entries.
        unroll: loops of this static length, each spring behind a test (0: a loop of run-time length); the
            differentiable kernels need it (see the module's docstring).
        differentiable: the kernels the tape differentiates (an adjoint, Warp's indexing), else forward ones.
        fast_math: compile with CUDA's approximate float32 square roots and divisions and take the
            reciprocal-root spring force (kernels/integrate.py ``hooke_func``), as the grid's forward CUDA passes do
            (``SolverOptions.fast_math``); float64 and the CPU are never affected.
        short_offsets: the other ends as int16 offsets (every spring joins vertices less than ``SHORT_OFFSET``
            apart in the mesh's order), else int32.
        rest_shape: the kernels' ``rest`` is the rest shape's positions (one vec3 a vertex), from which each
            spring's rest length is measured, instead of one length an entry. The passes are bound by the bytes
            they read, and a vertex's rest position is read once where its springs' lengths were read one each
            (the far ends' come from the cache, as their positions do). Measured in float32 from the float32
            positions, a spring's rest length is exactly its length in the rest shape, as the solver measures it;
            CUDA's float32 forward passes take it (warpcloth/mesh_passes.py).
        provot_bound: the fused step's kernels skip Provot where it provably moves nothing (see
            :func:`mesh_verlet_kernel`): the Verlet pass leaves each vertex's ``headroom`` and displacement, and the
            Provot pass reads a vertex's springs only where its headroom is below the largest displacement.
    """

    stride: int = 1
    unroll: int = 0
    differentiable: bool = False
    fast_math: bool = False
    short_offsets: bool = False
    rest_shape: bool = False
    provot_bound: bool = False

    @property
    def offset_type(self):
        return wp.int16 if self.short_offsets else wp.int32

    def module_options(self) -> dict:
        options = {"enable_backward": self.differentiable, "fast_math": self.fast_math}
        if self.unroll:
            options["max_unroll"] = max(16, self.unroll)
        return options


CPU_LAYOUT = MeshLayout()


@functools.cache
def model_reads(dtype, offset_type, *, direct: bool):
    """``(index, offset, scalar)``: ``a[i]`` of an int32, an ``offset_type`` (as an int) and a ``dtype`` array,
    through the array's pointer where ``direct`` (forward kernels), else through Warp's indexing."""

    @wp.func_native("return a.data[i];")
    def index_direct(a: wp.array(dtype=wp.int32), i: int) -> int: ...

    @wp.func_native("return a.data[i];")  # widened to int by C++
    def offset_direct(a: wp.array(dtype=offset_type), i: int) -> int: ...

    @wp.func_native("return a.data[i];")
    def scalar_direct(a: wp.array(dtype=dtype), i: int) -> dtype: ...

    @wp.func
    def index(a: wp.array(dtype=wp.int32), i: int):
        return a[i]

    @wp.func
    def offset(a: wp.array(dtype=offset_type), i: int):
        return int(a[i])

    @wp.func
    def scalar(a: wp.array(dtype=dtype), i: int):
        return a[i]

    if direct:
        return index_direct, offset_direct, scalar_direct
    return index, offset, scalar


@functools.cache
def rest_length_funcs(dtype, layout: MeshLayout):
    """``(rest_type, own, length)``: the element type of the kernels' ``rest`` array, ``own(rest, i)`` (vertex i's
    rest position, or nothing, read once) and ``length(rest, own, i, d, e)``: the rest length of entry ``e``, whose
    other end is vertex ``i + d`` (:attr:`MeshLayout.rest_shape`)."""
    vec3 = vector_type(dtype)
    position = position_func(dtype, direct=not layout.differentiable)
    _, _, scalar = model_reads(dtype, layout.offset_type, direct=not layout.differentiable)
    if layout.rest_shape:

        @wp.func
        def own_shape(rest: wp.array(dtype=vec3), i: int):
            return position(rest, i)

        @wp.func
        def length_in_shape(rest: wp.array(dtype=vec3), own: vec3, i: int, d: int, e: int):
            return wp.length(position(rest, i + d) - own)

        return vec3, own_shape, length_in_shape

    @wp.func
    def own_entry(rest: wp.array(dtype=dtype), i: int):
        return vec3(dtype(0.0))

    @wp.func
    def length_of_entry(rest: wp.array(dtype=dtype), own: vec3, i: int, d: int, e: int):
        return scalar(rest, e)

    return dtype, own_entry, length_of_entry


@functools.cache
def spring_entry_func(dtype, layout: MeshLayout):
    """``entry(xs, c, i, offset, rest, own, e) -> (d, xj, length)``: adjacency entry ``e`` of vertex i of its copy, at
    ``c`` in ``xs``: the other end's offset ``d`` (vertex ``i + d``), its position and the spring's rest length
    (``rest`` and ``own`` as :func:`rest_length_funcs` reads them). Every pass reads its springs through it."""
    vec3 = vector_type(dtype)
    position = position_func(dtype, direct=not layout.differentiable)
    _, offset_of, _ = model_reads(dtype, layout.offset_type, direct=not layout.differentiable)
    rest_type, _, rest_length = rest_length_funcs(dtype, layout)
    offsets = layout.offset_type

    @wp.func
    def entry(xs: wp.array(dtype=vec3), c: int, i: int, offset: wp.array(dtype=offsets),
              rest: wp.array(dtype=rest_type), own: vec3, e: int):
        d = offset_of(offset, e)
        return d, position(xs, c + d), rest_length(rest, own, i, d, e)

    return entry


@functools.cache
def springs_of_func(layout: MeshLayout):
    """``springs_of(slice_start, counts, i) -> (first, pulling, bending, total)``: where vertex i's springs begin,
    how many of them pull with ks, where the bending ones end, and how many there are."""
    index, _, _ = model_reads(wp.float32, layout.offset_type, direct=not layout.differentiable)
    stride = layout.stride
    mask = (1 << COUNT_BITS) - 1

    @wp.func
    def springs_of(slice_start: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32), i: int):
        if wp.static(stride > 1):  # unsigned: a division by a power of two is a shift
            first = index(slice_start, int(wp.uint32(i) // wp.uint32(wp.static(stride)))) + int(
                wp.uint32(i) % wp.uint32(wp.static(stride)))
        else:
            first = index(slice_start, i)
        c = index(counts, i)
        return (first, c & wp.static(mask), (c >> wp.static(COUNT_BITS)) & wp.static(mask),
                c >> wp.static(2 * COUNT_BITS))

    return springs_of


@functools.cache
def vertex_of_thread_func(batched: bool):
    """``vertex_of(tid, n) -> (copy, i)``: thread ``tid``'s copy and vertex; one copy needs no division."""

    @wp.func
    def vertex_of(tid: int, n: int):
        if wp.static(batched):
            copy = tid // n
            return copy, tid - copy * n
        return 0, tid

    return vertex_of


@functools.cache
def spring_forces_func(dtype, layout: MeshLayout):
    """``forces(f, xi, xs, c, i, offset, rest, first, pulling, end, k, k_bending) -> f``: ``f`` plus the Hooke
    forces on vertex i of its copy, at ``c`` in ``xs`` (position ``xi``), of its springs ``0 <= s < end`` (entry
    ``first + s * stride``; stiffness ``k`` below ``pulling``, ``k_bending`` from there), the other ends at
    ``c + offset[e]``; ``rest`` as :func:`rest_length_funcs` reads it."""
    vec3 = vector_type(dtype)
    hooke = hooke_func(dtype, reciprocal_root=layout.fast_math and dtype == wp.float32)
    entry = spring_entry_func(dtype, layout)
    rest_type, own_rest, _ = rest_length_funcs(dtype, layout)
    stride, unroll, offsets = layout.stride, layout.unroll, layout.offset_type

    @wp.func
    def spring_force(xi: vec3, xs: wp.array(dtype=vec3), c: int, i: int, offset: wp.array(dtype=offsets),
                     rest: wp.array(dtype=rest_type), own: vec3, e: int, k: dtype):
        _d, xj, length = entry(xs, c, i, offset, rest, own, e)
        return hooke(xi, xj, length, k)

    @wp.func
    def forces_loop(f: vec3, xi: vec3, xs: wp.array(dtype=vec3), c: int, i: int, offset: wp.array(dtype=offsets),
                    rest: wp.array(dtype=rest_type), first: int, pulling: int, end: int, k: dtype,
                    k_bending: dtype):
        own = own_rest(rest, i)
        s = int(0)
        while s < end:
            f += spring_force(xi, xs, c, i, offset, rest, own, first + s * wp.static(stride),
                              wp.where(s < pulling, k, k_bending))
            s += 1
        return f

    @wp.func
    def forces_unrolled(f: vec3, xi: vec3, xs: wp.array(dtype=vec3), c: int, i: int,
                        offset: wp.array(dtype=offsets), rest: wp.array(dtype=rest_type), first: int, pulling: int,
                        end: int, k: dtype, k_bending: dtype):
        own = own_rest(rest, i)
        for s in range(wp.static(unroll)):
            if s < end:
                f += spring_force(xi, xs, c, i, offset, rest, own, first + s * wp.static(stride),
                                  wp.where(s < pulling, k, k_bending))
        return f

    return forces_unrolled if unroll else forces_loop


@functools.cache
def spring_forces_room_func(dtype, layout: MeshLayout):
    """``forces_room(f, xi, xs, c, i, offset, rest, first, pulling, bending, end) -> (f, room)``: as
    :func:`spring_forces_func` over the springs below ``bending`` (with ``k`` and ``k_bending``), and the least
    room any of the vertex's springs ``0 <= s < end`` has left before it could reach Provot's first test: ``PROVOT_ROOM``
    of its limit less its length (the springs from ``bending`` on pull with no force: Provot alone sees them)."""
    vec3 = vector_type(dtype)
    hooke = hooke_func(dtype, reciprocal_root=layout.fast_math and dtype == wp.float32)
    entry = spring_entry_func(dtype, layout)
    rest_type, own_rest, _ = rest_length_funcs(dtype, layout)
    stride, offsets = layout.stride, layout.offset_type

    @wp.func
    def forces_room(f: vec3, xi: vec3, xs: wp.array(dtype=vec3), c: int, i: int, offset: wp.array(dtype=offsets),
                    rest: wp.array(dtype=rest_type), first: int, pulling: int, bending: int, end: int, k: dtype,
                    k_bending: dtype):
        own = own_rest(rest, i)
        room = dtype(3.0e38)
        s = int(0)
        while s < end:
            _d, xj, length = entry(xs, c, i, offset, rest, own, first + s * wp.static(stride))
            if s < bending:
                f += hooke(xi, xj, length, wp.where(s < pulling, k, k_bending))
            room = wp.min(room, dtype(wp.static(PROVOT_ROOM * MAX_STRETCH)) * length - wp.length(xj - xi))
            s += 1
        return f, room

    return forces_room


@functools.cache
def provot_mean_func(dtype, layout: MeshLayout, *, has_pins: bool):
    """``provot_mean(xs, c, i, xi, offset, rest, pinned, first, end) -> delta``: the mean correction of the
    over-stretched springs ``0 <= s < end`` (entries as for :func:`spring_forces_func`) of the free vertex i of its
    copy, at ``c`` in ``xs`` (position ``xi``), zero if none; each spring's correction the grid's
    (kernels/grid_mass.py ``spring_correction_func``), their mean taken as the grid takes it."""
    vec3 = vector_type(dtype)
    correction = spring_correction_func(dtype, has_pins=has_pins)
    entry = spring_entry_func(dtype, layout)
    rest_type, own_rest, _ = rest_length_funcs(dtype, layout)
    stride, unroll, offsets = layout.stride, layout.unroll, layout.offset_type

    @wp.func
    def spring_correction(xs: wp.array(dtype=vec3), c: int, i: int, xi: vec3, offset: wp.array(dtype=offsets),
                          rest: wp.array(dtype=rest_type), own: vec3, pinned: wp.array(dtype=wp.int32), e: int):
        d, xj, length = entry(xs, c, i, offset, rest, own, e)
        return correction(xj - xi, dtype(MAX_STRETCH) * length, pinned, i + d)

    @wp.func
    def provot_loop(xs: wp.array(dtype=vec3), c: int, i: int, xi: vec3, offset: wp.array(dtype=offsets),
                    rest: wp.array(dtype=rest_type), pinned: wp.array(dtype=wp.int32), first: int, end: int):
        own = own_rest(rest, i)
        total = vec3(dtype(0.0))
        weights = dtype(0.0)
        s = int(0)
        while s < end:
            delta, w = spring_correction(xs, c, i, xi, offset, rest, own, pinned, first + s * wp.static(stride))
            total += delta
            weights += dtype(w)
            s += 1
        # The divisor of kernels/grid_mass.py's mean: the corrections' summed weights, at least 1 (zero stays zero).
        return total / wp.max(weights, dtype(1.0))

    @wp.func
    def provot_unrolled(xs: wp.array(dtype=vec3), c: int, i: int, xi: vec3, offset: wp.array(dtype=offsets),
                        rest: wp.array(dtype=rest_type), pinned: wp.array(dtype=wp.int32), first: int, end: int):
        own = own_rest(rest, i)
        total = vec3(dtype(0.0))
        weights = dtype(0.0)
        for s in range(wp.static(unroll)):
            if s < end:
                delta, w = spring_correction(xs, c, i, xi, offset, rest, own, pinned,
                                             first + s * wp.static(stride))
                total += delta
                weights += dtype(w)
        return total / wp.max(weights, dtype(1.0))

    return provot_unrolled if unroll else provot_loop


@functools.cache
def provot_write_func(dtype, *, direct: bool, v_in_place: bool):
    """``moved(x_out, v_in, v_out, c, x, delta)``: a vertex at ``c`` (position ``x``) moved by Provot's ``delta``,
    which its displacement gains too; with ``v_in_place`` (``v_out`` the array ``v_in``) v written only where the
    vertex moved (see :func:`mesh_provot_kernel`)."""
    vec3 = vector_type(dtype)
    read, write = state_access_funcs(dtype, direct=direct)

    @wp.func
    def moved(x_out: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3), c: int, x: vec3,
              delta: vec3):
        write(x_out, c, x + delta)
        if wp.static(v_in_place):
            if delta[0] != dtype(0.0) or delta[1] != dtype(0.0) or delta[2] != dtype(0.0):
                write(v_out, c, read(v_out, c) + delta)
        else:
            write(v_out, c, read(v_in, c) + delta)

    return moved


@functools.cache
def integrate_func(dtype, *, plane: bool, sphere: bool):
    """``integrate(x, vi, f, m, keep, dt, copy, colliders, plane_friction, sphere_friction) -> (x, v)``: a free
    vertex's Verlet step from its force ``f`` (``keep``: 1 - damping), then the plane and the sphere where set."""
    vec3 = vector_type(dtype)
    resolve_colliders = colliders_func(dtype, plane=plane, sphere=sphere)

    @wp.func
    def integrate(x: vec3, vi: vec3, f: vec3, m: dtype, keep: dtype, dt: dtype, copy: int,
                  colliders: colliders_struct(dtype), plane_friction: wp.array(dtype=dtype),
                  sphere_friction: wp.array(dtype=dtype)):
        # Sum the small terms first: they are far below the scale of x (kernels/integrate.py).
        v = keep * vi + f * (dt * dt / m)
        x_new = x + v
        if wp.static(plane or sphere):
            return resolve_colliders(x_new, v, x, copy, colliders, plane_friction, sphere_friction)
        return x_new, v

    return integrate


@functools.cache
def mesh_verlet_kernel(dtype, *, has_pins: bool, uniform_mass: bool, plane: bool, sphere: bool, batched: bool,
                       layout: MeshLayout = CPU_LAYOUT):
    """Kernel: gravity and the springs of every vertex, Verlet, then the plane and the sphere (CS184's order) where
    ``plane``/``sphere`` are set; over ``copies * n`` threads. A pinned vertex keeps its
    position with a zero displacement. ``layout``: how the adjacency is laid out and walked (:class:`MeshLayout`).

    With ``layout.provot_bound`` the pass also leaves, for the fused stage's Provot pass, each vertex's displacement
    ``|d|`` (``moved``) and its ``headroom``: the least room any of its springs has left below ``PROVOT_ROOM`` of its
    Provot limit, less ``|d|``. A spring is at most as much longer after the pass as its two ends moved, so where a
    vertex's headroom is at least the largest displacement (warpcloth/mesh_passes.py), none of its springs reaches
    Provot's first test and the Provot pass need not read them: they would add nothing, and the result is the same
    bit for bit. Most springs of a cloth are far from their limit, so most vertices cost Provot their position
    alone, as on the grid."""
    vec3 = vector_type(dtype)
    vertex_of = vertex_of_thread_func(batched)
    is_pinned = pinned_func(has_pins)
    direct = not layout.differentiable
    forces = spring_forces_func(dtype, layout)
    springs_of = springs_of_func(layout)
    read, write = state_access_funcs(dtype, direct=direct)
    _, _, scalar = model_reads(dtype, layout.offset_type, direct=direct)
    integrate = integrate_func(dtype, plane=plane, sphere=sphere)
    offsets = layout.offset_type
    rest_type = rest_length_funcs(dtype, layout)[0]
    bounded = layout.provot_bound
    forces_room = spring_forces_room_func(dtype, layout) if bounded else None

    @wp.func
    def verlet_vertex(c: int, i: int, copy: int, slice_start: wp.array(dtype=wp.int32),
                      counts: wp.array(dtype=wp.int32), offset: wp.array(dtype=offsets), rest: wp.array(dtype=rest_type),
                      mass_weight: wp.array(dtype=dtype), pinned: wp.array(dtype=wp.int32), gravity: vec3, dt: dtype,
                      colliders: colliders_struct(dtype), ks: wp.array(dtype=dtype), damping: wp.array(dtype=dtype),
                      mass: wp.array(dtype=dtype), plane_friction: wp.array(dtype=dtype),
                      sphere_friction: wp.array(dtype=dtype), x_in: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3),
                      x_out: wp.array(dtype=vec3), v_out: wp.array(dtype=vec3), headroom: wp.array(dtype=dtype),
                      moved: wp.array(dtype=dtype)):
        x = read(x_in, c)
        v = vec3(dtype(0.0))
        step = dtype(0.0)
        room = dtype(0.0)
        if is_pinned(pinned, i) == 0:
            m = mass[copy]
            if wp.static(not uniform_mass):
                m = m * scalar(mass_weight, i)
            k = ks[copy]
            first, pulling, bending, total = springs_of(slice_start, counts, i)
            f = gravity * m
            if wp.static(bounded):
                f, room = forces_room(f, x, x_in, c, i, offset, rest, first, pulling, bending, total, k,
                                      k * dtype(wp.static(BENDING_KS_SCALE)))
            else:
                f = forces(f, x, x_in, c, i, offset, rest, first, pulling, bending, k,
                           k * dtype(wp.static(BENDING_KS_SCALE)))
            x_new, v = integrate(x, read(v_in, c), f, m, dtype(1.0) - damping[copy], dt, copy, colliders,
                                 plane_friction, sphere_friction)
            if wp.static(bounded):
                step = wp.length(x_new - x)
            x = x_new
        write(x_out, c, x)
        write(v_out, c, v)
        if wp.static(bounded):
            headroom[c] = room - step
            moved[c] = step

    @wp.kernel(module="unique", module_options=layout.module_options())
    def mesh_verlet(
        # Model:
        n: int,
        slice_start: wp.array(dtype=wp.int32),
        counts: wp.array(dtype=wp.int32),
        offset: wp.array(dtype=offsets),
        rest: wp.array(dtype=rest_type),
        mass_weight: wp.array(dtype=dtype),
        pinned: wp.array(dtype=wp.int32),
        gravity: vec3,
        dt: dtype,
        colliders: colliders_struct(dtype),
        # Material, per copy:
        ks: wp.array(dtype=dtype),
        damping: wp.array(dtype=dtype),
        mass: wp.array(dtype=dtype),
        plane_friction: wp.array(dtype=dtype),
        sphere_friction: wp.array(dtype=dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
        # Out with ``provot_bound`` (else not written): each vertex's headroom and displacement.
        headroom: wp.array(dtype=dtype),
        moved: wp.array(dtype=dtype),
    ):
        tid = wp.tid()
        copy, i = vertex_of(tid, n)
        verlet_vertex(tid, i, copy, slice_start, counts, offset, rest, mass_weight, pinned, gravity, dt, colliders,
                      ks, damping, mass, plane_friction, sphere_friction, x_in, v_in, x_out, v_out, headroom, moved)

    return mesh_verlet


@functools.cache
def mesh_provot_kernel(dtype, *, has_pins: bool, sphere: bool, batched: bool, v_in_place: bool = False,
                       layout: MeshLayout = CPU_LAYOUT):
    """Kernel: Provot's constraint on every spring, each free vertex moved by the mean correction, then, with
    ``sphere``, onto the sphere if it is inside (kernels/collide.py ``sphere_hold_func``).

    ``v_in_place``: launched with ``v_out`` the same array as ``v_in``, which it reads and writes only where a
    vertex is corrected (a vertex's v is its own; never on a tape, which keeps each state). ``layout`` as
    for :func:`mesh_verlet_kernel`."""
    vec3 = vector_type(dtype)
    vertex_of = vertex_of_thread_func(batched)
    is_pinned = pinned_func(has_pins)
    direct = not layout.differentiable
    provot_mean = provot_mean_func(dtype, layout, has_pins=has_pins)
    springs_of = springs_of_func(layout)
    read, _ = state_access_funcs(dtype, direct=direct)
    moved = provot_write_func(dtype, direct=direct, v_in_place=v_in_place)
    hold = sphere_hold_func(dtype)
    offsets = layout.offset_type
    rest_type = rest_length_funcs(dtype, layout)[0]
    _, _, scalar = model_reads(dtype, layout.offset_type, direct=direct)

    @wp.func
    def provot_vertex(c: int, i: int, slice_start: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                      offset: wp.array(dtype=offsets), rest: wp.array(dtype=rest_type), pinned: wp.array(dtype=wp.int32),
                      colliders: colliders_struct(dtype), headroom: wp.array(dtype=dtype), bound: wp.array(dtype=dtype),
                      x_in: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3), x_out: wp.array(dtype=vec3),
                      v_out: wp.array(dtype=vec3)):
        x = read(x_in, c)
        delta = vec3(dtype(0.0))
        # With ``provot_bound``: a spring's length grew by at most the two ends' displacements, and no vertex moved
        # more than ``bound``: where the headroom is at least that, no spring of the vertex reaches Provot's test.
        tested = True
        if wp.static(layout.provot_bound):
            tested = scalar(headroom, c) < scalar(bound, 0)
        if is_pinned(pinned, i) == 0:
            if tested:
                first, _, _, total = springs_of(slice_start, counts, i)
                delta = provot_mean(x_in, c, i, x, offset, rest, pinned, first, total)
            if wp.static(sphere):
                delta = hold(x + delta, colliders.sphere_origin, colliders.sphere_radius) - x
        moved(x_out, v_in, v_out, c, x, delta)

    @wp.kernel(module="unique", module_options=layout.module_options())
    def mesh_provot(
        # Model:
        n: int,
        slice_start: wp.array(dtype=wp.int32),
        counts: wp.array(dtype=wp.int32),
        offset: wp.array(dtype=offsets),
        rest: wp.array(dtype=rest_type),
        pinned: wp.array(dtype=wp.int32),
        colliders: colliders_struct(dtype),
        # With ``provot_bound`` (else not read): the Verlet pass's headroom, and (1,) the largest displacement.
        headroom: wp.array(dtype=dtype),
        bound: wp.array(dtype=dtype),
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        # Out:
        x_out: wp.array(dtype=vec3),
        v_out: wp.array(dtype=vec3),
    ):
        tid = wp.tid()
        _, i = vertex_of(tid, n)
        provot_vertex(tid, i, slice_start, counts, offset, rest, pinned, colliders, headroom, bound, x_in, v_in, x_out,
                      v_out)

    return mesh_provot
