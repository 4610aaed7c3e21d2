"""The cloth solver: a scene's step assembled once as a short list of named launches.

A step is the physics stages ``verlet`` (gravity + springs + Verlet), then, only where the scene has them,
``self_collision``, ``plane`` and ``sphere``, and always ``provot`` last (:attr:`Solver.stage_names`). How they are
launched depends on the device (:attr:`Solver.passes`): on the CPU one kernel per stage, each spring evaluated once
and scattered to both ends, the colliders resolved in the self-collision's pass where there is one; on CUDA two
gather passes over the grid stencil (warpcloth/grid_passes.py), fused into one where no self-collision comes
between; in the differentiable solver one gather launch per stage, so that the tape keeps every intermediate. Each
pass reads the previous pass's ``(x, v)`` and writes new arrays; ``v`` is the displacement of this step
(``x - x_last``), see kernels/integrate.py for why.

Several copies of one cloth with different materials (``ks``, ``damping``, ``density``, friction) can run in the
same launches: material arrays have one entry per copy and the state holds ``copies * N`` masses.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import warp as wp

from .cloth_mesh import ClothMesh
from .grid_passes import GridPasses
from .kernels.accumulate import apply_mean_kernel
from .kernels.collide import colliders_struct, plane_kernel, sphere_kernel
from .kernels.integrate import rest_lengths_type, spring_force_kernel, verlet_update_kernel
from .kernels.launch import CachedLaunch, PlainLaunch
from .kernels.provot import provot_scatter_kernel
from .kernels.stencil import vector_type
from .mesh_colliders import MeshColliders
from .mesh_model import build_cloth_mesh
from .mesh_passes import (
    MESH_SLICE,
    DeviceAdjacency,
    MeshAdjacency,
    MeshPasses,
    mass_weights,
    mesh_adjacency,
    upload_adjacency,
)
from .mesh_self_collision import make_mesh_self_collision_stage, resolves_colliders
from .model import ClothGrid, build_grid, surface_offset
from .options import SolverOptions
from .scene import MeshCloth, Scene, SceneError
from .self_collision import make_self_collision_stage
from .sequential import SequentialProvot, SequentialSelfCollision

__all__ = ["PRECISIONS", "DeviceModel", "Material", "Pass", "Solver", "State"]

PRECISIONS = {"float32": wp.float32, "float64": wp.float64}

Run = Callable[["Material", "State", "State", "State"], None]  # run(material, last, src, dst)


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
        mass: kg per point (of a mesh cloth: the mean vertex mass; ``DeviceModel.mass_weight`` gives each vertex
            its share).
        sphere_friction, plane_friction: in [0, 1].
    """

    ks: wp.array
    damping: wp.array
    mass: wp.array
    sphere_friction: wp.array
    plane_friction: wp.array


@dataclass(frozen=True)
class DeviceModel:
    """The static part of a simulation on its device: what every stage reads.

    Attributes:
        scene: the scene (topology, colliders, settings).
        grid: the cloth's grid model (NumPy, float64).
        device: the Warp device.
        dtype: ``wp.float32`` or ``wp.float64``; ``vec3`` its vector type.
        copies: cloth copies stepped together.
        rest_length: (6, N) dtype, scene units (see :class:`~warpcloth.model.ClothGrid`).
        pinned: (N,) int32, 1 for a pinned mass.
        has_pins: whether any mass is pinned (kernels read no pin flags otherwise).
        gravity: vec3, scene units per s^2.
        colliders: the collider geometry (kernels/collide.py ``colliders_struct``; zeros for a collider the scene
            lacks).
        mesh: the cloth as a mesh (:class:`~warpcloth.cloth_mesh.ClothMesh`) where the solver steps one, else None
            (``grid`` is then None).
        adjacency: the mesh's per-vertex springs (:class:`~warpcloth.mesh_passes.MeshAdjacency`, NumPy), and
            ``adjacency_arrays`` the same on the device (ranges, other ends, rest lengths in ``dtype``).
        mass_weight: (N,) dtype each vertex's mass over the mean (``Material.mass``), or None where all are equal.
        mesh_colliders: the scene's mesh colliders on the device (warpcloth/mesh_colliders.py), or None.
    """

    scene: Scene
    grid: ClothGrid | None
    device: wp.context.Device
    dtype: type
    vec3: type
    copies: int
    rest_length: wp.array
    pinned: wp.array
    has_pins: bool
    gravity: object
    colliders: object
    mesh: ClothMesh | None = None
    adjacency: MeshAdjacency | None = None
    adjacency_arrays: DeviceAdjacency | None = None
    mass_weight: wp.array | None = None
    mesh_colliders: MeshColliders | None = None

    @property
    def cloth(self) -> ClothGrid | ClothMesh:
        """The cloth's model: its mesh where the solver steps one, else its grid."""
        return self.mesh if self.mesh is not None else self.grid

    @property
    def num_points(self) -> int:
        return self.cloth.num_points


