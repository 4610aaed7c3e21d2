"""Taped rollouts of a scene: the loss against a target and its gradient w.r.t. the material, with checkpointing.

A rollout of ``T`` substeps is cut into segments of ``K`` substeps. A forward pass without the tape stores the
state at the start of every segment (a checkpoint); then, from the last segment to the first, each segment is
replayed from its checkpoint on a tape (every stage writing its own arrays, so the tape holds every intermediate),
the adjoint of its end state is seeded with what the later segments sent back, and the tape runs backward. Memory
is ``T / K`` checkpoints plus one taped segment of ``K`` substeps; ``K = ceil(sqrt(T))`` makes both ``sqrt(T)``.
The price is one extra forward pass. A rollout that fits the memory budget in one segment skips it.

Truncated backpropagation (``truncate``) uses the same segments but sends no adjoint from one to the one before,
so it needs no checkpoints: the segments run in order, each taped, differentiated and released before the next.

Everything here is in the solver's terms: material fields (``ks``, ``damping`` as a fraction per substep, ``mass``
per point, frictions), one value per copy. warpcloth/diff/grad.py maps scene parameters onto them.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ..cloth_mesh import ClothMesh
from ..kernels.diff_loss import squared_distance_kernel
from ..scene import Scene
from ..sequential import record_bytes
from ..solver import Solver, State
from ..stability import DivergenceError, check_precision
from .loss import Target
from .segment_graph import SegmentGraphs
from .self_collision_pairs import PairStage
from .substep_adjoint import SubstepAdjoint

__all__ = ["MATERIAL_FIELDS", "Evaluation", "Rollout"]

MATERIAL_FIELDS = ("ks", "damping", "mass", "sphere_friction", "plane_friction")
DEFAULT_MEMORY_BUDGET = 2 * 1024**3  # bytes a taped rollout may use before "auto" checkpoints it


def warn_hand_on_cuda(device) -> None:
    """Warns where the hand-written adjoint is asked for on a CUDA device: its gradients there agreed with the tape's
    on a 256 x 256 cloth and not on a 1024 x 1024 one (docs/gradients.md, "On CUDA"), and a wrong gradient is
    otherwise silent."""
    if device.is_cuda:
        warnings.warn(f"adjoint='hand' on {device}: the hand-written adjoint's CUDA passes have given wrong "
                      "gradients on a 1024 x 1024 cloth (they agree with the tape at 256 x 256); check them against "
                      "adjoint='tape', CUDA's default, before trusting them (docs/gradients.md, 'On CUDA')",
                      RuntimeWarning, stacklevel=3)


class _PairsOverflow(Exception):
    pass


@dataclass
class Evaluation:
    """Loss and gradient of one rollout (one entry per copy).

    Attributes:
        loss: (copies,) mean squared distance to the target, scene units squared.
        grad: material field -> (copies,) d loss / d field (empty without gradient).
        steps: substeps simulated.
        segment: substeps per taped segment (``steps`` when not checkpointed).
        forward_s: seconds of the checkpoint pass (0 when not checkpointed).
        taped_s: seconds replaying segments on the tape.
        backward_s: seconds in the backward passes.
    """

    loss: np.ndarray
    grad: dict[str, np.ndarray] = field(default_factory=dict)
    steps: int = 0
    segment: int = 0
    forward_s: float = 0.0
    taped_s: float = 0.0
    backward_s: float = 0.0


class Rollout:
    """Loss and gradient of rollouts of one scene, reusing its taped buffers from call to call.

    Args:
        scene: the scene; its topology, colliders and settings are fixed, the material is given per call.
        device: Warp device name.
        precision: ``"float32"`` or ``"float64"``.
        copies: cloths simulated together, each with its own material (one loss and gradient each).
        checkpoint: substeps per taped segment; ``"auto"`` tapes the whole rollout when it fits
            ``memory_budget`` and uses ``ceil(sqrt(steps))`` otherwise; ``"sqrt"`` always uses the latter;
            ``None`` or ``0`` never checkpoints.
        memory_budget: bytes of taped state ``"auto"`` allows before checkpointing.
        truncate: if given, differentiate each loss term through at most this many substeps back (truncated
            backpropagation: segments of ``truncate`` substeps that send no adjoint to the segment before). The
            gradient is then an approximation, but a bounded one where the exact derivative of a long rollout
            grows without bound (repeated contact with the plane, see warpcloth/diff/check.py).
        mesh: differentiate this mesh cloth (:class:`~warpcloth.cloth_mesh.ClothMesh`) in place of the scene's grid
            (see :class:`~warpcloth.solver.Solver`).
        graph: on CUDA, replay each segment's taped forward and backward (and the checkpoint and forward-only
            passes) as CUDA graphs from its third evaluation on (warpcloth/diff/segment_graph.py); ``None``: on
            CUDA wherever the scene has no self-collision, whose pair lists are checked on the host. The
            hand-written adjoint's passes replay graphs of their own (warpcloth/diff/substep_adjoint.py) unless
            ``graph`` is False.
        adjoint: how the gradient is computed: ``"hand"``, the forward solver's kernels forward and hand-written
            adjoints backward (warpcloth/diff/substep_adjoint.py: a grid cloth with Provot's mean); ``"tape"``,
            the differentiable solver on ``wp.Tape`` with Warp's generated adjoints; ``"auto"`` (default): the
            former where it covers the scene, on the CPU; on CUDA the tape, whose gradients have been measured
            equal to the CPU's on a GPU. ``"hand"`` chooses the hand-written passes on CUDA too, with a
            ``RuntimeWarning``: there they have agreed with the tape on a 256 x 256 cloth and not on a 1024 x 1024
            one (docs/gradients.md).

    Raises:
        PrecisionError: float32 cannot represent the scene's motion at its substep count.
    """

    def __init__(
        self,
        scene: Scene,
        device: str = "cpu",
        precision: str = "float32",
        copies: int = 1,
        checkpoint: int | str | None = "auto",
        memory_budget: int = DEFAULT_MEMORY_BUDGET,
        truncate: int | None = None,
        mesh: ClothMesh | None = None,
        graph: bool | None = None,
        adjoint: str = "auto",
    ):
        wp.init()
        if adjoint not in ("auto", "hand", "tape"):
            raise ValueError(f"adjoint must be 'auto', 'hand' or 'tape', got {adjoint!r}")
        if truncate is not None and truncate < 1:
            raise ValueError(f"truncate must be >= 1 substeps or None, got {truncate}")
        self.truncate = truncate
        if not (checkpoint in (None, "auto", "sqrt") or (isinstance(checkpoint, int) and checkpoint >= 0)):
            raise ValueError(f"checkpoint must be 'auto', 'sqrt', None or a number of substeps, got {checkpoint!r}")
        self.scene = scene
        self.solver = Solver(scene, device=device, precision=precision, copies=copies, differentiable=True, mesh=mesh)
        check_precision(scene, precision, self.solver.cloth.rest_positions)
        self.device = self.solver.device
        self.copies = copies
        self.checkpoint = checkpoint
        self.memory_budget = memory_budget
        # The PairStage, where the scene has self-collision (CS184's sequential stage lists no pairs).
        self.pairs = self.solver.self_collision if isinstance(self.solver.self_collision, PairStage) else None
        self._hand = None  # the hand-written adjoint's passes, where they run
        hand = adjoint == "hand" or (adjoint == "auto" and self.solver.device.is_cpu
                                     and SubstepAdjoint.covers(self.solver))
        if hand:
            warn_hand_on_cuda(self.solver.device)  # "auto" takes the hand-written passes on the CPU alone
            self._hand = SubstepAdjoint(self.solver, graph=graph is not False)
            self.pairs = self._hand.pairs
        self.material = self.solver.material(requires_grad=True)
        self._initial = self.solver.initial_state()
        self._loss_kernel = squared_distance_kernel(self.solver.dtype)
        with wp.ScopedDevice(self.device):
            self._segment_loss = wp.zeros(copies, dtype=wp.float64, requires_grad=True)
            self._seed = wp.ones(copies, dtype=wp.float64)
        self._tape = wp.Tape()
        self._chain: list[State] = []  # taped states of one segment, with gradients
        self._scratch: list[list[State]] = []  # the intermediates of each taped substep
        self._checkpoints: list[State] = []
        self._adjoint = self.solver.new_state()  # adjoint of a segment's start, sent to the segment before it
        self._state = self.solver.new_state()  # the forward pass steps this one in place
        self._target_cache: tuple[Target | None, dict[int, wp.array]] = (None, {})
        if graph and self.pairs is not None and self._hand is None:
            raise ValueError(f"{scene.source}: graph=True: the self-collision's pair lists are checked on the host "
                             "between substeps, which a CUDA graph cannot do; use graph=None or False")
        # The hand-written passes replay graphs of their own.
        taped_graphs = self._hand is None and (self.pairs is None if graph is None else graph)
        self.graphs = SegmentGraphs(self.device, taped_graphs)

    # --- memory -----------------------------------------------------------------------------------------------

    def bytes_per_step(self) -> int:
        """Device bytes one taped substep holds: every stage's output (x, v and their gradients), pair lists and the
        sequential stages' records."""
        if self._hand is not None:
            return self._hand.bytes_per_step()
        dim = self.copies * self.solver.num_points
        state = 2 * dim * 3 * np.dtype(np.float32 if self.solver.precision == "float32" else np.float64).itemsize
        total = len(self.solver.passes) * 2 * state + record_bytes(self.solver.model)
        if self.pairs is not None:
            total += dim * (self.pairs.max_pairs + 1) * 4
        return total

    def memory_estimate(self, steps: int) -> int:
        """Device bytes a rollout of ``steps`` substeps with gradient holds: one taped segment and the checkpoints."""
        seg = self.segment_length(steps)
        checkpoints = math.ceil(steps / seg) if seg < steps else 0
        state = 2 * self.copies * self.solver.num_points * 3 * (4 if self.solver.precision == "float32" else 8)
        return seg * self.bytes_per_step() + checkpoints * state

    def segment_length(self, steps: int) -> int:
        """Substeps per taped segment for a rollout of ``steps`` substeps."""
        if steps <= 0:
            return max(steps, 1)
        if self.truncate is not None:
            return min(self.truncate, steps)
        c = self.checkpoint
        if c is None or c == 0:
            return steps
        if c == "sqrt" or (c == "auto" and steps * self.bytes_per_step() > self.memory_budget):
            return math.ceil(math.sqrt(steps))
        if c == "auto":
            return steps
        return min(int(c), steps)

    # --- evaluation -------------------------------------------------------------------------------------------

    def set_material(self, values: dict[str, float | np.ndarray]) -> None:
        """Sets material fields (a value or one per copy); fields left out keep their values."""
        for name, value in values.items():
            if name not in MATERIAL_FIELDS:
                raise KeyError(f"unknown material field {name!r} (expected one of {MATERIAL_FIELDS})")
            array = np.broadcast_to(np.asarray(value, dtype=np.float64), (self.copies,))
            getattr(self.material, name).assign(array)

    def evaluate(self, values: dict[str, float | np.ndarray], target: Target, frames: int,
                 grad: bool = True) -> Evaluation:
        """Loss over ``frames`` frames against ``target`` and, with ``grad``, its gradient w.r.t. every field.

        Raises:
            DivergenceError: the rollout became non-finite.
        """
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        if not target.frames(frames):
            raise ValueError(f"{target.source}: no target frame in 1..{frames}")
        self.set_material(values)
        for _ in range(8):
            try:
                return self._evaluate(target, frames, grad)
            except _PairsOverflow:
                self._tape.reset()
                self.pairs.grow()  # more neighbours than listed: longer lists, and run again
        raise RuntimeError("self-collision pair lists kept overflowing")

    def trajectory(self, values: dict[str, float | np.ndarray], frames: int) -> np.ndarray:
        """Positions after each of ``frames`` frames, without the tape.

        Returns:
            (frames + 1, copies * N, 3) float64 (frame 0 the initial state).
        """
        self.set_material(values)
        steps = self.scene.simulation.simulation_steps
        out = np.empty((frames + 1, self.copies * self.solver.num_points, 3))
        self._copy(self._state, self._initial)
        out[0] = self._state.x.numpy()
        for f in range(1, frames + 1):
            self._advance(self._state, steps)
            out[f] = self._state.x.numpy()
        return out

    def _evaluate(self, target: Target, frames: int, grad: bool) -> Evaluation:
        solver, tape = self.solver, self._tape
        steps_per_frame = self.scene.simulation.simulation_steps
        total = frames * steps_per_frame
        counted = target.frames(frames)
        loss_at = {f * steps_per_frame: self._target_array(target, f) for f in counted}
        weight = 1.0 / (len(counted) * solver.num_points)
        seg = self.segment_length(total)
        starts = list(range(0, total, seg))
        self._ensure_chain(min(seg, total))
        out = Evaluation(loss=np.zeros(self.copies), steps=total, segment=seg)
        if self.pairs is not None:
            self.pairs.reset_count()
        if not grad:
            return self._forward_loss(out, loss_at, weight)
        out.grad = {name: np.zeros(self.copies) for name in MATERIAL_FIELDS}

        truncated = self.truncate is not None
        if len(starts) > 1 and not truncated:  # checkpoint pass
            t = time.perf_counter()
            while len(self._checkpoints) < len(starts):
                self._checkpoints.append(solver.new_state())
            state = self._state

            def checkpoints() -> None:
                self._copy(state, self._initial)
                for k in range(len(starts)):
                    self._copy(self._checkpoints[k], state)
                    if k + 1 < len(starts):
                        self._advance(state, seg)

            self.graphs.run(("checkpoints", total, seg), checkpoints)
            self._check(state, starts[-1])
            out.forward_s = time.perf_counter() - t

        chain = self._chain if self._hand is None else self._hand.chain
        # Truncated segments send no adjoint back, so they run in order, each from the end of the one before.
        for k in range(len(starts)) if truncated else reversed(range(len(starts))):
            start, stop = starts[k], min(total, starts[k] + seg)
            length = stop - start
            source = self._initial if k == 0 or len(starts) == 1 else self._state if truncated else self._checkpoints[k]

            def taped_forward(k=k, start=start, length=length, source=source) -> None:
                if self.graphs.enabled:  # a replay clears what the last one left (tape.reset() runs outside it)
                    tape.zero()
                self._copy(chain[0], source)
                self._segment_loss.zero_()
                with tape:
                    for i in range(length):
                        solver.step(self.material, chain[i], chain[i + 1], self._scratch[i])
                        frame_target = loss_at.get(start + i + 1)
                        if frame_target is not None:
                            wp.launch(self._loss_kernel, len(chain[i + 1].x), device=self.device,
                                      inputs=[weight, frame_target, chain[i + 1].x], outputs=[self._segment_loss])

            def backward(k=k, length=length) -> None:
                if k + 1 < len(starts) and not truncated:  # what the later segments send back
                    chain[length].x.grad.assign(self._adjoint.x)
                    chain[length].v.grad.assign(self._adjoint.v)
                tape.backward(grads={self._segment_loss: self._seed})
                if k > 0 and not truncated:
                    wp.copy(self._adjoint.x, chain[0].x.grad)
                    wp.copy(self._adjoint.v, chain[0].v.grad)

            t = time.perf_counter()
            if self._hand is not None:
                targets = [loss_at.get(start + i + 1) for i in range(length)]
                self._segment_loss.zero_()
                self._hand.forward(self.material, source, length, targets, weight, self._segment_loss)
                if self.pairs is not None and self.pairs.overflowed:
                    raise _PairsOverflow()
                out.taped_s += time.perf_counter() - t
                t = time.perf_counter()
                self._hand.backward(self.material, length, targets, weight, carry=k + 1 < len(starts) and not truncated)
            elif self.graphs.enabled:  # forward and backward as one graph: their time is counted as taped
                self.graphs.run(("segment", total, seg, k), lambda f=taped_forward, b=backward: (f(), b()))
            else:
                taped_forward()
                if self.pairs is not None and self.pairs.overflowed:
                    raise _PairsOverflow()
                out.taped_s += time.perf_counter() - t
                t = time.perf_counter()
                backward()
            if len(starts) == 1 or truncated:
                self._check(chain[length], stop)
            if truncated:
                self._copy(self._state, chain[length])
            out.loss += self._segment_loss.numpy()
            for name in MATERIAL_FIELDS:
                out.grad[name] += getattr(self.material, name).grad.numpy()
            if self.graphs.enabled:
                out.taped_s += time.perf_counter() - t
            else:
                out.backward_s += time.perf_counter() - t
            tape.reset()
        if not np.isfinite(out.loss).all():
            raise DivergenceError(f"{self.scene.source}: the loss is not finite", frames)
        return out

    def _forward_loss(self, out: Evaluation, loss_at: dict[int, wp.array], weight: float) -> Evaluation:
        # No gradient wanted: one pass in place, without the tape.
        t = time.perf_counter()
        state = self._state

        def forward() -> None:
            self._copy(state, self._initial)
            self._segment_loss.zero_()
            self._advance(state, out.steps, loss_at, weight)

        self.graphs.run(("forward", out.steps), forward)
        self._check(state, out.steps)
        out.loss = self._segment_loss.numpy().copy()
        out.segment = 0
        out.forward_s = time.perf_counter() - t
        return out

    # --- helpers ----------------------------------------------------------------------------------------------

    def _advance(self, state: State, count: int, loss_at: dict[int, wp.array] | None = None,
                 weight: float = 0.0) -> None:
        """``count`` substeps of ``state`` in place, without the tape; the loss against ``loss_at`` (substeps from
        this state -> target positions) is added to the segment's."""
        targets = [loss_at.get(i + 1) if loss_at else None for i in range(count)]
        if self._hand is not None:
            self._hand.advance(self.material, state, count, targets, weight, self._segment_loss)
            return
        for target in targets:
            self.solver.step(self.material, state, state)
            if target is not None:
                wp.launch(self._loss_kernel, len(state.x), device=self.device, inputs=[weight, target, state.x],
                          outputs=[self._segment_loss])

    def _ensure_chain(self, length: int) -> None:
        if self._hand is not None:
            self._hand.ensure(length)
            return
        while len(self._chain) < length + 1:
            self._chain.append(self.solver.new_state(requires_grad=True))
        while len(self._scratch) < length:
            self._scratch.append(self.solver.new_intermediates(requires_grad=True))

    def _target_array(self, target: Target, frame: int) -> wp.array:
        cached, arrays = self._target_cache
        if cached is not target:
            arrays = {}
            self._target_cache = (target, arrays)
            self.graphs.clear()  # they read the old target's frames
            if self._hand is not None:
                self._hand.clear_graphs()
        if frame not in arrays:
            arrays[frame] = wp.array(target.positions[frame], dtype=self.solver.vec3, device=self.device)
        return arrays[frame]

    def _check(self, state: State, step: int) -> None:
        if self.pairs is not None and self.pairs.overflowed:
            raise _PairsOverflow()
        if not np.isfinite(state.x.numpy()).all():
            frame = step // self.scene.simulation.simulation_steps
            raise DivergenceError(
                f"{self.scene.source}: the rollout diverged (non-finite positions) by frame {frame} (substep "
                f"{step}); the material may be beyond the explicit stability limit (see warpcloth.stable_timestep)",
                frame)

    @staticmethod
    def _copy(dst: State, src: State) -> None:
        wp.copy(dst.x, src.x)
        wp.copy(dst.v, src.v)
