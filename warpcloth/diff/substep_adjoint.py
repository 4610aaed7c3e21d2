"""The gradient of a grid cloth's rollout by hand-written adjoints: the forward solver's kernels forward, recording
what the backward pass reads, and kernels/grid_adjoint.py backward.

A taped rollout (the differentiable solver under ``wp.Tape``) keeps every stage's output and its gradient and runs
Warp's generated adjoint of each gather kernel, which evaluates every spring twice in each of them and adds its
adjoint to both ends with atomics: a forward and backward substep cost many times the forward solver's
(docs/gradients.md). Here the forward pass is the forward solver's own (on the CPU its scatter kernels, which
evaluate each spring once; on CUDA its gather passes), with the self-collision's pairs listed into per-substep lists
(warpcloth/diff/self_collision_pairs.py) and pushed together with the colliders in one pass. Each substep records
only the positions its later stages read (Verlet's output; the colliders' output where that stage runs), its pairs
and, on the CPU, Provot's sums; the adjoint of x and v runs backward through the records in two buffers, updated in
place, and the material's derivatives gather in per-mass accumulators.

Launches. ``wp.launch`` packs and checks every argument on each call, which on the CPU costs several times a small
kernel's run, so every launch is recorded once for each substep's records and replayed (kernels/launch.py
``CachedLaunch.at``). On CUDA, where even a replayed launch takes longer than the kernel, the passes are captured
as graphs from their second run on (warpcloth/diff/segment_graph.py). On the CPU, capturing a launch costs many
times the launch (docs/gradients.md): only the forward passes without records, runs of substeps that a rollout
repeats many times (a frame between two target frames, a checkpointed segment), are captured there, on their first
run.

Covers the grid cloths with Provot's mean (``"provot": "mean"``); a mesh cloth and CS184's sequential Provot run on
the tape (:class:`~warpcloth.diff.rollout.Rollout` chooses).
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..grid_passes import GridPasses
from ..kernels.accumulate import apply_mean_kernel
from ..kernels.diff_loss import squared_distance_kernel
from ..kernels.diff_self_collision import push_collide_kernel
from ..kernels.grid_adjoint import (
    GRAD_ROWS,
    material_gradient_kernel,
    material_partials_kernel,
    provot_adjoint_kernel,
    provot_spring_adjoint_kernel,
    push_collide_adjoint_kernel,
    spring_adjoint_kernel,
    verlet_mass_adjoint_kernel,
)
from ..kernels.grid_mass import vec6
from ..kernels.integrate import enabled_directions, rest_lengths_type, spring_force_kernel, verlet_update_kernel
from ..kernels.launch import CachedLaunch
from ..kernels.provot import provot_scatter_kernel
from ..solver import Material, Solver, State
from .segment_graph import SegmentGraphs
from .self_collision_pairs import ListedPairs, PairLists, PairStage

__all__ = ["SubstepAdjoint"]

MAX_CPU_GRAPHS = 8  # captured runs of forward substeps kept on the CPU (a frame's, a checkpointed segment's)
GRADIENT_CHUNKS = 1024  # threads a copy in the first pass of the material gradient's sums on CUDA
STAGES = frozenset({"verlet", "self_collision", "plane", "sphere", "provot"})  # the stages these passes run


@dataclass
class _Record:
    """What the backward pass of one substep reads besides its start and end states.

    Attributes:
        x1: (copies * N,) Verlet's output positions.
        x2: the pushes' and colliders' output positions (Provot's input); ``x1`` itself where no stage comes
            between Verlet and Provot.
        lists: the pairs within reach at ``x1``, where the scene has self-collision.
        sums: (copies * N,) vec4 Provot's summed corrections and weights at ``x2`` (the CPU's scatter pass leaves
            them), or None where the backward pass gathers them again (CUDA).
    """

    x1: wp.array
    x2: wp.array
    lists: PairLists | None
    sums: wp.array | None


def _material_key(mat: Material, grads: bool = False) -> tuple:
    """The arrays of ``mat`` that a captured pass reads (with ``grads``, also the gradient arrays it writes): part of
    every graph's key, since a graph replays the arrays it was captured with, whatever material the caller passes."""
    arrays = (mat.ks, mat.damping, mat.mass, mat.sphere_friction, mat.plane_friction)
    return arrays + tuple(a.grad for a in arrays) if grads else arrays


