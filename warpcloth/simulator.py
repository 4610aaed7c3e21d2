"""The user-facing forward simulator: a scene, a device, a state, and frames of positions out."""

from __future__ import annotations

import math
import operator
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import warp as wp

from .cloth_mesh import ClothMesh
from .mesh_model import build_cloth_mesh
from .options import SolverOptions
from .scene import MAX_MASSES, MeshCloth, Scene, SceneError, parse_scene
from .solver import Solver
from .stability import DivergenceError, grid_spacing, stable_timestep
from .stability import check_precision as _check_precision

__all__ = ["Simulator"]

# A large frame runs in chunks of substeps, so that Python, and with it Ctrl-C, gets a turn between them: a captured
# frame replays in one C call (a C++ loop on the CPU) that no signal interrupts. A chunk is sized to about this many
# mass-substeps (masses x substeps): on one CPU core at about 50 ns a mass-substep (docs/benchmarks.md) some
# hundredths of a second, a few tenths on a loaded machine; on a GPU far less. A frame within one chunk runs whole.
CPU_CHUNK_WORK = 500_000
CUDA_CHUNK_WORK = 100_000_000
# The CPU self-collision hashes the masses into dense cells about the reach (2 x thickness) wide along the cloth's
# extent: a thickness this many times below the extent would ask for gigabytes of cells.
MAX_SELF_COLLISION_CELLS = 100_000


