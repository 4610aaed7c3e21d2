"""The CS184 homework's sequential, in-place step as a reference simulator (see kernels/cs184_sequential.py)."""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels.cs184_sequential import cs184_step_kernel
from .model import build_grid
from .scene import Scene

__all__ = ["CS184Reference"]


class CS184Reference:
    """Simulates a scene exactly as the CS184 ClothSim solution does: one thread, float64, sequential loops.

    Same interface as :class:`~warpcloth.Simulator` for ``step``, ``advance_frame``, ``rollout`` and
    ``positions``; always on the CPU device.
    """

    def __init__(self, scene: Scene):
        wp.init()
        self.scene = scene
        c, s = scene.cloth, scene.simulation
        grid = build_grid(scene)
        a, b, kind, rest = grid.spring_list()
        f64 = wp.float64
        vec3 = wp.types.vector(3, f64)
        dev = "cpu"
        n = grid.num_points
        self._kernel = cs184_step_kernel(f64, c.enable_structural, c.enable_shearing, c.enable_bending,
                                         scene.plane is not None, scene.sphere is not None, scene.self_collision_active)
        w = 3.0 * c.width / c.num_width_points
        h = 3.0 * c.height / c.num_height_points
        plane = scene.plane
        sphere = scene.sphere
        self.position = wp.array(grid.rest_positions, dtype=vec3, device=dev)
        self.last_position = wp.array(grid.rest_positions, dtype=vec3, device=dev)
        self._inputs = [
            wp.array(a, dtype=int, device=dev), wp.array(b, dtype=int, device=dev),
            wp.array(kind, dtype=int, device=dev), wp.array(rest, dtype=f64, device=dev),
            wp.array(grid.pinned.astype(np.int32), dtype=wp.int32, device=dev),
            c.ks, c.damping / 100.0, c.mass_per_point, vec3(*s.gravity), s.dt, c.thickness,
            float(s.simulation_steps), vec3(w, h, max(w, h)),
            vec3(*(plane.point if plane else (0.0, 0.0, 0.0))), vec3(*(plane.normal if plane else (0.0, 1.0, 0.0))),
            plane.friction if plane else 0.0,
            vec3(*(sphere.origin if sphere else (0.0, 0.0, 0.0))), sphere.radius if sphere else 0.0,
            sphere.friction if sphere else 0.0,
            wp.zeros(n, dtype=vec3, device=dev), wp.zeros(n, dtype=wp.vec3i, device=dev),
            wp.zeros(max(2 * n, 1), dtype=int, device=dev), wp.zeros(n, dtype=int, device=dev),
        ]
        self._launch = wp.launch(self._kernel, 1, inputs=self._inputs, outputs=[self.position, self.last_position],
                                 device=dev, record_cmd=True)
        self.steps = 0
        self.frame = 0

    @property
    def positions(self) -> np.ndarray:
        return self.position.numpy().copy()

    def step(self) -> None:
        self._launch.launch()
        self.steps += 1

    def advance_frame(self) -> None:
        for _ in range(self.scene.simulation.simulation_steps):
            self._launch.launch()
        self.steps += self.scene.simulation.simulation_steps
        self.frame += 1

    def rollout(self, frames: int) -> np.ndarray:
        out = np.empty((frames + 1, self.scene.cloth.num_points, 3))
        out[0] = self.positions
        for k in range(1, frames + 1):
            self.advance_frame()
            out[k] = self.positions
        return out