class SubstepAdjoint:
    """Forward and backward passes over substeps of a grid cloth, for :class:`~warpcloth.diff.rollout.Rollout`.

    Args:
        solver: the rollout's differentiable :class:`~warpcloth.solver.Solver` (its model, materials and states;
            its own passes are not run).
        graph: replay captured graphs where they pay (see the module's docstring; default True); False launches
            every pass from Python.
        gather: CUDA's layout (the forward gather passes, pairs from a hash grid, Provot's sums gathered again by
            the backward pass) in place of the CPU's (scatter passes, pairs from a neighbour list kept over steps,
            the sums kept); ``None`` (default): on CUDA. The CPU can run either (tests run CUDA's there).

    Attributes:
        pairs: the self-collision's pair lister (:class:`~warpcloth.diff.self_collision_pairs.ListedPairs` on the
            CPU, the hash grid of :class:`~warpcloth.diff.self_collision_pairs.PairStage` on CUDA), or None.
        chain: the states of a segment (:meth:`ensure` makes room), ``chain[0]`` its start.
        adjoint: the running adjoint of x and v: what :meth:`backward` with ``carry`` takes as that of the
            segment's end state, and after :meth:`backward`, that of its start.
    """

    def __init__(self, solver: Solver, graph: bool = True, gather: bool | None = None):
        if not self.covers(solver):
            raise ValueError(f"{solver.scene.source}: the hand-written adjoint covers grid cloths with Provot's "
                             "\"mean\" form; this one runs on the tape (Rollout(adjoint=\"tape\"))")
        if gather is False and solver.device.is_cuda:
            raise ValueError("SubstepAdjoint(gather=False): the CPU's layout lists pairs in the order of one thread; "
                             "a CUDA device takes the gather layout")
        m, scene = solver.model, solver.scene
        self.solver, self.model, self.device = solver, m, solver.device
        dev, dtype, vec3 = self.device, solver.dtype, solver.vec3
        g, c = m.grid, scene.cloth
        self.n = solver.num_points
        self.dim = dim = solver.copies * self.n
        self._nw, self._nh = g.nw, g.nh
        plane, sphere = scene.plane is not None, scene.sphere is not None
        self_collision = scene.self_collision_active
        has_pins = m.has_pins
        self._scatter = not (dev.is_cuda if gather is None else gather)  # the CPU's layout
        self._rest = wp.array(np.ascontiguousarray(g.rest_length.T), dtype=rest_lengths_type(dtype), device=dev)
        rows = solver.copies * g.nh
        directions = enabled_directions(c.enable_structural, c.enable_shearing, c.enable_bending)
        if self._scatter:  # the CPU forward solver's scatter kernels; Provot's sums kept for the backward pass
            self._spring_forces = CachedLaunch(spring_force_kernel(dtype, c.enable_structural, c.enable_shearing,
                                                                   c.enable_bending), rows, dev)
            self._integrate = CachedLaunch(verlet_update_kernel(dtype, batched=solver.copies > 1, has_pins=has_pins),
                                           dim, dev)
            self._corrections = CachedLaunch(provot_scatter_kernel(dtype, has_pins=has_pins), rows, dev)
            self._apply_mean = CachedLaunch(apply_mean_kernel(dtype, sphere=sphere, has_pins=has_pins), dim, dev)
            self.pairs = ListedPairs(m, solver.options) if self_collision else None
        else:  # CUDA's gather passes in the forward layout (the CPU runs their row-major exact form), unfused
            o, cuda = solver.options, dev.is_cuda
            self._grid = GridPasses(m, collide=False, tile_rows=o.tile_rows if cuda else 0,
                                    fast_math=o.fast_math and cuda)
            self.pairs = PairStage(m) if self_collision else None
        self._between = self_collision or plane or sphere  # a stage between Verlet and Provot
        # The CPU lists a mass's pairs and pushes it in one pass.
        listed = self._scatter and self_collision
        self._push = CachedLaunch(push_collide_kernel(dtype, self_collision=self_collision, plane=plane,
                                                      sphere=sphere, has_pins=has_pins, listed=listed), dim, dev)
        self._list_inputs = self.pairs.list_inputs if listed else (
            g.nw, g.nh, m.pinned, dtype(0.0), wp.zeros((1, 1), dtype=int, device=dev), wp.zeros(1, dtype=int, device=dev),
            0, 0, wp.zeros(1, dtype=wp.vec4i, device=dev), wp.zeros(1, dtype=int, device=dev),
            wp.zeros(1, dtype=int, device=dev))  # the neighbour list's arguments, not read there
        # Without pairs in a substep, its self-collision is the identity: the CPU's backward pass then skips it.
        self._plain_verlet_adjoint = CachedLaunch(verlet_mass_adjoint_kernel(
            dtype, self_collision=False, plane=plane, sphere=sphere, has_pins=has_pins,
            springs=directions if self._scatter else None), dim, dev)
        self._loss = CachedLaunch(squared_distance_kernel(dtype), dim, dev)
        # The CPU runs a kernel's threads one after the other, in index order: Provot's springs and the springs'
        # forces go backward in the passes before them (kernels/grid_adjoint.py), elsewhere in passes of their own.
        sequential = self._scatter
        self._provot_adjoint = CachedLaunch(provot_adjoint_kernel(dtype, has_pins=has_pins, sphere=sphere,
                                                                  recorded=self._scatter, sequential=sequential),
                                            dim, dev)
        self._provot_springs = CachedLaunch(provot_spring_adjoint_kernel(dtype, has_pins=has_pins), dim, dev)
        self._push_adjoint = CachedLaunch(push_collide_adjoint_kernel(dtype, plane=plane, sphere=sphere,
                                                                      has_pins=has_pins), dim, dev)
        self._verlet_adjoint = CachedLaunch(verlet_mass_adjoint_kernel(dtype, self_collision=self_collision,
                                                                       plane=plane, sphere=sphere, has_pins=has_pins,
                                                                       springs=directions if sequential else None),
                                            dim, dev)
        self._springs = CachedLaunch(spring_adjoint_kernel(dtype, directions), dim, dev)
        self._gradient = CachedLaunch(material_gradient_kernel(dtype), solver.copies, dev)
        # CUDA's layout sums the masses' derivatives in two passes (kernels/grid_adjoint.py material_partials_kernel).
        self._partials = None
        if not self._scatter:
            self._chunks = min(GRADIENT_CHUNKS, self.n)
            self._partials_launch = CachedLaunch(material_partials_kernel(), solver.copies * self._chunks, dev)
            self._partials = wp.zeros((len(GRAD_ROWS), solver.copies * self._chunks), dtype=wp.float64, device=dev)
        self.dtype = dtype
        self._thickness = dtype(c.thickness)
        self._inv_substeps = dtype(1.0 / scene.simulation.simulation_steps)
        self._dt = dtype(scene.simulation.dt)
        self._one = dtype(1.0)  # the scale of Provot's mean
        self._rest_uniform = vec6(dtype)()  # the gather reads every rest length from the model
        with wp.ScopedDevice(dev):
            self._force = wp.empty(dim, dtype=vec3)  # the scatter pass's spring forces, written whole
            self._v1 = wp.empty(dim, dtype=vec3)  # Verlet's and the colliders' v: the backward pass reads neither
            self._v2 = wp.empty(dim, dtype=vec3)
            self._adj_x = wp.zeros(dim, dtype=vec3)  # the running adjoint of x and v
            self._adj_v = wp.zeros(dim, dtype=vec3)
            self._adj_next = wp.empty(dim, dtype=vec3)  # the adjoint of Provot's input position
            self._adj_pushed = wp.empty(dim, dtype=vec3)  # the adjoint of the pushes' input position
            self._push_adj = wp.zeros(dim, dtype=vec3)
            self._mean_adj = wp.empty(dim, dtype=wp.types.vector(4, dtype))
            self._displacement_adj = wp.empty(dim, dtype=vec3)
            self._grads = wp.zeros((len(GRAD_ROWS), dim), dtype=wp.float64)
            self._no_target = wp.zeros(self.n, dtype=vec3)
            self._no_sums = wp.zeros(1, dtype=wp.types.vector(4, dtype))
            self._no_pairs = PairLists(pairs=wp.zeros((1, 1), dtype=wp.int32), found=wp.zeros(1, dtype=wp.int32))
            self._seen = wp.zeros(1, dtype=wp.int32)  # the most pairs a mass had in each substep (ensure)
        self.adjoint = State(self._adj_x, self._adj_v)
        self._width = self.pairs.max_pairs if self.pairs is not None else 0  # of the records' lists
        self.chain: list[State] = []
        self._records: list[_Record] = []
        self._scratch = self._new_record()  # the forward-only passes' record, overwritten each substep
        self._graphs = SegmentGraphs(dev, graph)  # CUDA: captured from a pass's second run
        self._cpu_graphs: dict[Hashable, object] = {}
        self._cpu_capture = graph and dev.is_cpu

    @staticmethod
    def covers(solver: Solver) -> bool:
        """Whether the hand-written adjoint covers the solver's scene: a grid cloth with Provot's mean and no mesh
        collider (whose contact its passes do not run: such scenes take the tape), and no stage but those its passes
        run (:data:`STAGES`)."""
        return (solver.grid is not None and solver.scene.simulation.provot == "mean" and not solver.scene.meshes
                and set(solver.stage_names) <= STAGES)

    # --- buffers ----------------------------------------------------------------------------------------------

    def _new_record(self) -> _Record:
        dev, vec3, dim = self.device, self.solver.vec3, self.dim
        x1 = wp.empty(dim, dtype=vec3, device=dev)
        lists = None
        if self.pairs is not None:
            lists = PairLists(pairs=wp.empty((dim, self._width), dtype=wp.int32, device=dev),
                              found=wp.zeros(dim, dtype=wp.int32, device=dev))
        sums = wp.empty(dim, dtype=wp.types.vector(4, self.dtype), device=dev) if self._scatter else None
        return _Record(x1=x1, x2=wp.empty(dim, dtype=vec3, device=dev) if self._between else x1, lists=lists,
                       sums=sums)

    def ensure(self, length: int) -> None:
        """Room for a segment of ``length`` substeps (and lists as long as the pair lister's)."""
        if self.pairs is not None and self.pairs.max_pairs != self._width:  # grown: new lists, new graphs
            self._width = self.pairs.max_pairs
            self._records = []
            self._scratch = self._new_record()
            self.clear_graphs()
        while len(self.chain) < length + 1:
            self.chain.append(self.solver.new_state())
        while len(self._records) < length:
            self._records.append(self._new_record())
        if len(self._seen) < length + 1:  # index 0 for the passes without records, i + 1 for record i
            self._seen = wp.zeros(2 * length + 1, dtype=wp.int32, device=self.device)
            self.clear_graphs()

    def bytes_per_step(self) -> int:
        """Device bytes a recorded substep holds: its end state, the recorded positions, sums and pair lists."""
        item = 4 if self.solver.precision == "float32" else 8
        vectors = 4 if self._between else 3
        total = self.dim * item * (3 * vectors + (4 if self._scatter else 0))
        if self.pairs is not None:
            total += self.dim * (self.pairs.max_pairs + 1) * 4
        return total

    def clear_graphs(self) -> None:
        """Forgets the captured passes (the arrays they read are about to change)."""
        self._graphs.clear()
        self._cpu_graphs.clear()

    # --- forward ----------------------------------------------------------------------------------------------

    def _substep(self, mat: Material, src: State, dst: State, rec: _Record, slot: Hashable, seen_at: int) -> None:
        """One substep into ``rec``; ``slot``: which record (the launches kept for its arrays); ``seen_at``: where
        ``seen`` keeps whether the substep had pairs."""
        m = self.model
        s1 = State(rec.x1, self._v1)
        if self._scatter:
            self._spring_forces.at(slot, self._nw, self._nh, self._rest, mat.ks, src.x, self._force)
            self._integrate.at(slot, self.n, m.pinned, mat.damping, mat.mass, m.gravity, self._dt, self._force, src.x,
                               src.v, s1.x, s1.v)
        else:
            self._grid.run_verlet(mat, src, src, s1)
        s2 = s1
        if self._between:
            s2 = State(rec.x2, self._v2)
            lists, most_found = self._no_pairs, self._no_pairs.found
            if self.pairs is not None:
                lists, most_found = rec.lists, self.pairs.most_found_array
            pushes = (self._thickness, self._inv_substeps, m.colliders, mat.plane_friction, mat.sphere_friction,
                      lists.pairs, lists.found, most_found, self._seen, seen_at, src.x, s1.x, s1.v, s2.x, s2.v)
            if self._scatter and self.pairs is not None:
                self.pairs.refresh(rec.x1, self._v1, slot)
                lists.found.zero_()
            elif self.pairs is not None:
                self.pairs.list_into(rec.x1, lists)
            self._push.at(slot, *self._list_inputs, *pushes)
        if self._scatter:
            self._corrections.at(slot, self._nw, self._nh, self._rest, m.pinned, s2.x, rec.sums)
            self._apply_mean.at(slot, self._one, self.n, m.pinned, m.colliders, rec.sums, s2.x, s2.v, dst.x, dst.v)
        else:
            self._grid.run_provot(mat, src, s2, dst)

    def advance(self, mat: Material, state: State, count: int, targets: Sequence[wp.array | None] = (),
                weight: float = 0.0, loss: wp.array | None = None) -> None:
        """``count`` substeps of ``state`` in place, without records; ``targets[i]`` (where given) is the target of
        the state after substep i, whose loss terms are added to ``loss``."""
        targets = tuple(targets) + (None,) * (count - len(targets))
        done = 0
        while done < count:  # runs of substeps up to the next target: a rollout repeats them, a graph replays them
            run = next((i + 1 for i in range(done, count) if targets[i] is not None), count) - done
            self._run_forward(mat, state, run)
            done += run
            if targets[done - 1] is not None:
                self._loss.at(("loss", state.x), weight, targets[done - 1], state.x, loss)

    def _run_forward(self, mat: Material, state: State, count: int) -> None:
        def body() -> None:
            for _ in range(count):
                self._substep(mat, state, state, self._scratch, "scratch", 0)

        key = ("advance", state.x, state.v, count, _material_key(mat))
        if not self._cpu_capture:
            self._graphs.run(key, body)
            return
        graph = self._cpu_graphs.get(key)
        if graph is None:
            if len(self._cpu_graphs) >= MAX_CPU_GRAPHS:
                self._cpu_graphs.pop(next(iter(self._cpu_graphs)))
            with wp.ScopedCapture(device=self.device) as capture:
                body()
            graph = self._cpu_graphs[key] = capture.graph
        wp.capture_launch(graph)

    def step(self, mat: Material, src: State, dst: State) -> None:
        """One substep from ``src`` to ``dst`` (which may be the same state), without records or graphs."""
        self._substep(mat, src, dst, self._scratch, "scratch", 0)

    def forward(self, mat: Material, source: State, length: int, targets: Sequence[wp.array | None], weight: float,
                loss: wp.array) -> None:
        """A recorded segment of ``length`` substeps from ``source`` through :attr:`chain` (after :meth:`ensure`),
        ``targets[i]`` the target of ``chain[i + 1]`` or None; its loss terms are added to ``loss``."""
        targets = tuple(targets)
        chain = self.chain

        def body() -> None:
            wp.copy(chain[0].x, source.x)
            wp.copy(chain[0].v, source.v)
            self._seen.zero_()
            for i in range(length):
                self._substep(mat, chain[i], chain[i + 1], self._records[i], i, i + 1)
                if targets[i] is not None:
                    self._loss.at(i, weight, targets[i], chain[i + 1].x, loss)

        self._graphs.run(("forward", source.x, source.v, length, targets, weight, loss, _material_key(mat)), body)

    # --- backward ---------------------------------------------------------------------------------------------

    def backward(self, mat: Material, length: int, targets: Sequence[wp.array | None], weight: float,
                 carry: bool) -> None:
        """The adjoint of the segment :meth:`forward` last recorded, of its loss terms and, with ``carry``, of what
        the later segment's :meth:`backward` left for the segment's end state; writes the segment's d loss /
        d material into each material array's ``grad``."""
        targets = tuple(targets)
        # Which substeps had pairs (a host read: the CPU's, whose backward pass is not captured, skips the others').
        seen = self._seen.numpy()[1:length + 1] if self._scatter and self.pairs is not None else np.ones(length)

        def body() -> None:
            if not carry:
                self._adj_x.zero_()
                self._adj_v.zero_()
            self._grads.zero_()
            for i in reversed(range(length)):
                self._substep_adjoint(mat, i, targets[i], weight, bool(seen[i]))
            sums, per_copy = self._grads, self.n
            if self._partials is not None:
                self._partials_launch(self.n, self._chunks, self._grads, self._partials)
                sums, per_copy = self._partials, self._chunks
            self._gradient(per_copy, sums, mat.ks, mat.mass, mat.ks.grad, mat.damping.grad, mat.mass.grad,
                           mat.plane_friction.grad, mat.sphere_friction.grad)

        self._graphs.run(("backward", length, targets, weight, carry, _material_key(mat, grads=True)), body)

    def _substep_adjoint(self, mat: Material, i: int, target: wp.array | None, weight: float, pairs: bool) -> None:
        m, src, dst, rec = self.model, self.chain[i], self.chain[i + 1], self._records[i]
        nw, nh = self._nw, self._nh
        lists = rec.lists or self._no_pairs
        self._provot_adjoint.at(i, nw, nh, m.rest_length, self._rest_uniform, self._rest, m.pinned, m.colliders,
                                self.dtype(weight if target is not None else 0.0),
                                self._no_target if target is None else target, rec.x2,
                                self._no_sums if rec.sums is None else rec.sums, dst.x, self._adj_x, self._adj_v,
                                self._adj_next, self._mean_adj)
        if not self._scatter:  # else done in the pass before (sequential)
            self._provot_springs.at(i, nw, nh, self._rest, m.pinned, rec.x2, self._mean_adj, self._adj_next)
        next_adj, verlet_adjoint = self._adj_next, self._plain_verlet_adjoint
        if rec.lists is not None and pairs:
            verlet_adjoint = self._verlet_adjoint
            self._push_adjoint.at(i, self.n, m.pinned, m.colliders, mat.plane_friction, mat.sphere_friction,
                                  self._thickness, self._inv_substeps, lists.pairs, lists.found, src.x, rec.x1,
                                  self._adj_next, self._adj_v, self._adj_pushed, self._push_adj, self._adj_x,
                                  self._grads)
            next_adj = self._adj_pushed
        verlet_adjoint.at(i, nw, nh, self._rest, m.pinned, self._dt, m.colliders, self._thickness, mat.ks,
                                mat.damping, mat.mass, mat.plane_friction, mat.sphere_friction, lists.pairs,
                                lists.found, src.x, src.v, rec.x1, next_adj, self._push_adj, self._adj_x, self._adj_v,
                                self._displacement_adj, self._grads)
        if not self._scatter:
            self._springs.at(i, nw, nh, self._rest, self._dt, mat.ks, mat.mass, src.x, self._displacement_adj,
                             self._adj_x, self._grads)
