"""The self-collision stage of a mesh cloth: the grid's pushes over a hash grid, on the CPU and on CUDA.

Which pairs push is CS184's rule, every other vertex within ``2 * thickness``, less the pairs the mesh joins by a
spring that are within that reach at rest (:func:`excluded_pairs`, kernels/mesh_self_collision.py says why). A grid
at the shipped sizes leaves out none, and its stage is then the grid's own kernels. The hash grid's cells are twice
the reach wide, as the grid's (warpcloth/self_collision.py), and as many along each axis as span the mesh's rest
extent (:func:`~warpcloth.self_collision.hash_grid_cells`), so a grid as a mesh queries the same cells in the same
order. On the CPU, where a hash grid built every step would cost several times the rest of the step, a list of
each vertex's neighbours within reach plus a skin is kept over steps and rebuilt only when the masses may have
moved past it (:class:`MeshNeighbourListStage`; the grid's neighbour list walks grid rows).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .diff.self_collision_pairs import PairStage
from .kernels.launch import CachedLaunch
from .kernels.mesh_self_collision import (
    lead_kernel,
    listed_pushes_kernel,
    mesh_candidate_pairs_kernel,
    mesh_self_collision_kernel,
    stale_list_kernel,
)
from .options import SolverOptions
from .self_collision import LEAD_SHARE, SKIN, HashGridStage, hash_grid_cells

__all__ = ["MeshHashGridStage", "MeshNeighbourListStage", "MeshPairStage", "excluded_pairs",
           "make_mesh_self_collision_stage", "resolves_colliders"]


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
    ``differentiable``, else on CUDA the hash grid stage, on the CPU a neighbour list kept over steps, which also
    resolves the scene's plane and sphere (:func:`resolves_colliders`)."""
    start, excluded = excluded_pairs(model.mesh, 2.0 * model.scene.cloth.thickness)
    if differentiable:
        return MeshPairStage(model, start, excluded) if excluded.size else PairStage(model)
    if model.device.is_cuda:
        return MeshHashGridStage(model, start, excluded, options.hash_grid_cells)
    return MeshNeighbourListStage(model, start, excluded, options, collide=True)


def resolves_colliders(model, *, differentiable: bool = False) -> bool:
    """Whether :func:`make_mesh_self_collision_stage`'s stage for ``model`` resolves the plane and the sphere itself
    (the CPU's forward stage, as the grid's does), so that the step launches no passes of their own for them."""
    return not differentiable and not model.device.is_cuda


def rest_span(model) -> float:
    """The mesh's extent at rest along its longest axis, scene units (what a hash grid must span)."""
    rest = model.mesh.rest_positions
    return float((rest.max(axis=0) - rest.min(axis=0)).max())


class MeshHashGridStage(HashGridStage):
    """``run(material, last, src, dst)``: the grid's hash grid stage (warpcloth/self_collision.py) over a mesh: its
    cells as many as span the mesh's rest extent, and where :func:`excluded_pairs` lists pairs (``start``,
    ``excluded``), kernels/mesh_self_collision.py's kernel in place of the grid's."""

    def __init__(self, model, start: np.ndarray, excluded: np.ndarray, cells_cap: int | None = None):
        super().__init__(model, cells_cap, span=rest_span(model))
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


