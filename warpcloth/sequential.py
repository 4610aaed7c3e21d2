"""CS184's in-place stages, for scenes with ``"simulation": {"provot": "sequential"}``: self-collision and Provot.

:class:`SequentialSelfCollision` and :class:`SequentialProvot` are the stages' ``run(material, last, src, dst)`` in
every solver (kernels/self_collision_sequential.py and kernels/provot_sequential.py hold the kernels and derive
their adjoints). Forward, each is one launch over the cloth copies. Under a ``wp.Tape`` (a differentiable
solver's rollout) the launch goes off the tape and writes a record of what its adjoint needs, and the tape gets a
function that runs the hand-written adjoint from that record in its backward pass: a generated adjoint of an
in-place walk would be wrong. Each output state gets its own record, kept as long as the output array lives (as the
self-collision pairs are kept, warpcloth/diff/self_collision_pairs.py), so a rollout that reuses its taped buffers
reuses the records too.

``src`` and ``dst`` must be different states: the solver's chain of passes always gives different ones.
"""

from __future__ import annotations

import weakref

import numpy as np
import warp as wp

from .kernels.integrate import rest_lengths_type
from .kernels.launch import CachedLaunch, PlainLaunch
from .kernels.provot_sequential import DIRECTIONS, provot_sequential_adjoint_kernel, provot_sequential_kernel
from .kernels.self_collision_sequential import (
    NEAR_CAPACITY,
    self_collision_sequential_adjoint_kernel,
    self_collision_sequential_kernel,
)

__all__ = ["SequentialProvot", "SequentialSelfCollision", "record_bytes"]

# The spatial map's buckets: a power of two, at least one per this many masses. A box holds about nine masses of a
# flat cloth (three grid cells across), so chains still hold about one box each, and the table is cheap to clear.
MASSES_PER_BUCKET = 2


def _active_tape() -> wp.Tape | None:
    # Warp 1.20 has no public accessor for the tape being recorded; Warp's own sparse module reads this attribute
    # to record custom adjoints in the same way.
    return wp._src.context.runtime.tape


class _TapedStage:
    """What both stages share: a forward launch, and under a tape a recording launch and its adjoint.

    A subclass gives the arguments its kernels take beyond the states: ``_forward_model(material, last)`` (before the
    input state) and ``_forward_outputs(record)`` (after the output state; ``record`` None for the untaped launch),
    ``_adjoint_model()`` and ``_adjoint_inputs(record, src, dst)`` (before the output state's adjoints), and
    ``_record()``, new arrays for one step's record.
    """

    def __init__(self, model, forward, recording, adjoint, differentiable: bool):
        self._model = model
        self._device = model.device
        self._copies = model.copies
        # Replayed from a recorded command on the CPU, where packing a launch's arguments costs about as much as a
        # small kernel; CUDA's passes launch plainly (kernels/launch.py).
        self._forward = (CachedLaunch if model.device.is_cpu else PlainLaunch)(forward, model.copies, model.device)
        self._differentiable = differentiable
        if differentiable:
            self._recording = recording
            self._adjoint = adjoint
            self._work = wp.empty(model.copies * model.num_points, dtype=model.vec3, device=model.device)
            self._records: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # dst.x -> record

    def __call__(self, material, last, src, dst) -> None:
        tape = _active_tape() if self._differentiable else None
        if tape is None or not all(a.requires_grad for a in (src.x, src.v, dst.x, dst.v)):
            self._forward(*self._forward_model(material, last), src.x, src.v, dst.x, dst.v,
                          *self._forward_outputs(None))
            return
        record = self._records.get(dst.x)
        if record is None:
            record = self._records[dst.x] = self._record()
        # Off the tape: a launch on it would be replayed through its generated adjoint.
        wp.launch(self._recording, self._copies, device=self._device, record_tape=False,
                  inputs=[*self._forward_model(material, last), src.x, src.v],
                  outputs=[dst.x, dst.v, *self._forward_outputs(record)])

        def backward() -> None:
            wp.launch(self._adjoint, self._copies, device=self._device, record_tape=False,
                      inputs=[*self._adjoint_model(), *self._adjoint_inputs(record, src, dst), dst.x.grad,
                              dst.v.grad, self._work],
                      outputs=[src.x.grad, src.v.grad])

        tape.record_func(backward, [src.x, src.v, dst.x, dst.v])


