"""The user-facing forward simulator: a scene, a device, a state, and frames of positions out."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import warp as wp

from .scene import Scene
from .solver import Solver
from .stability import DivergenceError, check_precision, grid_spacing, stable_timestep

__all__ = ["Simulator"]


class Simulator:
    """Simulates one scene forward from its initial state.

    Args:
        scene: a :class:`~warpcloth.Scene` (see :func:`~warpcloth.load_scene`).
        device: ``"cpu"`` or a CUDA device such as ``"cuda:0"``.
        precision: ``"float32"`` (default) or ``"float64"``.
        graph: replay each frame's substeps as a captured graph (``wp.ScopedCapture``), which removes the
            per-launch overhead. ``None`` chooses it on CUDA.

    Raises:
        PrecisionError: float32 cannot represent the scene's motion at its substep count.
    """

    def __init__(self, scene: Scene, device: str = "cpu", precision: str = "float32", graph: bool | None = None):
        wp.init()
        self.scene = scene
        self.solver = Solver(scene, device=device, precision=precision)
        check_precision(scene, precision, self.solver.grid.rest_positions)
        self.device = self.solver.device
        self.material = self.solver.material()
        self.state = self.solver.initial_state()
        self._scratch = self.solver.scratch()
        self.frame = 0  # frames completed
        self.steps = 0  # substeps completed
        self._use_graph = self.device.is_cuda if graph is None else graph
        self._graph = None

    @property
    def positions(self) -> np.ndarray:
        """Current positions, (N, 3) float64, scene units."""
        return self.state.x.numpy().astype(np.float64)

    def step(self) -> None:
        """One substep (``1 / frames_per_sec / simulation_steps`` seconds)."""
        self.solver.step(self.material, self.state, self.state, self._scratch)
        self.steps += 1

    def advance_frame(self) -> None:
        """``simulation_steps`` substeps: one frame."""
        n = self.scene.simulation.simulation_steps
        if not self._use_graph:
            for _ in range(n):
                self.solver.step(self.material, self.state, self.state, self._scratch)
        else:
            if self._graph is None:
                # The step writes its result back into self.state, so one captured frame replays on the same arrays.
                with wp.ScopedCapture(device=self.device) as capture:
                    for _ in range(n):
                        self.solver.step(self.material, self.state, self.state, self._scratch)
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
        out = np.empty((frames + 1, self.solver.num_points, 3))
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