class MeshNeighbourListStage:
    """``run(material, last, src, dst)``: self-collision over a list of each vertex's neighbours within ``reach +
    skin`` kept over steps (CPU).

    Each call checks whether the list may miss a pair within reach (kernels/mesh_self_collision.py
    ``stale_list_kernel``) and, if so, rebuilds it from ``src``'s positions through a hash grid (``wp.capture_if``:
    a host decision when launching directly, a conditional node in a captured graph); the first call always builds.
    A hash grid rebuilt every step, as on CUDA, costs the CPU several times the rest of the step. A build lists the
    pairs where the vertices will be some steps on (``SolverOptions.neighbour_list_lead`` at most), as the grid's
    does (warpcloth/self_collision.py), so that a list lasts longer while the cloth keeps its motion. The list leaves
    out the excluded pairs (:func:`excluded_pairs`); a vertex with more neighbours than
    ``SolverOptions.neighbour_list_capacity`` finds them in the build's hash grid each step. ``collide``: the same
    pass then resolves the scene's plane and sphere (the stages CS184 runs next), as the grid's CPU stage does.

    Attributes:
        builds: list builds so far, counted on the host (launches made directly; graph replays are not counted).
    """

    def __init__(self, model, start: np.ndarray, excluded: np.ndarray, options: SolverOptions, *,
                 collide: bool = False):
        scene, dtype, dev = model.scene, model.dtype, model.device
        self.model = model
        self.n = model.num_points
        dim = model.copies * self.n
        reach = 2.0 * scene.cloth.thickness
        skin = SKIN * reach
        # A hair more than reach + skin, so that rounding never loses a pair the bound promises.
        radius = (reach + skin) * (1.0 + 1e-5)
        self.cell_width = 2.0 * radius  # a query of the radius spans at most 2 x 2 x 2 cells
        cells = hash_grid_cells(rest_span(model) / self.cell_width, dim, options.hash_grid_cells)
        self.grid = wp.HashGrid(cells, cells, cells, device=dev)
        self.grid.reserve(dim)
        self.capacity = options.neighbour_list_capacity
        self.builds = 0
        with wp.ScopedDevice(dev):
            self._excluded = (wp.array(start, dtype=wp.int32), wp.array(excluded if excluded.size else [0],
                                                                        dtype=wp.int32))
            self.neighbours = wp.zeros((dim, self.capacity), dtype=wp.int32)
            self.count = wp.zeros(dim, dtype=wp.int32)
            # Before the first build: positions 1000 units apart, so that the first check finds the list stale.
            spread = np.zeros((dim, 3))
            spread[:, 0] = 1000.0 * np.arange(dim)
            self.x_built = wp.array(spread, dtype=model.vec3)
            self.points32 = wp.empty(dim, dtype=wp.vec3)  # the build's positions, as the hash grid takes them
            self.stale = wp.zeros(1, dtype=wp.int32)
            self.most_found = wp.zeros(1, dtype=wp.int32)  # the most neighbours a vertex had at a build
        self._skin, self._radius = dtype(skin), dtype(radius)
        self._thickness = dtype(scene.cloth.thickness)
        self._inv_substeps = dtype(1.0 / scene.simulation.simulation_steps)
        self._check = CachedLaunch(stale_list_kernel(dtype), 1, dev)
        self._steps_ahead, self._lead_limit = dtype(options.neighbour_list_lead), dtype(LEAD_SHARE * skin)
        self._lead = CachedLaunch(lead_kernel(dtype), 1, dev)
        self._list = CachedLaunch(mesh_candidate_pairs_kernel(dtype, self.capacity), dim, dev)
        self._push = CachedLaunch(listed_pushes_kernel(dtype, self.capacity, plane=collide and scene.plane is not None,
                                                       sphere=collide and scene.sphere is not None), model.copies, dev)

    def build(self, x: wp.array, v: wp.array) -> None:
        """Lists each free vertex's neighbours within reach + skin where the vertices will be some steps on at
        their displacements per step ``v`` (kernels/mesh_self_collision.py ``lead_kernel``)."""
        self.builds += 1
        self._lead(self._steps_ahead, self._lead_limit, x, v, self.x_built, self.points32)
        self.grid.build(self.points32, self.cell_width)
        self._list(self.n, self.grid.id, self.model.pinned, self._radius, *self._excluded, self.points32,
                   self.x_built, self.neighbours, self.count, self.most_found)

    def __call__(self, mat, last, src, dst) -> None:
        self._check(self._skin, self.x_built, src.x, self.stale)
        wp.capture_if(self.stale, on_true=self.build, x=src.x, v=src.v)
        self._push(self.n, self.grid.id, self.model.pinned, self._thickness, self._radius, self._inv_substeps,
                   *self._excluded, self.model.colliders, mat.plane_friction, mat.sphere_friction, self.neighbours,
                   self.count, self.points32, last.x, src.x, src.v, dst.x, dst.v)