class SequentialProvot(_TapedStage):
    """``run(material, last, src, dst)``: Provot's constraint spring by spring in CS184's order, in place
    (kernels/provot_sequential.py).

    Args:
        model: the solver's :class:`~warpcloth.solver.DeviceModel`.
        differentiable: put the hand-written adjoint on the tape when one is recording.
        colliders: resolve the scene's plane and sphere first, in the same walk (the forward solver: it spares
            their passes); the tape needs them as passes of their own, so not with ``differentiable``.
    """

    def __init__(self, model, *, differentiable: bool = False, colliders: bool = False):
        if colliders and differentiable:
            raise ValueError("the differentiable sequential Provot stage leaves the colliders to their own passes")
        dtype, has_pins, s = model.dtype, model.has_pins, model.scene
        fused = {"plane": colliders and s.plane is not None, "sphere": colliders and s.sphere is not None}
        super().__init__(model, provot_sequential_kernel(dtype, has_pins=has_pins, **fused),
                         provot_sequential_kernel(dtype, has_pins=has_pins, record=True),
                         provot_sequential_adjoint_kernel(dtype, has_pins=has_pins), differentiable)
        with wp.ScopedDevice(model.device):
            # The six rest lengths of each mass as one vector, as the walk reads them.
            self._rest = wp.array(np.ascontiguousarray(model.grid.rest_length.T), dtype=rest_lengths_type(dtype))
            self._no_record = wp.empty(1, dtype=model.vec3)

    def _adjoint_model(self) -> tuple:
        g = self._model.grid
        return g.nw, g.nh, self._rest, self._model.pinned

    def _forward_model(self, material, last) -> tuple:
        return (*self._adjoint_model(), self._model.colliders, material.plane_friction, material.sphere_friction,
                last.x)

    def _record(self) -> tuple:
        # Each spring's vector before its correction: a slot per mass and direction.
        return (wp.empty(self._copies * self._model.num_points * DIRECTIONS, dtype=self._model.vec3,
                         device=self._device),)

    def _forward_outputs(self, record) -> tuple:
        return (self._no_record,) if record is None else record

    def _adjoint_inputs(self, record, src, dst) -> tuple:
        return record


class SequentialSelfCollision(_TapedStage):
    """``run(material, last, src, dst)``: CS184's self-collision, its spatial map and in-place pushes
    (kernels/self_collision_sequential.py).

    Args:
        model: the solver's :class:`~warpcloth.solver.DeviceModel`.
        differentiable: put the hand-written adjoint on the tape when one is recording.
    """

    def __init__(self, model, *, differentiable: bool = False):
        dtype, has_pins = model.dtype, model.has_pins
        super().__init__(model, self_collision_sequential_kernel(dtype, has_pins=has_pins),
                         self_collision_sequential_kernel(dtype, has_pins=has_pins),
                         self_collision_sequential_adjoint_kernel(dtype, has_pins=has_pins), differentiable)
        c, s = model.scene.cloth, model.scene.simulation
        n = model.num_points
        self._table = _table_size(n)
        # CS184's box: 3 grid cells (its width / points, not / (points - 1)) across, as deep as the larger side.
        w, h = 3.0 * c.width / c.num_width_points, 3.0 * c.height / c.num_height_points
        self._box = model.vec3(w, h, max(w, h))
        self._reach, self._substeps = dtype(2.0 * c.thickness), dtype(float(s.simulation_steps))
        self._map = self._record()  # the map of an untaped step, rebuilt every step
        dim = model.copies * n
        self._near = (wp.empty(dim, dtype=int, device=model.device),
                      wp.empty(dim * NEAR_CAPACITY, dtype=int, device=model.device))

    def _adjoint_model(self) -> tuple:
        m = self._model
        return m.num_points, self._table, m.pinned, self._reach, self._substeps

    def _forward_model(self, material, last) -> tuple:
        return (*self._adjoint_model(), self._box)

    def _record(self) -> tuple:
        # The map (kernels/self_collision_sequential.py): each mass's box, the buckets' heads, the chains.
        dim, dev = self._copies * self._model.num_points, self._device
        return (wp.empty(dim, dtype=wp.vec3i, device=dev), wp.empty(self._copies * self._table, dtype=int, device=dev),
                wp.empty(dim, dtype=int, device=dev))

    def _forward_outputs(self, record) -> tuple:
        return (*(self._map if record is None else record), *self._near)

    def _adjoint_inputs(self, record, src, dst) -> tuple:
        return (*record, src.x, dst.x)


def record_bytes(model) -> int:
    """Device bytes the records of one taped step of ``model``'s sequential stages hold (0 in the mean mode)."""
    if model.scene.simulation.provot != "sequential":
        return 0
    n = model.copies * model.num_points
    total = n * DIRECTIONS * 3 * np.dtype(np.float32 if model.dtype == wp.float32 else np.float64).itemsize
    if model.scene.self_collision_active:
        # The map, int32: a box and a chain link per mass, a head per bucket.
        total += (n * (3 + 1) + model.copies * _table_size(model.num_points)) * 4
    return total


def _table_size(masses: int) -> int:
    """The spatial map's buckets a copy: a power of two, at least one per ``MASSES_PER_BUCKET`` masses."""
    return 1 << max(0, -(-masses // MASSES_PER_BUCKET) - 1).bit_length()
