"""The cloth solver: a scene's step assembled once as a list of named kernel launches.

A step is ``verlet`` (gravity + springs + Verlet), then, only where the scene has them, ``self_collision``,
``plane`` and ``sphere``, and always ``provot`` last. Each stage reads the previous stage's ``(x, v)`` and writes
new arrays; ``v`` is the displacement of this step (``x - x_last``), see kernels/integrate.py for why.

Several copies of one cloth with different materials (``ks``, ``damping``, ``density``, friction) can run in the
same launches: material arrays have one entry per copy and the state holds ``copies * N`` masses.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from .kernels.accumulate import apply_mean_kernel
from .kernels.collide import plane_kernel, sphere_kernel
from .kernels.integrate import rest_lengths_type, spring_force_kernel, verlet_update_kernel
from .kernels.launch import CachedLaunch, PlainLaunch
from .kernels.provot import provot_scatter_kernel
from .kernels.stencil import vector_type

from .model import ClothGrid, build_grid, surface_offset
from .scene import Scene
from .grid_passes import GridPasses
from .self_collision import make_self_collision_stage

__all__ = ["Material", "State", "Solver", "PRECISIONS"]

PRECISIONS = {"float32": wp.float32, "float64": wp.float64}


@dataclass
class State:
    """Per-step state of all copies.

    Attributes:
        x: (copies * N,) vec3 positions, scene units.
        v: (copies * N,) vec3 displacement over the last step (``x - x_last``), scene units.
    """

    x: wp.array
    v: wp.array


@dataclass
class Material:
    """Per-copy material, each a (copies,) array that the tape can differentiate.

    Attributes:
        ks: N per unit length (bending springs use 0.2 * ks).
        damping: fraction of the displacement removed per step (the scene's percent / 100).
        mass: kg per point.
        sphere_friction, plane_friction: in [0, 1].
    """

    ks: wp.array
    damping: wp.array
    mass: wp.array
    sphere_friction: wp.array
    plane_friction: wp.array


class Solver:
    """Builds the launches of one step for a scene and runs them on given states.

    Args:
        scene: the scene (its cloth topology, colliders and settings; material values are the defaults of
            :meth:`material`).
        device: Warp device name.
        precision: ``"float32"`` or ``"float64"``.
        copies: number of cloth copies simulated together.
        differentiable: build stages whose launches the tape can differentiate (the self-collision neighbour
            search then runs outside the differentiated path, over listed candidate pairs).
        grid_passes: step in two fused gather passes (kernels/grid_step.py) instead of one kernel per stage.
            ``None`` (the default): on CUDA when not differentiable, where it moves less than half the bytes.
    """

    def __init__(
        self,
        scene: Scene,
        device: str = "cpu",
        precision: str = "float32",
        copies: int = 1,
        differentiable: bool = False,
        grid_passes: bool | None = None,
    ):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        if copies < 1:
            raise ValueError(f"copies must be >= 1, got {copies}")
        self.scene = scene
        self.device = wp.get_device(device)
        self.precision = precision
        self.dtype = PRECISIONS[precision]
        self.vec3 = vector_type(self.dtype)
        self.copies = copies
        self.differentiable = differentiable
        self.grid_passes = (self.device.is_cuda and not differentiable) if grid_passes is None else grid_passes
        if self.grid_passes and differentiable:
            raise ValueError("grid_passes=True is a forward-only solver; the differentiable one runs stage by stage")
        self.grid: ClothGrid = build_grid(scene)
        self.num_points = self.grid.num_points
        c = scene.cloth
        s = scene.simulation
        self.dt = s.dt
        with wp.ScopedDevice(self.device):
            self.rest_length = wp.array(self.grid.rest_length, dtype=self.dtype)
            self.pinned = wp.array(self.grid.pinned.astype(np.int32), dtype=wp.int32)
            self.gravity = self.vec3(*s.gravity)
        self._stages = self._build_stages(c.enable_structural, c.enable_shearing, c.enable_bending)

    # --- set-up -----------------------------------------------------------------------------------------------

    @property
    def stage_names(self) -> list[str]:
        """The launches of one step, in order (what this scene pays for)."""
        return [name for name, _ in self._stages]

    def material(
        self,
        ks: Sequence[float] | float | None = None,
        damping: Sequence[float] | float | None = None,
        mass: Sequence[float] | float | None = None,
        sphere_friction: Sequence[float] | float | None = None,
        plane_friction: Sequence[float] | float | None = None,
        requires_grad: bool = False,
    ) -> Material:
        """Per-copy material arrays; values left out are the scene's.

        ``damping`` is the fraction removed per substep (see ``SimulationSettings.step_damping`` for the scene's).
        """
        c = self.scene.cloth
        defaults = {
            "ks": c.ks,
            "damping": self.scene.simulation.step_damping(c.damping),
            "mass": c.mass_per_point,
            "sphere_friction": self.scene.sphere.friction if self.scene.sphere else 0.0,
            "plane_friction": self.scene.plane.friction if self.scene.plane else 0.0,
        }
        given = {"ks": ks, "damping": damping, "mass": mass, "sphere_friction": sphere_friction,
                 "plane_friction": plane_friction}
        arrays = {}
        for name, value in given.items():
            values = np.broadcast_to(np.asarray(defaults[name] if value is None else value, dtype=np.float64),
                                     (self.copies,))
            arrays[name] = wp.array(values, dtype=self.dtype, device=self.device, requires_grad=requires_grad)
        return Material(**arrays)

    def initial_state(self, requires_grad: bool = False) -> State:
        x0 = np.tile(self.grid.rest_positions, (self.copies, 1))
        return State(
            x=wp.array(x0, dtype=self.vec3, device=self.device, requires_grad=requires_grad),
            v=wp.zeros(len(x0), dtype=self.vec3, device=self.device, requires_grad=requires_grad),
        )

    def new_state(self, requires_grad: bool = False) -> State:
        n = self.copies * self.num_points
        return State(
            x=wp.empty(n, dtype=self.vec3, device=self.device, requires_grad=requires_grad),
            v=wp.empty(n, dtype=self.vec3, device=self.device, requires_grad=requires_grad),
        )

    def collider_arguments(self) -> tuple[tuple, tuple]:
        """``(plane_point, plane_normal, plane_offset)`` and ``(sphere_origin, sphere_radius)`` as the fused kernels
        take them; zeros for a collider the scene does not have (the kernels then never read them)."""
        s, vec3, dt = self.scene, self.vec3, self.dtype
        zero = vec3(0.0, 0.0, 0.0)
        plane = ((vec3(*s.plane.point), vec3(*s.plane.normal), dt(surface_offset(self.dt))) if s.plane is not None
                 else (zero, zero, dt(0.0)))
        sphere = (vec3(*s.sphere.origin), dt(s.sphere.radius)) if s.sphere is not None else (zero, dt(0.0))
        return plane, sphere

    @property
    def steps_in_place(self) -> bool:
        """Whether :meth:`step` can write its result over its input without a copy: the last stage reads only the
        scratch, or the step is the fused two passes (warpcloth/grid_passes.py), which keep what they share to
        themselves. A one-launch step cannot (its threads read their neighbours' input); callers that alternate two
        states avoid the copy."""
        return len(self._stages) > 1 or self._one_stage_in_place

    def scratch(self, requires_grad: bool = False) -> list[State]:
        """Intermediate states between the stages of one step (one fewer than the stages; one for a one-launch
        step that cannot step in place, to step through: see :meth:`step`)."""
        count = len(self._stages) - 1 if self.steps_in_place else 1
        return [self.new_state(requires_grad) for _ in range(count)]

    def _build_stages(self, structural: bool, shearing: bool, bending: bool) -> list[tuple[str, Callable]]:
        g, s, dt, n = self.grid, self.scene, self.dtype, self.num_points
        dim = self.copies * n
        dev = self.device
        stages: list[tuple[str, Callable]] = []
        # The CPU forward solver evaluates each spring once (atomics are cheap and ordered on one CPU thread) and
        # replays recorded launches; CUDA and the tape get the gather kernels (kernels/grid_step.py) through plain
        # launches.
        scatter = dev.is_cpu and not self.differentiable and not self.grid_passes
        launcher = CachedLaunch if scatter else PlainLaunch
        dt_step = dt(self.dt)

        batched = self.copies > 1
        self._one_stage_in_place = False
        # Two fused passes: the colliders join the Verlet pass unless the self-collision comes between them.
        collide_in_verlet = self.grid_passes and not s.self_collision_active
        if not scatter:
            grid = GridPasses(self, structural, shearing, bending, collide_in_verlet)
            if grid.one_pass:  # the whole step in one launch (kernels/grid_step.py)
                return [(grid.step_name, grid.run_step)]
            if grid.fused:  # both passes as one stage, v corrected in place
                self._one_stage_in_place = True
                return [(grid.step_name, grid.run_passes)]
            stages.append((grid.verlet_name, grid.run_verlet))
        else:
            spring_forces = launcher(spring_force_kernel(dt, structural, shearing, bending), self.copies * g.nh, dev)
            has_pins = bool(g.pinned.any())
            integrate = launcher(verlet_update_kernel(dt, batched, has_pins), dim, dev)
            force = wp.empty(dim, dtype=self.vec3, device=dev)  # written whole by each launch
            # The six rest lengths of each mass as one vector, as the row kernels read them.
            rest_rows = wp.array(np.ascontiguousarray(g.rest_length.T), dtype=rest_lengths_type(dt), device=dev)

            def run_verlet(mat: Material, last: State, src: State, dst: State) -> None:
                spring_forces(g.nw, g.nh, rest_rows, mat.ks, src.x, force)
                integrate(n, self.pinned, mat.damping, mat.mass, self.gravity, dt_step, force, src.x, src.v,
                          dst.x, dst.v)

            stages.append(("verlet", run_verlet))

        # The CPU forward solver resolves the colliders in the self-collision's pass, which comes just before them.
        collide_in_self_collision = scatter and s.self_collision_active
        if s.self_collision_active:
            name = "+".join(["self_collision"] + [k for k in ("plane", "sphere")
                                                  if collide_in_self_collision and getattr(s, k) is not None])
            stages.append((name, make_self_collision_stage(self, differentiable=self.differentiable,
                                                           collide=collide_in_self_collision)))

        # CS184 order: the plane before the sphere where a scene has both.
        (point, normal, offset), (origin, radius) = self.collider_arguments()
        if s.plane is not None and not (collide_in_verlet or collide_in_self_collision):
            collide_plane = launcher(plane_kernel(dt, batched or not scatter), dim, dev)

            def run_plane(mat: Material, last: State, src: State, dst: State) -> None:
                collide_plane(n, self.pinned, point, normal, offset, mat.plane_friction, last.x, src.x, src.v, dst.x, dst.v)

            stages.append(("plane", run_plane))

        if s.sphere is not None and not (collide_in_verlet or collide_in_self_collision):
            collide_sphere = launcher(sphere_kernel(dt, batched or not scatter), dim, dev)

            def run_sphere(mat: Material, last: State, src: State, dst: State) -> None:
                collide_sphere(n, self.pinned, origin, radius, mat.sphere_friction, last.x, src.x, src.v, dst.x,
                               dst.v)

            stages.append(("sphere", run_sphere))

        if not scatter:
            run_provot = grid.run_provot
        else:
            corrections = launcher(provot_scatter_kernel(dt, bool(g.pinned.any())), self.copies * g.nh, dev)
            apply_mean = launcher(apply_mean_kernel(dt), dim, dev)
            acc = wp.empty(dim, dtype=wp.types.vector(4, dt), device=dev)  # written whole by each launch
            one = dt(1.0)

            def run_provot(mat: Material, last: State, src: State, dst: State) -> None:
                corrections(g.nw, g.nh, rest_rows, self.pinned, src.x, acc)
                apply_mean(one, acc, src.x, src.v, dst.x, dst.v)

        stages.append(("provot", run_provot))
        return stages

    # --- stepping ---------------------------------------------------------------------------------------------

    def step(self, material: Material, state_in: State, state_out: State, scratch: list[State]) -> None:
        """One substep from ``state_in`` to ``state_out`` through the ``scratch`` intermediates.

        ``state_out`` may be ``state_in`` (without :attr:`steps_in_place`, the step writes the scratch and copies
        it back); a differentiable rollout passes fresh ``state_out`` and ``scratch`` arrays each step so the tape
        keeps every intermediate.
        """
        if not self.steps_in_place:
            run = self._stages[0][1]
            if state_out is not state_in:
                run(material, state_in, state_in, state_out)
                return
            run(material, state_in, state_in, scratch[0])
            wp.copy(state_out.x, scratch[0].x)
            wp.copy(state_out.v, scratch[0].v)
            return
        chain = [state_in, *scratch[:len(self._stages) - 1], state_out]
        for k, (_, run) in enumerate(self._stages):
            run(material, state_in, chain[k], chain[k + 1])

    def run_stage(self, name: str, material: Material, last: State, src: State, dst: State) -> None:
        """Launches one named stage alone (for tests and the per-stage benchmark)."""
        for stage_name, run in self._stages:
            if stage_name == name:
                run(material, last, src, dst)
                return
        raise KeyError(f"this scene's step has no stage {name!r}; it has {self.stage_names}")
