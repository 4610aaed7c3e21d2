"""The gradient of a grid cloth's rollout by hand-written adjoints: the forward solver's kernels forward, recording
what the backward pass reads, and kernels/grid_adjoint.py backward.

A taped rollout (the differentiable solver under ``wp.Tape``) keeps every stage's output and its gradient and runs
Warp's generated adjoint of each gather kernel, which evaluates every spring twice in each of them and adds its
adjoint to both ends with atomics: a forward and backward substep cost 11 to 15 times the forward solver's. Here the
forward pass is the forward solver's own (on the CPU its scatter kernels, which evaluate each spring once; on CUDA
its gather passes), with the self-collision's pairs listed into per-substep lists (warpcloth/diff/
self_collision_pairs.py) and pushed together with the colliders in one pass. Each substep records only the positions
its later stages read (Verlet's output; the colliders' output where that stage runs) and its pairs; the adjoint of
x and v runs backward through the records in two buffers, updated in place, and the material's derivatives gather
in per-mass accumulators. Forward and backward passes are replayed as graphs (``wp.ScopedCapture``, on the CPU too),
so that a small cloth's substep is not bound by Python's launches.

Covers the grid cloths with Provot's mean (``"provot": "mean"``); a mesh cloth and CS184's sequential Provot run on
the tape (:class:`~warpcloth.diff.rollout.Rollout` chooses).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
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
    provot_adjoint_kernel,
    provot_spring_adjoint_kernel,
    push_collide_adjoint_kernel,
    spring_adjoint_kernel,
    verlet_mass_adjoint_kernel,
)
from ..kernels.grid_mass import vec6
from ..kernels.integrate import enabled_directions, rest_lengths_type
from ..kernels.launch import CachedLaunch
from ..kernels.provot import provot_scatter_kernel
from ..solver import Material, Solver, State
from .self_collision_pairs import ListedPairs, PairLists, PairStage

__all__ = ["SubstepAdjoint"]

MAX_GRAPHS = 16  # captured passes kept (a fit asks for a few horizons and the segments of each)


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


class SubstepAdjoint:
    """Forward and backward passes over substeps of a grid cloth, for :class:`~warpcloth.diff.rollout.Rollout`.

    Args:
        solver: the rollout's differentiable :class:`~warpcloth.solver.Solver` (its model, materials and states;
            its own passes are not run).
        graph: replay the passes as captured graphs (default True); False launches every kernel from Python.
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
        m, scene = solver.model, solver.scene
        self.solver, self.model, self.device = solver, m, solver.device
        dtype = self.dtype = solver.dtype
        g = m.grid
        self.n = solver.num_points
        self.dim = solver.copies * self.n
        self._nw, self._nh = g.nw, g.nh
        plane, sphere = scene.plane is not None, scene.sphere is not None
        self_collision = scene.self_collision_active
        self._rest = wp.array(np.ascontiguousarray(g.rest_length.T), dtype=rest_lengths_type(dtype),
                              device=self.device)
        if gather is False and self.device.is_cuda:
            raise ValueError("SubstepAdjoint(gather=False): the CPU's layout lists pairs in the order of one thread; "
                             "a CUDA device takes the gather layout")
        self._cpu = not (self.device.is_cuda if gather is None else gather)  # the CPU's layout
        if self._cpu:  # the CPU forward solver's scatter passes, Provot's sums kept for the backward pass
            forward = Solver(scene, device=self.device.alias, precision=solver.precision, copies=solver.copies,
                             options=solver.options)
            self._verlet = forward.passes[0].run
            self._corrections = CachedLaunch(provot_scatter_kernel(dtype, has_pins=m.has_pins), solver.copies * g.nh,
                                             self.device)
            self._apply_mean = CachedLaunch(apply_mean_kernel(dtype, sphere=sphere, has_pins=m.has_pins), self.dim,
                                            self.device)
            self.pairs = ListedPairs(m, solver.options) if self_collision else None
        else:  # CUDA's gather passes in the forward layout, unfused so that Provot's input is kept
            o, cuda = solver.options, self.device.is_cuda  # the CPU runs the row-major exact form
            grid = GridPasses(m, collide=False, tile_rows=o.tile_rows if cuda else 0, fast_math=o.fast_math and cuda)
            self._verlet, self._provot = grid.run_verlet, grid.run_provot
            self.pairs = PairStage(m) if self_collision else None
        self._between = self_collision or plane or sphere  # a stage between Verlet and Provot
        has_pins = m.has_pins
        c = scene.cloth
        self._thickness = dtype(c.thickness)
        self._inv_substeps = dtype(1.0 / scene.simulation.simulation_steps)
        self._dt = dtype(scene.simulation.dt)
        self._one = dtype(1.0)  # the scale of Provot's mean
        self._rest_uniform = vec6(dtype)()  # the gather reads every rest length from the model
        self._push = push_collide_kernel(dtype, self_collision=self_collision, plane=plane, sphere=sphere,
                                         has_pins=has_pins)
        self._loss = squared_distance_kernel(dtype)
        self._provot_adjoint = provot_adjoint_kernel(dtype, has_pins=has_pins, sphere=sphere, recorded=self._cpu)
        self._provot_springs = provot_spring_adjoint_kernel(dtype, has_pins=has_pins)
        self._push_adjoint = push_collide_adjoint_kernel(dtype, plane=plane, sphere=sphere, has_pins=has_pins)
        self._verlet_adjoint = verlet_mass_adjoint_kernel(dtype, self_collision=self_collision, plane=plane,
                                                          sphere=sphere, has_pins=has_pins)
        self._springs = spring_adjoint_kernel(dtype, enabled_directions(c.enable_structural, c.enable_shearing,
                                                                        c.enable_bending))
        self._gradient = material_gradient_kernel(dtype)
        vec3, dim, dev = solver.vec3, self.dim, self.device
        with wp.ScopedDevice(dev):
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
        self.adjoint = State(self._adj_x, self._adj_v)
        self._width = self.pairs.max_pairs if self.pairs is not None else 0  # of the records' lists
        self.chain: list[State] = []
        self._records: list[_Record] = []
        self._scratch = self._new_record()  # the forward-only passes' record, overwritten each substep
        self._graphs: dict[Hashable, object] = {}
        self._use_graphs = graph

    @staticmethod
    def covers(solver: Solver) -> bool:
        """Whether the hand-written adjoint covers the solver's scene: a grid cloth with Provot's mean, and no mesh
        collider (whose contact it has no adjoint of; the tape's solver has)."""
        return solver.grid is not None and solver.scene.simulation.provot == "mean" and not solver.scene.meshes

    # --- buffers ----------------------------------------------------------------------------------------------

    def _new_record(self) -> _Record:
        dev, vec3 = self.device, self.solver.vec3
        x1 = wp.empty(self.dim, dtype=vec3, device=dev)
        lists = None
        if self.pairs is not None:
            lists = PairLists(pairs=wp.empty((self.dim, self._width), dtype=wp.int32, device=dev),
                              found=wp.zeros(self.dim, dtype=wp.int32, device=dev))
        return _Record(x1=x1, x2=wp.empty(self.dim, dtype=vec3, device=dev) if self._between else x1, lists=lists,
                       sums=wp.empty(self.dim, dtype=wp.types.vector(4, self.dtype), device=dev) if self._cpu else None)

    def ensure(self, length: int) -> None:
        """Room for a segment of ``length`` substeps (and lists as long as the pair lister's)."""
        if self.pairs is not None and self.pairs.max_pairs != self._width:  # grown: new lists, new graphs
            self._width = self.pairs.max_pairs
            self._records = []
            self._scratch = self._new_record()
            self._graphs.clear()
        while len(self.chain) < length + 1:
            self.chain.append(self.solver.new_state())
        while len(self._records) < length:
            self._records.append(self._new_record())

    def bytes_per_step(self) -> int:
        """Device bytes a recorded substep holds: its end state, the recorded positions and pair lists."""
        item = 4 if self.solver.precision == "float32" else 8
        total = self.dim * 3 * item * (4 if self._between else 3)
        if self.pairs is not None:
            total += self.dim * (self.pairs.max_pairs + 1) * 4
        return total

    # --- passes -----------------------------------------------------------------------------------------------

    def _run(self, key: Hashable, body: Callable[[], None]) -> None:
        """Runs ``body`` (device work only), captured as a graph on its first run and replayed after."""
        if not self._use_graphs:
            body()
            return
        graph = self._graphs.get(key)
        if graph is None:
            if len(self._graphs) >= MAX_GRAPHS:
                self._graphs.pop(next(iter(self._graphs)))
            with wp.ScopedCapture(device=self.device) as capture:
                body()
            graph = self._graphs[key] = capture.graph
        wp.capture_launch(graph)

    def clear_graphs(self) -> None:
        """Forgets the captured passes (the arrays they read are about to change)."""
        self._graphs.clear()

    def _substep(self, mat: Material, src: State, dst: State, rec: _Record) -> None:
        s1 = State(rec.x1, self._v1)
        self._verlet(mat, src, src, s1)
        s2 = s1
        if self._between:
            lists, most_found = self._no_pairs, self._no_pairs.found
            if self.pairs is not None:
                lists, most_found = rec.lists, self.pairs.most_found_array
                self.pairs.list_into(rec.x1, lists, self._v1)
            s2 = State(rec.x2, self._v2)
            m = self.model
            wp.launch(self._push, self.dim, device=self.device,
                      inputs=[self.n, m.pinned, self._thickness, self._inv_substeps, m.colliders, mat.plane_friction,
                              mat.sphere_friction, lists.pairs, lists.found, most_found, src.x, s1.x, s1.v],
                      outputs=[s2.x, s2.v])
        if self._cpu:
            m = self.model
            self._corrections(self._nw, self._nh, self._rest, m.pinned, s2.x, rec.sums)
            self._apply_mean(self._one, self.n, m.pinned, m.colliders, rec.sums, s2.x, s2.v, dst.x, dst.v)
        else:
            self._provot(mat, src, s2, dst)

    def _add_loss(self, weight: float, target: wp.array | None, x: wp.array, loss: wp.array) -> None:
        if target is not None:
            wp.launch(self._loss, self.dim, device=self.device, inputs=[weight, target, x], outputs=[loss])

    def advance(self, mat: Material, state: State, count: int, targets: Sequence[wp.array | None] = (),
                weight: float = 0.0, loss: wp.array | None = None) -> None:
        """``count`` substeps of ``state`` in place, without records; ``targets[i]`` (where given) is the target of
        the state after substep i, whose loss terms are added to ``loss``."""
        targets = tuple(targets) + (None,) * (count - len(targets))

        def body() -> None:
            for i in range(count):
                self._substep(mat, state, state, self._scratch)
                self._add_loss(weight, targets[i], state.x, loss)

        self._run(("advance", state.x, count, targets, weight, loss), body)

    def step(self, mat: Material, src: State, dst: State) -> None:
        """One substep from ``src`` to ``dst`` (which may be the same state), without records or graphs."""
        self._substep(mat, src, dst, self._scratch)

    def forward(self, mat: Material, source: State, length: int, targets: Sequence[wp.array | None], weight: float,
                loss: wp.array) -> None:
        """A recorded segment of ``length`` substeps from ``source`` through :attr:`chain` (after :meth:`ensure`),
        ``targets[i]`` the target of ``chain[i + 1]`` or None; its loss terms are added to ``loss``."""
        targets = tuple(targets)
        chain = self.chain

        def body() -> None:
            wp.copy(chain[0].x, source.x)
            wp.copy(chain[0].v, source.v)
            for i in range(length):
                self._substep(mat, chain[i], chain[i + 1], self._records[i])
                self._add_loss(weight, targets[i], chain[i + 1].x, loss)

        self._run(("forward", source.x, source.v, length, targets, weight, loss), body)

    def backward(self, mat: Material, length: int, targets: Sequence[wp.array | None], weight: float,
                 carry: bool) -> None:
        """The adjoint of the segment :meth:`forward` last recorded, of its loss terms and, with ``carry``, of what
        the later segment's :meth:`backward` left for the segment's end state; writes the segment's d loss /
        d material into each material array's ``grad``."""
        targets = tuple(targets)

        def body() -> None:
            if not carry:
                self._adj_x.zero_()
                self._adj_v.zero_()
            self._grads.zero_()
            for i in reversed(range(length)):
                self._substep_adjoint(mat, self.chain[i], self.chain[i + 1], self._records[i], targets[i], weight)
            wp.launch(self._gradient, self.solver.copies, device=self.device,
                      inputs=[self.n, self._grads, mat.ks, mat.mass],
                      outputs=[mat.ks.grad, mat.damping.grad, mat.mass.grad, mat.plane_friction.grad,
                               mat.sphere_friction.grad])

        self._run(("backward", length, targets, weight, carry), body)

    def _substep_adjoint(self, mat: Material, src: State, dst: State, rec: _Record, target: wp.array | None,
                         weight: float) -> None:
        m, dev, dim = self.model, self.device, self.dim
        nw, nh = self._nw, self._nh
        lists = rec.lists or self._no_pairs
        wp.launch(self._provot_adjoint, dim, device=dev,
                  inputs=[nw, nh, m.rest_length, self._rest_uniform, m.pinned, m.colliders, self.dtype(weight if target is not None else 0.0),
                          self._no_target if target is None else target, rec.x2,
                          self._no_sums if rec.sums is None else rec.sums, dst.x, self._adj_x, self._adj_v],
                  outputs=[self._adj_next, self._mean_adj])
        wp.launch(self._provot_springs, dim, device=dev, inputs=[nw, nh, self._rest, m.pinned, rec.x2, self._mean_adj],
                  outputs=[self._adj_next])
        next_adj = self._adj_next
        if rec.lists is not None:
            wp.launch(self._push_adjoint, dim, device=dev,
                      inputs=[self.n, m.pinned, m.colliders, mat.plane_friction, mat.sphere_friction, self._thickness,
                              self._inv_substeps, lists.pairs, lists.found, src.x, rec.x1, self._adj_next,
                              self._adj_v],
                      outputs=[self._adj_pushed, self._push_adj, self._adj_x, self._grads])
            next_adj = self._adj_pushed
        wp.launch(self._verlet_adjoint, dim, device=dev,
                  inputs=[self.n, m.pinned, mat.damping, m.colliders, mat.plane_friction, mat.sphere_friction,
                          self._thickness, lists.pairs, lists.found, src.x, src.v, rec.x1, next_adj, self._push_adj,
                          self._adj_x, self._adj_v],
                  outputs=[self._displacement_adj, self._grads])
        wp.launch(self._springs, dim, device=dev,
                  inputs=[nw, nh, self._rest, self._dt, mat.ks, mat.mass, src.x, self._displacement_adj],
                  outputs=[self._adj_x, self._grads])
