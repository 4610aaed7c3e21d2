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

from .kernels.collide import SURFACE_OFFSET
from .kernels.stencil import BENDING_KS_SCALE, SPRING_DIRECTIONS
from .scene import HORIZONTAL, REFERENCE_DT, Scene

__all__ = ["BENDING_KS_SCALE", "SPRING_DIRECTIONS", "SPRING_KINDS", "ClothGrid", "surface_offset", "build_grid", "grid_positions", "grid_springs",
           "grid_triangles", "grid_uvs"]

SPRING_KINDS = ("structural", "shearing", "bending")  # the kinds of kernels/stencil.py's SPRING_DIRECTIONS


def surface_offset(dt: float) -> float:
    """The plane offset for a substep of ``dt`` seconds: CS184's 1e-4 at its own substep, scaled with dt.

    CS184 moves a crossing mass to 1e-4 above the plane, which Verlet turns into a normal velocity of
    ``(1 - friction) * 1e-4 / dt``: fixed in distance, the offset kicks harder at more substeps (a resting cloth
    hops 5 cm at 240 substeps and 0.9 m at 960). Scaled with dt, the kick is the same at every substep count and
    equal to CS184's at its default, so runs at different substeps model the same contact.
    """
    return SURFACE_OFFSET * dt / REFERENCE_DT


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


def grid_springs(nw: int, nh: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The springs of an ``nw`` x ``nh`` grid per direction of :data:`SPRING_DIRECTIONS`: for direction ``d``, the
    anchoring masses ``i`` and the other ends ``j`` (int64 point indices ``y * nw + x``)."""
    px, py = np.meshgrid(np.arange(nw), np.arange(nh))
    px, py = px.ravel(), py.ravel()
    springs = []
    for dx, dy, _ in SPRING_DIRECTIONS:
        i = np.nonzero((px + dx >= 0) & (px + dx < nw) & (py + dy >= 0) & (py + dy < nh))[0]
        springs.append((i, i + dy * nw + dx))
    return springs


def grid_triangles(nw: int, nh: int) -> np.ndarray:
    """Two triangles per grid cell, as CS184's ``buildClothMesh``: (A, C, B) and (B, C, D).

    With A = (x, y), B = (x + 1, y), C = (x, y + 1), D = (x + 1, y + 1), the normal of a horizontal cloth points
    up (+y).

    Returns:
        (2 (nw - 1) (nh - 1), 3) int32 point indices ``y * nw + x``.
    """
    x, y = np.meshgrid(np.arange(nw - 1), np.arange(nh - 1))
    a = (y * nw + x).ravel()
    b, c = a + 1, a + nw
    d = c + 1
    return np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int32)


def grid_uvs(nw: int, nh: int) -> np.ndarray:
    """(nw * nh, 2) texture coordinates ``(x / (nw - 1), y / (nh - 1))`` as CS184; 0 along a single row or column."""
    u, v = np.meshgrid(np.arange(nw) / max(nw - 1, 1), np.arange(nh) / max(nh - 1, 1))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def build_grid(scene: Scene) -> ClothGrid:
    c = scene.cloth
    nw, nh = c.num_width_points, c.num_height_points
    x0 = grid_positions(scene)
    rest = np.zeros((6, nw * nh))
    has = np.zeros((6, nw * nh), dtype=bool)
    for d, (i, j) in enumerate(grid_springs(nw, nh)):
        has[d, i] = True
        rest[d, i] = np.linalg.norm(x0[i] - x0[j], axis=1)
    pinned = np.zeros(nw * nh, dtype=bool)
    pinned[list(c.pinned_indices)] = True
    return ClothGrid(nw, nh, x0, rest, has, pinned, c.mass_per_point)
