"""The passes of a step over a mesh cloth (kernels/mesh_step.py): its adjacency on the device, and their launches.

The grid's passes (warpcloth/grid_passes.py) find a mass's springs by the stencil; a mesh's vertex finds them in
its adjacency (:class:`MeshAdjacency`), built once from the :class:`~warpcloth.cloth_mesh.ClothMesh`'s spring
list. The step is the grid's: a Verlet pass and a Provot pass, with the colliders in the Verlet pass where no
self-collision comes between, and then both run as one stage (:meth:`MeshPasses.run_fused`) in which the Provot pass
corrects v in place; with self-collision each stage writes a whole state; in the differentiable solver each stage
is its own launch writing new arrays, for the tape.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import warp as wp

from .cloth_mesh import ClothMesh
from .kernels.largest import Largest
from .kernels.launch import CachedLaunch, PlainLaunch
from .kernels.mesh_springs import spring_provot_kernel, spring_verlet_kernel
from .kernels.mesh_step import COUNT_BITS, SHORT_OFFSET, MeshLayout, mesh_provot_kernel, mesh_verlet_kernel

__all__ = [
    "MESH_SLICE", "DeviceAdjacency", "MeshAdjacency", "MeshPasses", "mass_weights", "mesh_adjacency",
    "upload_adjacency",
]

# Entry classes of a vertex's adjacency, in the order a range holds them (kernels/mesh_step.py).
PULLING, BENDING, PASSIVE = 0, 1, 2
MESH_SLICE = 32  # CUDA's layout: the vertices of a warp interleave their springs (DeviceAdjacency)


@dataclass(frozen=True)
class MeshAdjacency:
    """Each vertex's incident springs (CSR), as NumPy arrays; every spring appears once from each end.

    The springs are also listed once each, ordered by class (those that pull with ks, then the bending ones, then
    the passive ones; within a class in the mesh's order), for the layout that evaluates each spring once and lets
    each vertex gather the results (kernels/mesh_springs.py).

    Attributes:
        ranges: (N, 4) int32 ``(begin, bending, passive, end)``: vertex i's entries are ``begin..end``; of them
            ``begin..bending`` pull with ks, ``bending..passive`` with the bending scale times ks, ``passive..end``
            are of a disabled kind (Provot alone constrains them).
        other: (E,) int32 the spring's other end (E = twice the springs).
        spring: (E,) int64 the spring's index in the mesh's list.
        sign: (E,) int8 +1 where the vertex is the spring's first end (``spring_a``), -1 where it is its second.
        rest: (E,) float64 the spring's rest length, scene units.
        entry_spring: (E,) int32 the spring's index ``s`` in the class order where the vertex is its first end, and
            ``-1 - s`` where it is its second.
        order: (M,) int64 the mesh's spring at each place of the class order; ``bending_start``, ``passive_start``:
            where the bending and the passive springs begin in it.
    """

    ranges: np.ndarray
    other: np.ndarray
    spring: np.ndarray
    sign: np.ndarray
    rest: np.ndarray
    entry_spring: np.ndarray
    order: np.ndarray
    bending_start: int
    passive_start: int

    @property
    def max_degree(self) -> int:
        """The most entries any vertex has (the unrolled loops' length in the differentiable kernels)."""
        counts = self.ranges[:, 3] - self.ranges[:, 0]
        return int(counts.max()) if counts.size else 0


def mesh_adjacency(mesh: ClothMesh, structural: bool, shearing: bool, bending: bool) -> MeshAdjacency:
    """The per-vertex adjacency of ``mesh`` for the enabled spring kinds (the others are ``passive``).

    Within a vertex's class the entries keep the spring list's order (first ends before second ends of one spring
    never meet: a spring joins two vertices), so the adjacency, and with it every sum, is fixed by the mesh.
    """
    n, m = mesh.num_points, mesh.num_springs
    if 2 * m >= 2**31:
        raise ValueError(f"a mesh of {m} springs has more adjacency entries than int32 indices reach")
    a = np.asarray(mesh.spring_a, dtype=np.int64)
    b = np.asarray(mesh.spring_b, dtype=np.int64)
    kind = np.asarray(mesh.spring_kind, dtype=np.int64)
    pulls = np.array([structural, shearing, bending])[kind]
    spring_class = np.where(~pulls, PASSIVE, np.where(kind == 2, BENDING, PULLING))
    order = np.argsort(spring_class, kind="stable")
    place = np.empty(m, dtype=np.int64)
    place[order] = np.arange(m)
    vertex = np.concatenate([a, b])
    other = np.concatenate([b, a])
    spring = np.concatenate([np.arange(m), np.arange(m)])
    sign = np.concatenate([np.ones(m, np.int8), -np.ones(m, np.int8)])
    entry_class = np.concatenate([spring_class, spring_class])
    entries = np.lexsort((spring, entry_class, vertex))
    vertex, other, spring, sign, entry_class = (v[entries] for v in (vertex, other, spring, sign, entry_class))
    # Where each (vertex, class) starts: ranges[i, c] = entries before class c of vertex i.
    counts = np.zeros((n, 3), dtype=np.int64)
    np.add.at(counts, (vertex, entry_class), 1)
    starts = np.concatenate([[0], np.cumsum(counts.sum(axis=1))])[:-1]
    ranges = np.stack([starts, starts + counts[:, 0], starts + counts[:, 0] + counts[:, 1],
                       starts + counts.sum(axis=1)], axis=1)
    rest = np.asarray(mesh.rest_length, dtype=np.float64)[spring]
    entry_spring = np.where(sign > 0, place[spring], -1 - place[spring])
    classes = np.bincount(spring_class, minlength=3)
    return MeshAdjacency(ranges=ranges.astype(np.int32), other=other.astype(np.int32), spring=spring,
                         sign=sign, rest=rest, entry_spring=entry_spring.astype(np.int32), order=order,
                         bending_start=int(classes[0]), passive_start=int(classes[0] + classes[1]))


@dataclass(frozen=True)
class DeviceAdjacency:
    """A :class:`MeshAdjacency` on the device, in the layout its kernels walk (kernels/mesh_step.py).

    Attributes:
        stride: the layout's stride: 1 (CSR), or the width of the slices whose vertices' springs are interleaved.
        slice_start: (ceil(N / stride),) int32 each slice's first entry; vertex i's spring s is entry
            ``slice_start[i // stride] + i % stride + s * stride``.
        counts: (N,) int32 each vertex's pulling springs, the end of its bending ones and all its springs, packed
            in ``COUNT_BITS`` each (kernels/mesh_step.py ``springs_of_func``).
        offset: (E',) int16 or int32 each entry's other end less its vertex; rest: (E',) its rest length, of the
            solver's float type; E' is E for CSR, and E with each slice padded to its vertices' largest count
            otherwise.
        entry_spring: (E',) int32 :attr:`MeshAdjacency.entry_spring` in the same layout.
        spring_a, spring_b: (M,) int32 the springs' ends in the class order; spring_rest: (M,) their rest lengths.
        rest_shape: (N,) the mesh's rest positions, for :attr:`~warpcloth.kernels.mesh_step.MeshLayout.rest_shape`
            (CUDA's layout, where the rest lengths are those of the rest shape), else None.
    """

    stride: int
    slice_start: wp.array
    counts: wp.array
    offset: wp.array
    rest: wp.array
    entry_spring: wp.array
    spring_a: wp.array
    spring_b: wp.array
    spring_rest: wp.array
    rest_shape: wp.array | None = None

    @property
    def layout(self) -> MeshLayout:
        """The forward kernels' layout of these arrays (kernels/mesh_step.py ``MeshLayout``)."""
        return MeshLayout(stride=self.stride, short_offsets=self.offset.dtype == wp.int16)


def sliced_entries(adjacency: MeshAdjacency, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """``(slice_start, place)``: each slice's first entry in the layout of ``stride`` and, for each CSR entry, its
    place in that layout (CSR itself for a stride of 1). A slice is ``stride`` consecutive vertices; its width is
    their largest count, so that every vertex's springs fit."""
    begin, end = adjacency.ranges[:, 0].astype(np.int64), adjacency.ranges[:, 3].astype(np.int64)
    count = end - begin
    n = len(count)
    vertex = np.repeat(np.arange(n), count)
    s = np.arange(len(vertex)) - begin[vertex]  # each entry's place among its vertex's springs
    if stride == 1:
        return begin, begin[vertex] + s
    slices = -(-n // stride)
    padded = np.zeros(slices * stride, dtype=np.int64)
    padded[:n] = count
    width = padded.reshape(slices, stride).max(axis=1)
    slice_start = np.concatenate([[0], np.cumsum(width * stride)])[:-1]
    first = slice_start[np.arange(n) // stride] + np.arange(n) % stride
    return slice_start, first[vertex] + s * stride


def upload_adjacency(mesh: ClothMesh, adjacency: MeshAdjacency, dtype, stride: int = 1) -> DeviceAdjacency:
    """The adjacency's arrays on the current device (``wp.ScopedDevice``) in the layout of ``stride``, lengths as
    ``dtype``; the other ends as 16-bit offsets where every spring allows."""
    slice_start, place = sliced_entries(adjacency, stride)
    size = int(place.max()) + 1 if place.size else 1
    begin, bending, passive, end = (adjacency.ranges[:, c].astype(np.int64) for c in range(4))
    if (end - begin).max(initial=0) >= 1 << COUNT_BITS:
        raise ValueError(f"a mesh vertex has {(end - begin).max()} springs; the solver takes at most "
                         f"{(1 << COUNT_BITS) - 1} a vertex")
    if size >= 2**31:
        raise ValueError(f"a mesh of {mesh.num_springs} springs has more adjacency entries than int32 indices reach")
    counts = (bending - begin) | (passive - begin) << COUNT_BITS | (end - begin) << 2 * COUNT_BITS
    vertex = np.repeat(np.arange(len(begin)), end - begin)
    offset = adjacency.other.astype(np.int64) - vertex
    short = bool(np.abs(offset).max(initial=0) < SHORT_OFFSET)

    def laid_out(values: np.ndarray, dtype_np) -> np.ndarray:
        out = np.zeros(size, dtype=dtype_np)
        out[place] = values
        return out

    order = adjacency.order
    rest_shape = None
    if stride > 1:  # CUDA: where the rest lengths are the rest shape's, its forward passes may measure them there
        x = np.asarray(mesh.rest_positions, dtype=np.float64)
        measured = np.linalg.norm(x[np.asarray(mesh.spring_b)] - x[np.asarray(mesh.spring_a)], axis=1)
        if np.allclose(measured, mesh.rest_length, rtol=1e-12, atol=0.0):
            rest_shape = wp.array(x, dtype=wp.types.vector(3, dtype))
    return DeviceAdjacency(stride=stride, slice_start=wp.array(slice_start.astype(np.int32), dtype=wp.int32),
                           counts=wp.array(counts.astype(np.int32), dtype=wp.int32),
                           offset=wp.array(laid_out(offset, np.int16 if short else np.int32),
                                           dtype=wp.int16 if short else wp.int32),
                           rest=wp.array(laid_out(adjacency.rest, np.float64), dtype=dtype),
                           entry_spring=wp.array(laid_out(adjacency.entry_spring, np.int32), dtype=wp.int32),
                           spring_a=wp.array(np.asarray(mesh.spring_a)[order], dtype=wp.int32),
                           spring_b=wp.array(np.asarray(mesh.spring_b)[order], dtype=wp.int32),
                           spring_rest=wp.array(np.asarray(mesh.rest_length)[order], dtype=dtype),
                           rest_shape=rest_shape)


def mass_weights(mass: np.ndarray) -> tuple[float, np.ndarray | None]:
    """``(mean, weights)``: the vertices' mean mass (kg) and each one's mass over it, or ``None`` when all are
    equal, so that a uniform mesh's vertex mass is the mean itself, bit for bit (the grid's mass per point)."""
    mass = np.asarray(mass, dtype=np.float64)
    if np.all(mass == mass[0]):
        return float(mass[0]), None
    mean = float(mass.mean())
    return mean, mass / mean


class MeshPasses:
    """The Verlet pass and the Provot pass over a mesh cloth, or both as one fused stage.

    Args:
        model: the solver's :class:`~warpcloth.solver.DeviceModel` of a mesh cloth (its ``adjacency`` uploaded).
        collide: resolve the plane and the sphere in the Verlet pass (where no self-collision comes between), and
            run both passes as one stage (:meth:`run_fused`).
        differentiable: the kernels the tape can differentiate (unrolled loops, an adjoint), else the forward ones.
        each_spring_once: the CPU's forward form: the Verlet pass evaluates each spring once and lets the vertices
            gather the forces (kernels/mesh_springs.py), and one thread walks each copy in both passes, instead of
            a thread a vertex evaluating its springs (kernels/mesh_step.py; CUDA's). The two agree bit for bit.
        fast_math: CUDA's forward kernels with approximate float32 arithmetic (``SolverOptions.fast_math``).
        rest_shape: the forward kernels measure each spring's rest length in the rest shape
            (:attr:`~warpcloth.kernels.mesh_step.MeshLayout.rest_shape`; the adjacency must hold it); ``None``:
            where CUDA's float32 passes compile with fast math.
        provot_bound: the fused stage's Provot pass reads the springs only of the vertices that the Verlet pass's
            bound leaves in doubt (:attr:`~warpcloth.kernels.mesh_step.MeshLayout.provot_bound`; the same states, bit
            for bit); ``None``: on CUDA wherever the solver runs the fused stage and a thread walks each vertex (its
            forward step without self-collision or mesh colliders). :meth:`run_provot` never reads the bound.
    """

    def __init__(self, model, *, collide: bool, differentiable: bool = False, each_spring_once: bool = False,
                 fast_math: bool = False, rest_shape: bool | None = None, provot_bound: bool | None = None):
        s, dtype, dev = model.scene, model.dtype, model.device
        adj = model.adjacency
        self.model = model
        self.fused = collide
        self.each_spring_once = each_spring_once and not differentiable
        self.n = model.num_points
        dim = model.copies * self.n
        batched = model.copies > 1
        # The tape records only plain launches; the forward step replays recorded ones (kernels/launch.py).
        launch = PlainLaunch if differentiable else CachedLaunch
        verlet = {"has_pins": model.has_pins, "uniform_mass": model.mass_weight is None, "batched": batched,
                  "plane": collide and s.plane is not None, "sphere": collide and s.sphere is not None}
        # The Provot pass keeps the sphere's inside empty (kernels/collide.py sphere_hold_func), as the grid's does.
        holds = {"has_pins": model.has_pins, "sphere": s.sphere is not None, "batched": batched}
        # The differentiable kernels unroll their loops (kernels/mesh_step.py); the forward ones, on CUDA compiled
        # with fast math where asked.
        fast = fast_math and dev.is_cuda
        has_shape = model.adjacency_arrays.rest_shape is not None
        if rest_shape and not has_shape:
            raise ValueError("MeshPasses(rest_shape=True): the adjacency holds no rest shape (upload_adjacency "
                             "keeps one for the sliced layout of a mesh whose rest lengths are its rest shape's)")
        in_shape = (fast and dtype == wp.float32 and has_shape) if rest_shape is None else rest_shape
        forward = dataclasses.replace(model.adjacency_arrays.layout, fast_math=fast, rest_shape=in_shape)
        layout = (dataclasses.replace(forward, unroll=adj.max_degree, differentiable=True, fast_math=False,
                                      rest_shape=False)
                  if differentiable else forward)
        arrays = model.adjacency_arrays
        self._rest = arrays.rest_shape if layout.rest_shape else arrays.rest
        # The solver runs the fused stage only where no mesh collider's contact comes between the passes.
        fused_gather = collide and not s.meshes and not differentiable and not self.each_spring_once
        if provot_bound and not fused_gather:
            raise ValueError("MeshPasses(provot_bound=True) bounds the fused stage's gather passes (collide=True, "
                             "forward, a thread a vertex)")
        # On the CPU, whose thread is bound by arithmetic rather than bytes, the bound's root a spring costs more
        # than the reads it saves (0.124 against 0.084 ms a fused step at 32 x 32, 2-core AMD EPYC, one run).
        self.bounded = (fused_gather and dev.is_cuda) if provot_bound is None else provot_bound
        # The fused stage's kernels (forward, reading the rest lengths as the other passes do).
        bounded = dataclasses.replace(forward, provot_bound=self.bounded, rest_shape=layout.rest_shape)
        if self.bounded:
            layout = bounded
            self._headroom = wp.empty(dim, dtype=dtype, device=dev)
            self._moved = wp.empty(dim, dtype=dtype, device=dev)
            self._largest = Largest(self._moved)
            self._bound = self._largest.value
        else:  # the kernels take the arrays and do not touch them
            self._headroom = self._moved = self._bound = wp.empty(1, dtype=dtype, device=dev)
        if self.each_spring_once:  # one thread a copy (kernels/mesh_springs.py)
            self.pulling = adj.passive_start
            del verlet["batched"]
            self._verlet = launch(spring_verlet_kernel(dtype, **verlet), model.copies, dev)
            self._force = wp.empty(max(1, model.copies * self.pulling), dtype=model.vec3, device=dev)  # scratch
        else:
            self._verlet = launch(mesh_verlet_kernel(dtype, layout=layout, **verlet), dim, dev)
        if self.each_spring_once:  # Provot too visits each spring once, one thread a copy (kernels/mesh_springs.py)
            del holds["batched"]
            self.springs = model.mesh.num_springs
            self._provot = launch(spring_provot_kernel(dtype, **holds), model.copies, dev)
            self._provot_in_place = launch(spring_provot_kernel(dtype, v_in_place=True, **holds), model.copies, dev)
            self._acc = wp.empty(model.copies * self.n, dtype=wp.types.vector(4, dtype), device=dev)  # scratch
        else:
            # The Provot pass alone reads no bound: it may follow another Verlet pass than the fused stage's.
            alone = dataclasses.replace(layout, provot_bound=False)
            self._provot = launch(mesh_provot_kernel(dtype, layout=alone, **holds), dim, dev)
            # In place: forward only, whatever the solver (never on a tape).
            self._provot_in_place = launch(mesh_provot_kernel(dtype, v_in_place=True, layout=bounded, **holds), dim,
                                           dev)
        self._dt = dtype(s.simulation.dt)
        # A uniform mesh's kernels read no weights; they still take an array argument.
        self._weights = model.mass_weight if model.mass_weight is not None else wp.empty(1, dtype=dtype, device=dev)
        if self.fused:
            self._new_x = wp.empty(dim, dtype=model.vec3, device=dev)

    def _verlet_pass(self, mat, x_in, v_in, x_out, v_out) -> None:
        m, a = self.model, self.model.adjacency_arrays
        step = (m.pinned, m.gravity, self._dt, m.colliders)
        friction = (mat.plane_friction, mat.sphere_friction)
        if self.each_spring_once:
            self._verlet(self.n, self.pulling, m.adjacency.bending_start, a.spring_a, a.spring_b, a.spring_rest,
                         a.slice_start, a.counts, a.entry_spring, self._weights, *step, mat.ks, mat.damping,
                         mat.mass, *friction, x_in, v_in, self._force, x_out, v_out)
        else:
            self._verlet(self.n, a.slice_start, a.counts, a.offset, self._rest, self._weights, *step, mat.ks,
                         mat.damping, mat.mass, *friction, x_in, v_in, x_out, v_out, self._headroom, self._moved)

    def _provot_pass(self, launch, x_in, v_in, x_out, v_out) -> None:
        m, a = self.model, self.model.adjacency_arrays
        if self.each_spring_once:
            launch(self.n, self.springs, a.spring_a, a.spring_b, a.spring_rest, m.pinned, m.colliders, x_in, v_in,
                   self._acc, x_out, v_out)
        else:
            launch(self.n, a.slice_start, a.counts, a.offset, self._rest, m.pinned, m.colliders, self._headroom,
                   self._bound, x_in, v_in, x_out, v_out)

    def run_verlet(self, mat, last, src, dst) -> None:
        self._verlet_pass(mat, src.x, src.v, dst.x, dst.v)

    def run_provot(self, mat, last, src, dst) -> None:
        self._provot_pass(self._provot, src.x, src.v, dst.x, dst.v)

    def run_fused(self, mat, last, src, dst) -> None:
        """Both passes: the Verlet pass writes its positions to a buffer of its own and v to ``dst``, which the
        Provot pass then corrects in place. ``dst`` may be ``src``: each thread reads the v it writes, and the Provot
        pass reads only the new positions."""
        self._verlet_pass(mat, src.x, src.v, self._new_x, dst.v)
        if self.bounded:
            self._largest()
        self._provot_pass(self._provot_in_place, self._new_x, dst.v, dst.x, dst.v)