class Simulator:
    """Simulates one scene forward from its initial state.

    Args:
        scene: a :class:`~warpcloth.Scene` (see :func:`~warpcloth.load_scene`).
        device: ``"cpu"`` or a CUDA device such as ``"cuda:0"``.
        precision: ``"float32"`` (default) or ``"float64"``.
        graph: replay each frame's substeps as a captured graph (``wp.ScopedCapture``), which removes the
            per-launch overhead (on the CPU a large share of a small step: docs/benchmarks.md). ``None`` (the
            default) captures.
        variants: simulate K copies of the cloth with different materials in the same launches, e.g.
            ``{"ks": [500, 5000, 50000]}``; keys among ``ks``, ``density``, ``damping`` (percent, as in the scene),
            ``sphere_friction``, ``plane_friction``; each a list of K values (a key left out keeps the scene's).
            Positions and rollouts then have a leading copy axis.
        options: how the step is laid out and compiled (:class:`~warpcloth.SolverOptions`; the defaults suit each
            device).
        check_precision: refuse, with :class:`~warpcloth.PrecisionError`, a float32 run whose free-fall step is
            below float32's resolution at the cloth's coordinates (default True). False runs it anyway, for studies
            of that very error (the accuracy sweep).
        grid_passes: deprecated, ``options=SolverOptions(grid_passes=...)``.
        mesh: simulate this mesh cloth (:class:`~warpcloth.cloth_mesh.ClothMesh`) in place of the scene's grid
            (see :class:`~warpcloth.solver.Solver`); positions are then the mesh's vertices.
        substeps_per_chunk: how many substeps of a frame run between two returns to Python (where a Ctrl-C is
            raised as ``KeyboardInterrupt``). ``None`` (default): as many as make about ``CPU_CHUNK_WORK`` (or
            ``CUDA_CHUNK_WORK``) mass-substeps, and the whole frame for a small cloth. Any value gives bitwise the
            same states: the chunks run the same launches in the same order.

    Raises:
        PrecisionError: float32 cannot represent the scene's motion at its substep count.
        SceneError: a variant value the scene would refuse, a variant of a collider the scene lacks, or (on the
            CPU) a self-collision thickness so far below the cloth's size that its cells would not fit in memory.
        ValueError: variants that are not lists of finite numbers of one common, non-zero length, or a bad
            ``substeps_per_chunk``.
    """

    def __init__(
        self,
        scene: Scene,
        device: str = "cpu",
        precision: str = "float32",
        graph: bool | None = None,
        variants: dict[str, Sequence[float]] | None = None,
        *,
        options: SolverOptions | None = None,
        check_precision: bool = True,
        grid_passes: bool | None = None,
        substeps_per_chunk: int | None = None,
        mesh: ClothMesh | None = None,
    ):
        wp.init()
        if not isinstance(scene, Scene):
            raise TypeError(f"Simulator: expected a Scene (see warpcloth.load_scene), got {type(scene).__name__}")
        self.scene = scene
        asked_chunk = _checked_chunk(substeps_per_chunk)
        variants = _checked_variants(scene, variants)
        self.copies = _count_variants(variants)
        if mesh is None and isinstance(scene.cloth, MeshCloth):
            mesh = build_cloth_mesh(scene)
        points = scene.cloth.num_points if mesh is None else mesh.num_points
        if (self.copies or 1) * points > MAX_MASSES:
            raise SceneError(f"{scene.source}: {self.copies} variants of {points} masses are "
                             f"{self.copies * points} masses, more than the {MAX_MASSES} one "
                             "simulation may hold")
        if grid_passes is not None:
            warnings.warn("Simulator(grid_passes=...) is deprecated: pass options=SolverOptions(grid_passes=...)",
                          DeprecationWarning, stacklevel=2)
            options = SolverOptions(**{**(options or SolverOptions()).__dict__, "grid_passes": grid_passes})
        if wp.get_device(device).is_cpu and mesh is None:  # a mesh's hash grid wraps: no cells to count
            _check_self_collision_cells(scene)
        self.solver = Solver(scene, device=device, precision=precision, copies=self.copies or 1, options=options,
                             mesh=mesh)
        if check_precision:
            _check_precision(scene, precision, self.solver.cloth.rest_positions)
        self.device = self.solver.device
        self.material = self.solver.material(**_material_values(scene, variants))
        # Every step writes back into the one state, so the launches (and a captured frame) keep their arguments.
        self._state = self.solver.initial_state()
        self.frame = 0  # frames completed
        self.steps = 0  # substeps completed
        self._use_graph = True if graph is None else graph
        self._chunk = _chunk_size(scene.simulation.simulation_steps, (self.copies or 1) * points,
                                  self.device.is_cuda, asked_chunk)
        self._graphs = {}  # substeps -> a captured graph of that many substeps, captured on the first frame
        self._diverged = None  # (frame, substep) at which a rollout found the state non-finite

    @property
    def state(self):
        """The current :class:`~warpcloth.solver.State` (positions and last displacements of all copies)."""
        return self._state

    def _substep(self) -> None:
        self.solver.step(self.material, self._state, self._state)

    @property
    def positions(self) -> np.ndarray:
        """Current positions, (N, 3) float64 in scene units; (K, N, 3) with variants."""
        x = self.state.x.numpy().astype(np.float64)
        return x.reshape(self.copies, -1, 3) if self.copies else x

    @property
    def substeps_per_chunk(self) -> int:
        """Substeps of a frame run between two returns to Python (the whole frame for a small cloth)."""
        return self._chunk

    def step(self) -> None:
        """One substep (``1 / frames_per_sec / simulation_steps`` seconds).

        Raises:
            DivergenceError: a rollout found this state non-finite: it cannot be stepped on.
        """
        self._refuse_diverged()
        self._substep()
        self.steps += 1

    def advance_frame(self) -> None:
        """``simulation_steps`` substeps: one frame, in chunks of :attr:`substeps_per_chunk` substeps.

        A ``KeyboardInterrupt`` comes between two chunks; :attr:`steps` then counts the substeps done and
        :attr:`frame` the frames completed.

        Raises:
            DivergenceError: a rollout found this state non-finite: it cannot be stepped on.
        """
        self._refuse_diverged()
        left = self.scene.simulation.simulation_steps
        while left > 0:
            chunk = min(self._chunk, left)
            self._run_substeps(chunk)
            self.steps += chunk
            left -= chunk
        self.frame += 1

    def _run_substeps(self, count: int) -> None:
        if not self._use_graph:
            for _ in range(count):
                self._substep()
            return
        if count not in self._graphs:
            with wp.ScopedCapture(device=self.device) as capture:
                for _ in range(count):
                    self._substep()
            self._graphs[count] = capture.graph
        wp.capture_launch(self._graphs[count])
        if count < self.scene.simulation.simulation_steps and self.device.is_cuda:
            wp.synchronize_device(self.device)  # a chunked frame waits for each chunk, so that Ctrl-C gets a turn

    def _refuse_diverged(self) -> None:
        if self._diverged is not None:
            frame, step = self._diverged
            raise DivergenceError(
                f"{self.scene.source}: the simulation diverged (non-finite positions) at frame {frame} (substep "
                f"{step}); its state cannot be stepped on: create a new Simulator to start again", frame)

    def rollout(self, frames: int, progress: Callable[[int, int], None] | None = None) -> np.ndarray:
        """The current state and the state after each of the next ``frames`` frames.

        Returns:
            (frames + 1, N, 3) float64 positions in scene units.

        Raises:
            DivergenceError: a frame became non-finite; nothing after it is simulated.
        """
        frames = _frame_count(frames)
        self._refuse_diverged()
        out = np.empty((frames + 1, *self.positions.shape))
        out[0] = self.positions
        for k in range(1, frames + 1):
            self.advance_frame()
            out[k] = self.positions
            if not np.isfinite(out[k]).all():
                self._diverged = (self.frame, self.steps)
                raise DivergenceError(self._divergence_message(), self.frame)
            if progress is not None:
                progress(k, frames)
        return out

    def _divergence_message(self) -> str:
        s = self.scene
        causes = []
        limit = stable_timestep(s)
        if s.simulation.dt > 0.5 * limit:
            causes.append(
                f"the substep {s.simulation.dt:.3g} s is close to or beyond the explicit stability limit "
                f"{limit:.3g} s for ks = {s.cloth.ks:g} and mass {s.cloth.mass_per_point:.3g} kg: use more substeps"
            )
        if s.self_collision_active and 2.0 * s.cloth.thickness > grid_spacing(s):
            causes.append("2 * thickness exceeds the spacing of the cloth's points: self-collision fights the springs")
        if not causes:
            causes.append("the timestep may be too large for ks and the mass per point")
        return (
            f"{s.source}: the simulation diverged (non-finite positions) at frame {self.frame} "
            f"(substep {self.steps}); likely cause: " + "; ".join(causes)
        )


