"""A cloth as a general mesh: vertices, springs as an explicit list, per-vertex masses and pins.

The grid (warpcloth/model.py) stores its springs by stencil direction; a mesh has no stencil, so its springs are a
flat list in a chosen order and the solver gathers over each vertex's incident springs (CSR). A CS184 grid turns
into this form exactly (:func:`cloth_mesh_from_grid`), springs in CS184's order, which is how the mesh path is held
to the grid's motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import ClothGrid, grid_triangles, grid_uvs

__all__ = ["ClothMesh", "cloth_mesh_from_grid"]


@dataclass(frozen=True)
class ClothMesh:
    """Topology and rest state of a mesh cloth, as NumPy arrays (the solver uploads what it needs).

    Attributes:
        rest_positions: (N, 3) float64, scene units: the initial state (any transform already applied).
        spring_a, spring_b: (M,) int64 vertex indices of each spring's ends.
        spring_kind: (M,) int64, 0 structural, 1 shearing, 2 bending (:data:`warpcloth.model.SPRING_KINDS`).
        rest_length: (M,) float64, scene units.
        mass: (N,) float64 kg per vertex.
        pinned: (N,) bool.
        face_counts, face_indices: the input polygons (vertex counts per face, then their indices), kept for output.
        triangles: (T, 3) int32, the polygons fan-triangulated, for normals, rendering and self-collision reach.
        uvs: (N, 2) float64 texture coordinates, or None when the input has none.
    """

    rest_positions: np.ndarray
    spring_a: np.ndarray
    spring_b: np.ndarray
    spring_kind: np.ndarray
    rest_length: np.ndarray
    mass: np.ndarray
    pinned: np.ndarray
    face_counts: np.ndarray
    face_indices: np.ndarray
    triangles: np.ndarray
    uvs: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        return len(self.rest_positions)

    @property
    def num_springs(self) -> int:
        return len(self.spring_a)


def cloth_mesh_from_grid(grid: ClothGrid) -> ClothMesh:
    """The grid as a mesh cloth: the same springs in CS184's order, uniform masses, the grid's pins and UVs.

    Faces are the grid's triangles (two per cell, as CS184's ``buildClothMesh``)."""
    a, b, kind, rest = grid.spring_list()
    tris = grid_triangles(grid.nw, grid.nh)
    return ClothMesh(
        rest_positions=grid.rest_positions.copy(),
        spring_a=np.asarray(a, dtype=np.int64),
        spring_b=np.asarray(b, dtype=np.int64),
        spring_kind=np.asarray(kind, dtype=np.int64),
        rest_length=np.asarray(rest, dtype=np.float64),
        mass=np.full(grid.num_points, grid.mass),
        pinned=grid.pinned.copy(),
        face_counts=np.full(len(tris), 3, dtype=np.int64),
        face_indices=tris.astype(np.int64).ravel(),
        triangles=tris,
        uvs=grid_uvs(grid.nw, grid.nh),
    )
