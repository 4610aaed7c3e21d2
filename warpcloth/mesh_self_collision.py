"""The self-collision stage of a mesh cloth: the grid's pushes over a hash grid, on the CPU and on CUDA.

Which pairs push is CS184's rule, every other vertex within ``2 * thickness``, less the pairs the mesh joins by a
spring that are within that reach at rest (:func:`excluded_pairs`, kernels/mesh_self_collision.py says why). A grid
at the shipped sizes leaves out none, and its stage is then the grid's own kernels. The hash grid's cells are twice
the reach wide, as the grid's (warpcloth/self_collision.py), and as many along each axis as span the mesh's rest
extent (:func:`~warpcloth.self_collision.hash_grid_cells`), so a grid as a mesh queries the same cells in the same
order. The CPU builds the hash grid every step too: the grid's neighbour list walks grid rows.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .diff.self_collision_pairs import PairStage
from .kernels.mesh_self_collision import mesh_candidate_pairs_kernel, mesh_self_collision_kernel
from .options import SolverOptions
from .self_collision import HashGridStage

__all__ = ["MeshHashGridStage", "MeshPairStage", "excluded_pairs", "make_mesh_self_collision_stage"]


def excluded_pairs(mesh, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """``(start, excluded)``: per vertex the vertices it never pushes (CSR, int32, each list sorted): those it shares
    a spring with whose rest distance is below ``reach``."""
    a = np.asarray(mesh.spring_a, dtype=np.int64)
    b = np.asarray(mesh.spring_b, dtype=np.int64)
    x = np.asarray(mesh.rest_positions, dtype=np.float64)
    close = np.linalg.norm(x[a] - x[b], axis=1) < reach
    i = np.concatenate([a[close], b[close]])
    j = np.concatenate([b[close], a[close]])
    pairs = np.unique(np.stack([i, j], axis=1), axis=0) if i.size else np.zeros((0, 2), dtype=np.int64)
    start = np.zeros(mesh.num_points + 1, dtype=np.int64)
    np.add.at(start, pairs[:, 0] + 1, 1)
    return np.cumsum(start).astype(np.int32), pairs[:, 1].astype(np.int32)


def make_mesh_self_collision_stage(model, options: SolverOptions, *, differentiable: bool = False):
    """``run(material, last, src, dst)`` of the self-collision stage of a mesh ``model`` (a
    :class:`~warpcloth.solver.DeviceModel` with a mesh): candidate pairs and pushes on the tape where
    ``differentiable``, else the hash grid stage."""
    start, excluded = excluded_pairs(model.mesh, 2.0 * model.scene.cloth.thickness)
    if differentiable:
        return MeshPairStage(model, start, excluded) if excluded.size else PairStage(model)
    return MeshHashGridStage(model, start, excluded, options.hash_grid_cells)


class MeshHashGridStage(HashGridStage):
    """``run(material, last, src, dst)``: the grid's hash grid stage (warpcloth/self_collision.py) over a mesh: its
    cells as many as span the mesh's rest extent, and where :func:`excluded_pairs` lists pairs (``start``,
    ``excluded``), kernels/mesh_self_collision.py's kernel in place of the grid's."""

    def __init__(self, model, start: np.ndarray, excluded: np.ndarray, cells_cap: int | None = None):
        rest = model.mesh.rest_positions
        super().__init__(model, cells_cap, span=float((rest.max(axis=0) - rest.min(axis=0)).max()))
        if excluded.size:
            self._collide = mesh_self_collision_kernel(model.dtype)
            self._model_inputs = (wp.array(start, dtype=wp.int32, device=model.device),
                                  wp.array(excluded, dtype=wp.int32, device=model.device))


class MeshPairStage(PairStage):
    """The differentiable solver's self-collision (warpcloth/diff/self_collision_pairs.py ``PairStage``), its
    candidate pairs listed by kernels/mesh_self_collision.py's kernel, which leaves out the excluded ones."""

    def __init__(self, model, start: np.ndarray, excluded: np.ndarray, **kwargs):
        super().__init__(model, **kwargs)
        self._model_inputs = (wp.array(start, dtype=wp.int32, device=model.device),
                              wp.array(excluded, dtype=wp.int32, device=model.device))

    def set_max_pairs(self, max_pairs: int) -> None:
        super().set_max_pairs(max_pairs)
        self._list_pairs = mesh_candidate_pairs_kernel(self._dtype, self.max_pairs)