def _check_self_collision_cells(scene: Scene) -> None:
    if not scene.self_collision_active:
        return
    c = scene.cloth
    extent = math.hypot(c.width, c.height)
    cells = extent / (2.0 * c.thickness)
    if cells > MAX_SELF_COLLISION_CELLS:
        raise SceneError(f"{scene.source}: 'cloth.thickness' = {c.thickness:.3g} is too small for a cloth "
                         f"{extent:.3g} units across: the CPU self-collision's cells (2 x thickness wide) would "
                         f"number {cells:.3g} across it, more than {MAX_SELF_COLLISION_CELLS}; use a thickness of at "
                         f"least {extent / (2.0 * MAX_SELF_COLLISION_CELLS):.3g}, 0, or 'simulation.self_collision' "
                         "false")


def _frame_count(frames) -> int:
    return _integer_at_least(frames, "frames", 0)


def _checked_chunk(asked) -> int | None:
    return None if asked is None else _integer_at_least(asked, "substeps_per_chunk", 1)


def _integer_at_least(value, name: str, low: int) -> int:
    try:
        value = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an integer >= {low}, got {value!r}") from None
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    return value


def _chunk_size(substeps: int, masses: int, cuda: bool, asked: int | None) -> int:
    """Substeps per chunk of a frame: ``asked``, else as many as make the device's chunk of work (at least 1)."""
    if asked is not None:
        return min(asked, substeps)
    work = CUDA_CHUNK_WORK if cuda else CPU_CHUNK_WORK
    return max(1, min(substeps, work // max(masses, 1)))


_VARIANT_KEYS = ("ks", "density", "damping", "sphere_friction", "plane_friction")
_VARIANT_COLLIDERS = {"sphere_friction": "sphere", "plane_friction": "plane"}


def _checked_variants(scene: Scene, variants) -> dict[str, np.ndarray]:
    """The variants as flat float64 arrays, each refused with a message unless the scene could hold its values."""
    if variants is None:
        return {}
    if not isinstance(variants, dict):
        raise TypeError(f"variants must be a dict of parameter -> list of values, e.g. {{'ks': [500, 5000]}}, got "
                        f"{type(variants).__name__}")
    return {key: _variant_values(scene, key, values) for key, values in variants.items()}


def _variant_values(scene: Scene, key, values) -> np.ndarray:
    if key not in _VARIANT_KEYS:
        raise ValueError(f"unknown variant parameter {key!r}; expected some of {', '.join(_VARIANT_KEYS)}")
    collider = _VARIANT_COLLIDERS.get(key)
    if collider is not None and getattr(scene, collider) is None:
        raise SceneError(f"{scene.source}: variant {key!r} given, but the scene has no {collider}; variants of "
                         f"this scene may be among: {', '.join(_variant_keys_of(scene))}")
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"variant {key!r} must be a flat list of finite numbers, got {values!r:.200}") from None
    array = np.atleast_1d(array)
    if array.ndim != 1 or not np.isfinite(array).all():
        raise ValueError(f"variant {key!r} must be a flat list of finite numbers, got {values!r:.200}")
    if array.size == 0:
        raise ValueError(f"variant {key!r} is an empty list: give one value per copy (at least one)")
    for v in array:
        _validate_variant(scene, key, float(v))
    return array


def _variant_keys_of(scene: Scene) -> list[str]:
    return [k for k in _VARIANT_KEYS if k not in _VARIANT_COLLIDERS or getattr(scene, _VARIANT_COLLIDERS[k])]


def _validate_variant(scene: Scene, key: str, value: float) -> None:
    """Refuses a variant value as the scene would (the same message as in a scene file)."""
    if key in ("ks", "density", "damping"):
        scene.with_cloth(**{key: value})
        return
    data = scene.to_dict()
    data[_VARIANT_COLLIDERS[key]]["friction"] = value
    parse_scene(data, source=f"{scene.source} (variant {key!r})")


def _count_variants(variants: dict[str, np.ndarray]) -> int:
    """The number of copies K asked for (0 for a plain single simulation)."""
    if not variants:
        return 0
    lengths = {len(values) for values in variants.values()}
    if len(lengths) != 1:
        raise ValueError(f"all variant lists must have the same length, got lengths {sorted(lengths)}")
    return lengths.pop()


def _material_values(scene: Scene, variants: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Solver material arguments from variants in the scene's own units (validated by _checked_variants)."""
    out = {}
    for key, values in variants.items():
        if key == "density":
            c = scene.cloth
            out["mass"] = values * (c.mass_per_point / c.density)  # mass is linear in density, grid or mesh
        elif key == "damping":
            out["damping"] = np.array([scene.simulation.step_damping(v) for v in values])
        else:
            out[key] = values
    return out