@dataclass(frozen=True)
class Pass:
    """One launch group of a step: the physics stages it does, in order, and ``run(material, last, src, dst)``."""

    stages: tuple[str, ...]
    run: Run


def _device_model(scene: Scene, device, dtype, copies: int, mesh: ClothMesh | None = None) -> DeviceModel:
    grid = build_grid(scene) if mesh is None else None
    vec3 = vector_type(dtype)
    colliders = colliders_struct(dtype)()
    zero = vec3(0.0, 0.0, 0.0)
    colliders.plane_point, colliders.plane_normal, colliders.plane_offset = (
        (vec3(*scene.plane.point), vec3(*scene.plane.normal), dtype(surface_offset(scene.simulation.dt)))
        if scene.plane is not None else (zero, zero, dtype(0.0)))
    colliders.sphere_origin, colliders.sphere_radius = (
        (vec3(*scene.sphere.origin), dtype(scene.sphere.radius)) if scene.sphere is not None else (zero, dtype(0.0)))
    colliders.friction_ramp = dtype(scene.simulation.friction_ramp)
    with wp.ScopedDevice(device):
        if mesh is not None:
            c = scene.cloth
            adjacency = mesh_adjacency(mesh, c.enable_structural, c.enable_shearing, c.enable_bending)
            # CUDA interleaves the springs of a warp's vertices (kernels/mesh_step.py MeshLayout); the CPU reads CSR.
            stride = MESH_SLICE if device.is_cuda else 1
            _, weights = mass_weights(mesh.mass)
            return DeviceModel(scene=scene, grid=None, device=device, dtype=dtype, vec3=vec3, copies=copies,
                               rest_length=None, pinned=wp.array(mesh.pinned.astype(np.int32), dtype=wp.int32),
                               has_pins=bool(mesh.pinned.any()), gravity=vec3(*scene.simulation.gravity),
                               colliders=colliders, mesh=mesh, adjacency=adjacency,
                               adjacency_arrays=upload_adjacency(mesh, adjacency, dtype, stride),
                               mass_weight=None if weights is None else wp.array(weights, dtype=dtype))
        return DeviceModel(scene=scene, grid=grid, device=device, dtype=dtype, vec3=vec3, copies=copies,
                           rest_length=wp.array(grid.rest_length, dtype=dtype),
                           pinned=wp.array(grid.pinned.astype(np.int32), dtype=wp.int32),
                           has_pins=bool(grid.pinned.any()), gravity=vec3(*scene.simulation.gravity),
                           colliders=colliders)


def _with_mesh_colliders(model: DeviceModel) -> DeviceModel:
    """The model with the scene's mesh colliders on its device (warpcloth/mesh_colliders.py), where it has some."""
    if not model.scene.meshes:
        return model
    meshes = MeshColliders(model.scene, device=model.device, dtype=model.dtype, vec3=model.vec3, copies=model.copies,
                           num_points=model.num_points, pinned=model.pinned, has_pins=model.has_pins,
                           rest_positions=model.cloth.rest_positions)
    return replace(model, mesh_colliders=meshes)


