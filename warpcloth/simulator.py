"""The user-facing forward simulator: a scene, a device, a state, and frames of positions out."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import numpy as np
import warp as wp

from .options import SolverOptions
from .scene import Scene
from .solver import Solver
from .stability import DivergenceError, grid_spacing, stable_timestep
from .stability import check_precision as _check_precision

__all__ = ["Simulator"]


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

    Raises:
        PrecisionError: float32 cannot represent the scene's motion at its substep count.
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
    ):
        wp.init()
        self.scene = scene
        self.copies = _count_variants(variants)
        if grid_passes is not None:
            warnings.warn("Simulator(grid_passes=...) is deprecated: pass options=SolverOptions(grid_passes=...)",
                          DeprecationWarning, stacklevel=2)
            options = SolverOptions(**{**(options or SolverOptions()).__dict__, "grid_passes": grid_passes})
        self.solver = Solver(scene, device=device, precision=precision, copies=self.copies or 1, options=options)
        if check_precision:
            _check_precision(scene, precision, self.solver.grid.rest_positions)
        self.device = self.solver.device
        self.material = self.solver.material(**_material_values(scene, variants or {}))
        # Every step writes back into the one state, so the launches (and a captured frame) keep their arguments.
        self._state = self.solver.initial_state()
        self.frame = 0  # frames completed
        self.steps = 0  # substeps completed
        self._use_graph = True if graph is None else graph
        self._graph = None  # one frame's substeps, captured on the first frame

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

    def step(self) -> None:
        """One substep (``1 / frames_per_sec / simulation_steps`` seconds)."""
        self._substep()
        self.steps += 1

    def advance_frame(self) -> None:
        """``simulation_steps`` substeps: one frame."""
        n = self.scene.simulation.simulation_steps
        if not self._use_graph:
            for _ in range(n):
                self._substep()
        else:
            if self._graph is None:
                with wp.ScopedCapture(device=self.device) as capture:
                    for _ in range(n):
                        self._substep()
                self._graph = capture.graph
            wp.capture_launch(self._graph)
        self.steps += n
        self.frame += 1

    def rollout(self, frames: int, progress: Callable[[int, int], None] | None = None) -> np.ndarray:
        """The current state and the state after each of the next ``frames`` frames.

        Returns:
            (frames + 1, N, 3) float64 positions in scene units.

        Raises:
            DivergenceError: a frame became non-finite; nothing after it is simulated.
        """
        if frames < 0:
            raise ValueError(f"frames must be >= 0, got {frames}")
        out = np.empty((frames + 1, *self.positions.shape))
        out[0] = self.positions
        for k in range(1, frames + 1):
            self.advance_frame()
            out[k] = self.positions
            if not np.isfinite(out[k]).all():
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
            causes.append("2 * thickness exceeds the grid spacing: self-collision fights the springs")
        if not causes:
            causes.append("the timestep may be too large for ks and the mass per point")
        return (
            f"{s.source}: the simulation diverged (non-finite positions) at frame {self.frame} "
            f"(substep {self.steps}); likely cause: " + "; ".join(causes)
        )


_VARIANT_KEYS = ("ks", "density", "damping", "sphere_friction", "plane_friction")


def _count_variants(variants: dict[str, Sequence[float]] | None) -> int:
    """The number of copies K asked for (0 for a plain single simulation)."""
    if not variants:
        return 0
    lengths = set()
    for key, values in variants.items():
        if key not in _VARIANT_KEYS:
            raise ValueError(f"unknown variant parameter {key!r}; expected some of {', '.join(_VARIANT_KEYS)}")
        values = np.atleast_1d(np.asarray(values, dtype=np.float64))
        if values.ndim != 1 or not np.isfinite(values).all():
            raise ValueError(f"variant {key!r} must be a flat list of finite numbers")
        lengths.add(len(values))
    if len(lengths) != 1:
        raise ValueError(f"all variant lists must have the same length, got lengths {sorted(lengths)}")
    return lengths.pop()


def _material_values(scene: Scene, variants: dict[str, Sequence[float]]) -> dict[str, np.ndarray]:
    """Solver material arguments from variants given in the scene's own units (validated like a scene)."""
    out = {}
    for key, values in variants.items():
        for v in np.atleast_1d(values):
            # Reuse the scene validation so a bad value gets the same message as in a scene file.
            if key in ("ks", "density", "damping"):
                scene.with_cloth(**{key: float(v)})
            elif not 0.0 <= v <= 1.0:
                raise ValueError(f"variant {key!r} = {v:g} is outside [0, 1]")
        values = np.atleast_1d(np.asarray(values, dtype=np.float64))
        if key == "density":
            c = scene.cloth
            out["mass"] = values * c.width * c.height / c.num_points
        elif key == "damping":
            out["damping"] = np.array([scene.simulation.step_damping(v) for v in values])
        else:
            out[key] = values
    return out
