"""The static part of a cloth simulation: grid, springs, masses, pins and material, built once from a scene.

Springs live in a grid layout. Every mass ``(x, y)`` anchors at most one spring in each of six directions, in the
CS184 order: structural to ``(x-1, y)`` and ``(x, y-1)``, shearing to ``(x-1, y-1)`` and ``(x+1, y-1)``, bending to
``(x-2, y)`` and ``(x, y-2)``. ``rest_length[d, i]`` is the rest length of the spring that mass ``i`` anchors in
direction ``d`` (0 where the other end falls outside the grid). Kernels gather over this fixed stencil instead of
scattering forces with atomics, which makes forces deterministic and reads coalesced on the GPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import HORIZONTAL, Scene

__all__ = ["SPRING_DIRECTIONS", "SPRING_KINDS", "ClothGrid", "grid_positions", "build_grid"]

# (dx, dy, kind) for the six spring directions a mass anchors; kind 0 structural, 1 shearing, 2 bending.
SPRING_DIRECTIONS = ((-1, 0, 0), (0, -1, 0), (-1, -1, 1), (1, -1, 1), (-2, 0, 2), (0, -2, 2))
SPRING_KINDS = ("structural", "shearing", "bending")
BENDING_KS_SCALE = 0.2  # CS184 uses 0.2 * ks for bending springs


def grid_positions(scene: Scene) -> np.ndarray:
    """Initial positions (N, 3) float64 in scene units, point index ``y * nw + x``."""
    c = scene.cloth
    nw, nh = c.num_width_points, c.num_height_points
    u = np.arange(nw) / (nw - 1) * c.width if nw > 1 else np.zeros(1)
    w = np.arange(nh) / (nh - 1) * c.height if nh > 1 else np.zeros(1)
    uu, ww = np.meshgrid(u, w)  # row-major: (nh, nw), index y * nw + x
    uu, ww = uu.ravel(), ww.ravel()
    if c.orientation == HORIZONTAL:
        return np.stack([uu, np.ones_like(uu), ww], axis=1)
    # CS184 breaks the symmetry of a vertical cloth with a random offset in [-0.001, 0.001] along z.
    z = np.random.default_rng(scene.simulation.seed).uniform(-0.001, 0.001, size=uu.size)
    return np.stack([uu, ww, z], axis=1)


@dataclass(frozen=True)
class ClothGrid:
    """Topology and rest state of the cloth, as NumPy arrays (the solver uploads what it needs).

    Attributes:
        nw, nh: grid points along the width and the height.
        rest_positions: (N, 3) float64, scene units: the initial state.
        rest_length: (6, N) float64, scene units: rest length of the spring mass i anchors in direction d,
            0 where there is none.
        has_spring: (6, N) bool: whether mass i anchors a spring in direction d.
        pinned: (N,) bool.
        mass: kg per point (uniform over the cloth, as CS184).
    """

    nw: int
    nh: int
    rest_positions: np.ndarray
    rest_length: np.ndarray
    has_spring: np.ndarray
    pinned: np.ndarray
    mass: float

    @property
    def num_points(self) -> int:
        return self.nw * self.nh

    def spring_list(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Springs as flat arrays ``(a, b, kind, rest_length)`` in CS184's order (per mass, then per direction)."""
        d_idx, i_idx = np.nonzero(self.has_spring)  # (direction, mass) pairs
        order = np.lexsort((d_idx, i_idx))  # by mass, then direction
        d_idx, i_idx = d_idx[order], i_idx[order]
        dx = np.array([d[0] for d in SPRING_DIRECTIONS])[d_idx]
        dy = np.array([d[1] for d in SPRING_DIRECTIONS])[d_idx]
        kinds = np.array([d[2] for d in SPRING_DIRECTIONS])[d_idx]
        b = i_idx + dy * self.nw + dx
        return i_idx, b, kinds, self.rest_length[d_idx, i_idx]


def build_grid(scene: Scene) -> ClothGrid:
    c = scene.cloth
    nw, nh = c.num_width_points, c.num_height_points
    x0 = grid_positions(scene)
    px, py = np.meshgrid(np.arange(nw), np.arange(nh))
    px, py = px.ravel(), py.ravel()
    rest = np.zeros((6, nw * nh))
    has = np.zeros((6, nw * nh), dtype=bool)
    for d, (dx, dy, _) in enumerate(SPRING_DIRECTIONS):
        ok = (px + dx >= 0) & (px + dx < nw) & (py + dy >= 0) & (py + dy < nh)
        i = np.nonzero(ok)[0]
        j = i + dy * nw + dx
        has[d, i] = True
        rest[d, i] = np.linalg.norm(x0[i] - x0[j], axis=1)
    pinned = np.zeros(nw * nh, dtype=bool)
    pinned[list(c.pinned_indices)] = True
    return ClothGrid(nw, nh, x0, rest, has, pinned, c.mass_per_point)