class Solver:
    """Builds the launches of one step for a scene and runs them on given states.

    Args:
        scene: the scene (its cloth topology, colliders and settings; material values are the defaults of
            :meth:`material`).
        device: Warp device name.
        precision: ``"float32"`` or ``"float64"``.
        copies: number of cloth copies simulated together.
        differentiable: build stages whose launches the tape can differentiate, one launch per stage (the
            self-collision neighbour search then runs outside the differentiated path, over listed candidate
            pairs).
        options: how the step is laid out and compiled (:class:`~warpcloth.options.SolverOptions`).
        grid_passes: deprecated, ``options=SolverOptions(grid_passes=...)``.
        mesh: step this mesh cloth (:class:`~warpcloth.cloth_mesh.ClothMesh`: vertices, springs, masses, pins) in
            place of the scene's grid, in gather passes over each vertex's springs (warpcloth/mesh_passes.py); the
            scene still gives the material, the enabled spring kinds, the colliders and the settings.
    """

    def __init__(self, scene: Scene, device: str = "cpu", precision: str = "float32", copies: int = 1,
                 differentiable: bool = False, *, options: SolverOptions | None = None,
                 grid_passes: bool | None = None, mesh: ClothMesh | None = None):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        if copies < 1:
            raise ValueError(f"copies must be >= 1, got {copies}")
        options = options or SolverOptions()
        if grid_passes is not None:
            warnings.warn("Solver(grid_passes=...) is deprecated: pass options=SolverOptions(grid_passes=...)",
                          DeprecationWarning, stacklevel=2)
            options = SolverOptions(**{**options.__dict__, "grid_passes": grid_passes})
        self.scene = scene
        self.options = options
        self.device = wp.get_device(device)
        self.precision = precision
        self.dtype = PRECISIONS[precision]
        self.vec3 = vector_type(self.dtype)
        self.copies = copies
        self.differentiable = differentiable
        if mesh is None and isinstance(scene.cloth, MeshCloth):
            mesh = build_cloth_mesh(scene)  # a scene whose cloth is a mesh file steps that mesh
        gather = self.device.is_cuda if options.grid_passes is None else options.grid_passes
        if gather and differentiable and options.grid_passes:
            raise ValueError("SolverOptions(grid_passes=True) is a forward-only layout; the differentiable solver "
                             "runs its gather kernels stage by stage")
        self.model = _with_mesh_colliders(_device_model(scene, self.device, self.dtype, copies, mesh))
        self.grid: ClothGrid | None = self.model.grid  # None for a mesh cloth
        self.cloth: ClothGrid | ClothMesh = self.model.cloth
        self.num_points = self.cloth.num_points
        self.dt = scene.simulation.dt
        self.self_collision = None  # the self-collision stage object, where the scene has one
        if mesh is not None:
            self.passes = self._mesh_passes()
        elif differentiable:
            self.passes = self._differentiable_passes()
        elif gather:
            self.passes = self._gather_passes()
        else:
            self.passes = self._scatter_passes()
        self.passes = self._with_mesh_collider_passes(self.passes)
        self._scratch = self.new_intermediates()

    # --- set-up -----------------------------------------------------------------------------------------------

    @property
    def stage_names(self) -> list[str]:
        """The physics stages of one step, in order (what this scene pays for), whatever the layout."""
        return [name for p in self.passes for name in p.stages]

    @property
    def pinned(self) -> wp.array:
        return self.model.pinned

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

        ``damping`` is the fraction removed per substep (see ``SimulationSettings.step_damping`` for the scene's);
        ``mass`` of a mesh cloth is its mean vertex mass (by default the mesh's own), each vertex's mass its share of
        the mesh's times this.
        """
        c = self.scene.cloth
        defaults = {
            "ks": c.ks,
            "damping": self.scene.simulation.step_damping(c.damping),
            "mass": c.mass_per_point if self.model.mesh is None else mass_weights(self.model.mesh.mass)[0],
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
        x0 = np.tile(self.cloth.rest_positions, (self.copies, 1))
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

    def new_intermediates(self, requires_grad: bool = False) -> list[State]:
        """States between the passes of one step (one fewer than the passes). The solver keeps its own; a taped
        rollout passes fresh ones each substep (:meth:`step`'s ``intermediates``) so the tape keeps every one."""
        return [self.new_state(requires_grad) for _ in range(len(self.passes) - 1)]

    def _scatter_passes(self) -> list[Pass]:
        """The CPU forward step: each spring once, scattered with atomics (cheap and ordered on one CPU thread), and
        recorded launches replayed (kernels/launch.py)."""
        m, s, dt, dev = self.model, self.scene, self.dtype, self.device
        g, n = self.grid, self.num_points
        dim = self.copies * n
        batched = self.copies > 1
        c = s.cloth
        spring_forces = CachedLaunch(spring_force_kernel(dt, structural=c.enable_structural,
                                                         shearing=c.enable_shearing, bending=c.enable_bending),
                                     self.copies * g.nh, dev)
        integrate = CachedLaunch(verlet_update_kernel(dt, batched=batched, has_pins=m.has_pins), dim, dev)
        force = wp.empty(dim, dtype=self.vec3, device=dev)  # written whole by each launch
        # The six rest lengths of each mass as one vector, as the row kernels read them.
        rest_rows = wp.array(np.ascontiguousarray(g.rest_length.T), dtype=rest_lengths_type(dt), device=dev)
        dt_step = dt(self.dt)

        def run_verlet(mat: Material, last: State, src: State, dst: State) -> None:
            spring_forces(g.nw, g.nh, rest_rows, mat.ks, src.x, force)
            integrate(n, m.pinned, mat.damping, mat.mass, m.gravity, dt_step, force, src.x, src.v, dst.x, dst.v)

        passes = [Pass(("verlet",), run_verlet)]
        if s.simulation.provot == "sequential":
            return passes + self._sequential_passes()
        colliders = [k for k in ("plane", "sphere") if getattr(s, k) is not None]
        if s.self_collision_active:
            # The colliders come right after the self-collision in CS184's step: its pass resolves them too.
            self.self_collision = make_self_collision_stage(m, self.options, collide=True)
            passes.append(Pass(("self_collision", *colliders), self.self_collision))
        else:
            passes += self._collider_passes(CachedLaunch, batched)

        corrections = CachedLaunch(provot_scatter_kernel(dt, has_pins=m.has_pins), self.copies * g.nh, dev)
        # The mean of the corrections, then the sphere's inside kept empty (kernels/collide.py sphere_hold_func).
        apply_mean = CachedLaunch(apply_mean_kernel(dt, sphere=s.sphere is not None, has_pins=m.has_pins), dim, dev)
        acc = wp.empty(dim, dtype=wp.types.vector(4, dt), device=dev)  # written whole by each launch
        one = dt(1.0)

        def run_provot(mat: Material, last: State, src: State, dst: State) -> None:
            corrections(g.nw, g.nh, rest_rows, m.pinned, src.x, acc)
            apply_mean(one, n, m.pinned, m.colliders, acc, src.x, src.v, dst.x, dst.v)

        passes.append(Pass(("provot",), run_provot))
        return passes

    def _with_mesh_collider_passes(self, passes: list[Pass]) -> list[Pass]:
        """A layout's passes with the mesh colliders': each mesh's contact right before Provot (after the plane and
        the sphere, wherever the layout resolves those), and after Provot each mesh's contact again along the whole
        step, without friction, so that no mass Provot moved across a mesh stays there (kernels/collide_mesh.py).
        No layout fuses Verlet and Provot where the scene has meshes."""
        meshes = self.model.mesh_colliders
        if meshes is None:
            return passes
        if self.differentiable and any(c.moving for c in meshes.colliders):
            raise ValueError(f"{self.scene.source}: a moving mesh collider takes its pose from the count of substeps "
                             "run, which a taped rollout replays out of order; gradients (loss_and_grad, fit) take "
                             "static mesh colliders only")
        provot = next(k for k, p in enumerate(passes) if "provot" in p.stages)
        launcher = PlainLaunch if self.differentiable else CachedLaunch
        contacts = [Pass(("mesh",), run) for run in meshes.contact_runs(launcher)]
        holds = [Pass(("mesh_hold",), run) for run in meshes.hold_runs(launcher)]
        return [*passes[:provot], *contacts, *passes[provot:], *holds]

    def _collider_passes(self, launcher, batched: bool) -> list[Pass]:
        """The plane, then the sphere (CS184's order), each its own launch, for the colliders the scene has."""
        m, s, dev = self.model, self.scene, self.device
        n, dim = self.num_points, self.copies * self.num_points
        col = m.colliders
        passes = []
        if s.plane is not None:
            collide_plane = launcher(plane_kernel(self.dtype, batched=batched), dim, dev)

            def run_plane(mat: Material, last: State, src: State, dst: State) -> None:
                collide_plane(n, m.pinned, col.plane_point, col.plane_normal, col.plane_offset, mat.plane_friction,
                              col.friction_ramp, last.x, src.x, src.v, dst.x, dst.v)

            passes.append(Pass(("plane",), run_plane))
        if s.sphere is not None:
            collide_sphere = launcher(sphere_kernel(self.dtype, batched=batched), dim, dev)

            def run_sphere(mat: Material, last: State, src: State, dst: State) -> None:
                collide_sphere(n, m.pinned, col.sphere_origin, col.sphere_radius, mat.sphere_friction,
                               col.friction_ramp, last.x, src.x, src.v, dst.x, dst.v)

            passes.append(Pass(("sphere",), run_sphere))
        return passes

    def _gather_passes(self) -> list[Pass]:
        """The forward gather step (CUDA by default): the fused two passes, or with self-collision between them,
        Verlet, self-collision and colliders, Provot."""
        s, o = self.scene, self.options
        colliders = tuple(k for k in ("plane", "sphere") if getattr(s, k) is not None)
        cuda = self.device.is_cuda  # the CPU runs the row-major exact form: tiles and fast math are CUDA's
        layout = {"tile_rows": o.tile_rows if cuda else 0, "fast_math": o.fast_math and cuda}
        if s.simulation.provot == "sequential":
            grid = GridPasses(self.model, collide=False, **layout)
            return [Pass(("verlet",), grid.run_verlet), *self._sequential_passes()]
        if not s.self_collision_active:
            grid = GridPasses(self.model, collide=True, **layout)
            if s.meshes:  # their contact comes between the two passes (_with_mesh_collider_passes)
                return [Pass(("verlet", *colliders), grid.run_verlet), Pass(("provot",), grid.run_provot)]
            return [Pass(("verlet", *colliders, "provot"), grid.run_fused)]
        grid = GridPasses(self.model, collide=False, **layout)
        self.self_collision = make_self_collision_stage(self.model, self.options, collide=False)
        return [Pass(("verlet",), grid.run_verlet), Pass(("self_collision",), self.self_collision),
                *self._collider_passes(PlainLaunch, True), Pass(("provot",), grid.run_provot)]

    def _differentiable_passes(self) -> list[Pass]:
        """One plain launch per stage, each writing new arrays (the tape records only plain launches)."""
        grid = GridPasses(self.model, collide=False)
        passes = [Pass(("verlet",), grid.run_verlet)]
        if self.scene.simulation.provot == "sequential":
            return passes + self._sequential_passes(differentiable=True)
        if self.scene.self_collision_active:
            self.self_collision = make_self_collision_stage(self.model, self.options, differentiable=True)
            passes.append(Pass(("self_collision",), self.self_collision))
        return [*passes, *self._collider_passes(PlainLaunch, True), Pass(("provot",), grid.run_provot)]

    def _sequential_passes(self, differentiable: bool = False) -> list[Pass]:
        """The stages after Verlet in CS184's own form (``"provot": "sequential"``): its self-collision and Provot,
        each mass by mass or spring by spring in place (warpcloth/sequential.py), with the colliders between: on
        the tape (and where mesh colliders come after them) as passes of their own, else resolved in Provot's
        walk."""
        passes = []
        if self.scene.self_collision_active:
            self.self_collision = SequentialSelfCollision(self.model, differentiable=differentiable)
            passes.append(Pass(("self_collision",), self.self_collision))
        if differentiable or self.scene.meshes:
            return [*passes, *self._collider_passes(PlainLaunch, True),
                    Pass(("provot",), SequentialProvot(self.model, differentiable=differentiable))]
        colliders = tuple(k for k in ("plane", "sphere") if getattr(self.scene, k) is not None)
        return [*passes, Pass((*colliders, "provot"), SequentialProvot(self.model, colliders=True))]

    def _mesh_passes(self) -> list[Pass]:
        """The passes over a mesh cloth (warpcloth/mesh_passes.py), laid out as the grid's gather passes: forward,
        one stage where no self-collision comes between, else a pass a stage; differentiable, a launch a stage."""
        s = self.scene
        if s.simulation.provot == "sequential":
            raise SceneError(f"{s.source}: 'simulation.provot' \"sequential\" walks the grid's spring list; a mesh "
                             "cloth takes Provot's \"mean\" form")
        colliders = tuple(k for k in ("plane", "sphere") if getattr(s, k) is not None)
        # Each spring once where the grid would scatter (the CPU by default), else each vertex evaluating its own.
        once = not (self.device.is_cuda if self.options.grid_passes is None else self.options.grid_passes)
        layout = {"each_spring_once": once, "fast_math": self.options.fast_math}
        if not self.differentiable and not s.self_collision_active:
            mesh = MeshPasses(self.model, collide=True, **layout)
            if s.meshes:  # their contact comes between the two passes (_with_mesh_collider_passes)
                return [Pass(("verlet", *colliders), mesh.run_verlet), Pass(("provot",), mesh.run_provot)]
            return [Pass(("verlet", *colliders, "provot"), mesh.run_fused)]
        mesh = MeshPasses(self.model, collide=False, differentiable=self.differentiable, **layout)
        passes = [Pass(("verlet",), mesh.run_verlet)]
        if s.self_collision_active:
            self.self_collision = make_mesh_self_collision_stage(self.model, self.options,
                                                                 differentiable=self.differentiable)
            if resolves_colliders(self.model, differentiable=self.differentiable):  # the CPU's, as the grid's does
                return [*passes, Pass(("self_collision", *colliders), self.self_collision),
                        Pass(("provot",), mesh.run_provot)]
            passes.append(Pass(("self_collision",), self.self_collision))
        launcher = PlainLaunch if self.differentiable else CachedLaunch
        return [*passes, *self._collider_passes(launcher, True), Pass(("provot",), mesh.run_provot)]

    # --- stepping ---------------------------------------------------------------------------------------------

    def step(self, material: Material, state_in: State, state_out: State,
             intermediates: list[State] | None = None) -> None:
        """One substep from ``state_in`` to ``state_out``, which may be the same state (every layout can write over
        its input: a step of several passes goes through intermediates, and the fused gather passes keep what they
        share to themselves).

        ``intermediates``: the states between the passes (:meth:`new_intermediates`); by default the solver's own.
        A differentiable rollout passes fresh ones each substep, and a fresh ``state_out``, so that the tape keeps
        every intermediate.
        """
        chain = [state_in, *(self._scratch if intermediates is None else intermediates), state_out]
        for k, p in enumerate(self.passes):
            p.run(material, state_in, chain[k], chain[k + 1])

    def run_pass(self, index: int, material: Material, last: State, src: State, dst: State) -> None:
        """Launches pass ``index`` of :attr:`passes` alone (for tests and the per-pass benchmarks)."""
        self.passes[index].run(material, last, src, dst)

    def run_stage(self, name: str, material: Material, last: State, src: State, dst: State) -> None:
        """Launches the pass that is the stage ``name`` alone (for tests; a stage fused with others in this layout
        cannot run alone)."""
        for p in self.passes:
            if p.stages == (name,):
                p.run(material, last, src, dst)
                return
        raise KeyError(f"this solver has no pass that is the stage {name!r} alone; its passes are "
                       f"{[p.stages for p in self.passes]}")
