"""A mesh cloth's springs, masses and pins, built from its polygons by CS184's rules.

Springs (kinds of :data:`warpcloth.model.SPRING_KINDS`; rest lengths from the input shape):

- every edge of a face: **structural**;
- a quad: **shearing** along both of its diagonals, and **bending** from a vertex to the vertex two edges away
  along a straight line of edges. A line runs straight through a vertex from one edge to another where exactly
  two quads lie between them on one side and, on the other side, either two quads again (an interior vertex with
  four quads) or the boundary (a boundary vertex: a straight border, or the cut corner of an L). This is the grid's
  rule: a CS184 grid given as quads gets exactly CS184's springs (``(x-1, y)``, ``(x, y-1)``; ``(x-1, y-1)``,
  ``(x+1, y-1)``; ``(x-2, y)``, ``(x, y-2)``); an irregular vertex (three, five or more quads around it) bends no
  line through it;
- two triangles sharing an edge: a **bending** spring between the two vertices opposite that edge, at CS184's
  bending stiffness (``BENDING_KS_SCALE`` x ks). Bending, not shearing: a triangle's three structural edges already
  hold its shape in the plane, so the spring across the edge adds no in-plane stiffness a triangle lacks; what it
  resists is the fold about the edge. ``enable_shearing`` therefore concerns quads only;
- a polygon of five or more vertices is split into its fan of triangles (the mesh's ``triangles``) and follows the
  triangle rule, its fan's inner edges structural.

A pair of vertices joined by two rules (possible only on very small closed meshes) gets one spring, of the first
kind in the order structural, shearing, bending. Springs are listed in a fixed order: by their higher vertex index
``a``, then kind, then their other end ``b < a`` (CS184's grid lists each spring at its higher index too).
Every spring is in the list whether its kind is enabled or not, as on the grid: Provot's constraint holds all of
them, and the scene's ``enable_*`` flags choose which exert forces.

Masses (kg): ``"area"`` gives each vertex the share of each face it is a corner of (a third of a triangle, a quarter
of a quad: ``area / n`` of an n-gon, its area the sum of its fan triangles') times ``density``; ``"uniform"`` divides
``density`` x the mesh's area equally among its vertices, as CS184 does for its grid.
"""

from __future__ import annotations

import os

import numpy as np

from .cloth_mesh import ClothMesh, cloth_mesh_from_grid
from .mesh_io import PolygonMesh, check_cloth_mesh, fan_triangles, polygon_area, polygon_mesh, write_obj
from .model import ClothGrid, build_grid, grid_uvs
from .scene import MASS_MODES, MeshCloth, Scene, SceneError, parse_scene

__all__ = [
    "build_cloth_mesh",
    "cloth_mesh_from_polygons",
    "grid_quad_mesh",
    "mesh_scene_from_grid",
    "mesh_springs",
    "vertex_masses",
]

STRUCTURAL, SHEARING, BENDING = 0, 1, 2


def build_cloth_mesh(scene: Scene) -> ClothMesh:
    """The cloth of ``scene`` as a :class:`ClothMesh`: a mesh cloth by the rules above, a CS184 grid as
    :func:`warpcloth.cloth_mesh.cloth_mesh_from_grid` converts it (CS184's springs and order, uniform masses)."""
    c = scene.cloth
    if not isinstance(c, MeshCloth):
        return cloth_mesh_from_grid(build_grid(scene))
    return _cloth_mesh(c.geometry, c.density, c.mass, c.pinned_vertices)  # parse_scene checked the mesh and pins


def cloth_mesh_from_polygons(
    mesh: PolygonMesh, *, density: float, mass: str = "area", pinned: tuple[int, ...] | list[int] = ()
) -> ClothMesh:
    """A :class:`ClothMesh` of a polygon mesh: springs, masses and pins by the rules of this module.

    Args:
        mesh: the cloth, in its rest shape (checked with :func:`warpcloth.mesh_io.check_cloth_mesh`).
        density: kg per square unit.
        mass: ``"area"`` or ``"uniform"``.
        pinned: 0-based indices of the pinned vertices.

    Raises:
        MeshError: the mesh cannot be a cloth. SceneError: ``mass`` or a pinned index is not valid.
    """
    check_cloth_mesh(mesh)
    for i in pinned:
        if not 0 <= int(i) < mesh.num_points:
            raise SceneError(f"{mesh.where()}: pinned vertex {int(i)} is out of range: the mesh has "
                             f"{mesh.num_points} vertices (0 to {mesh.num_points - 1})")
    return _cloth_mesh(mesh, density, mass, pinned)


def _cloth_mesh(mesh: PolygonMesh, density: float, mass: str, pinned) -> ClothMesh:
    pins = np.zeros(mesh.num_points, dtype=bool)
    pins[np.asarray(pinned, dtype=np.int64)] = True
    a, b, kind = mesh_springs(mesh)
    tris, _ = fan_triangles(mesh.face_counts, mesh.face_indices)
    return ClothMesh(
        rest_positions=np.array(mesh.points, dtype=np.float64),
        spring_a=a,
        spring_b=b,
        spring_kind=kind,
        rest_length=np.linalg.norm(mesh.points[a] - mesh.points[b], axis=1),
        mass=vertex_masses(mesh, density, mass),
        pinned=pins,
        face_counts=np.array(mesh.face_counts, dtype=np.int64),
        face_indices=np.array(mesh.face_indices, dtype=np.int64),
        triangles=tris.astype(np.int32),
        uvs=None if mesh.uvs is None else np.array(mesh.uvs, dtype=np.float64),
    )


def vertex_masses(mesh: PolygonMesh, density: float, mode: str = "area") -> np.ndarray:
    """(N,) float64 kg per vertex: ``"area"`` (each vertex's share of its faces) or ``"uniform"`` (see above)."""
    if mode not in MASS_MODES:
        raise SceneError(f"{mesh.where()}: mass mode {mode!r}, expected one of {', '.join(MASS_MODES)}")
    area = polygon_area(mesh)
    if mode == "uniform":
        return np.full(mesh.num_points, density * area.sum() / mesh.num_points)
    share = np.repeat(area / mesh.face_counts, mesh.face_counts)
    return density * np.bincount(mesh.face_indices, weights=share, minlength=mesh.num_points)


def _spring_faces(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces the spring rules read: triangles and quads as they are, larger polygons as their fan triangles."""
    big = counts > 4
    if not big.any():
        return counts, indices
    face = np.repeat(np.arange(len(counts)), counts)
    keep = ~big[face]
    tris, tri_face = fan_triangles(counts, indices)
    tris = tris[big[tri_face]]
    # Kept faces first, then the fans: the rules do not depend on the order of the faces.
    return (np.concatenate([counts[~big], np.full(len(tris), 3, dtype=np.int64)]),
            np.concatenate([indices[keep], tris.ravel()]))


def mesh_springs(mesh: PolygonMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The springs of a (checked) polygon mesh by the rules of this module.

    Returns:
        ``(a, b, kind)``: (M,) int64 each, ``a > b`` the spring's ends, kind 0 structural, 1 shearing, 2 bending,
        sorted by ``a``, then kind, then ``b``.
    """
    n = mesh.num_points
    counts, idx = _spring_faces(mesh.face_counts, mesh.face_indices)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    face = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(len(idx)) - starts[face]
    size = counts[face]
    nxt_c = starts[face] + (local + 1) % size  # the next corner of each corner's face
    prv_c = starts[face] + (local - 1) % size
    nxt = idx[nxt_c]

    # Half-edge c runs from corner c to the next corner; its twin is the other face's half-edge on that edge.
    edge_key = np.minimum(idx, nxt) * n + np.maximum(idx, nxt)
    order = np.argsort(edge_key, kind="stable")
    twin = np.full(len(idx), -1, dtype=np.int64)
    pair = np.nonzero(edge_key[order][1:] == edge_key[order][:-1])[0]  # at most two per edge: a checked mesh
    twin[order[pair]], twin[order[pair + 1]] = order[pair + 1], order[pair]

    pieces = [(idx, nxt, STRUCTURAL)]
    quad = size == 4
    first_two = quad & (local < 2)
    pieces.append((idx[first_two], idx[starts[face] + (local + 2) % size][first_two], SHEARING))
    pieces += _straight_lines(idx, nxt_c, prv_c, twin, counts, face, quad, n)
    pieces.append(_across_edges(idx, prv_c, twin, face, size == 3, counts))
    a = np.concatenate([np.maximum(p, q) for p, q, _ in pieces])
    b = np.concatenate([np.minimum(p, q) for p, q, _ in pieces])
    kind = np.concatenate([np.full(len(p), k, dtype=np.int64) for p, _, k in pieces])
    keep = a != b
    a, b, kind = a[keep], b[keep], kind[keep]
    # One spring per pair, of its first kind.
    first = np.lexsort((kind, a * n + b))
    key = (a * n + b)[first]
    unique = first[np.concatenate([[True], key[1:] != key[:-1]])]
    a, b, kind = a[unique], b[unique], kind[unique]
    out = np.lexsort((b, kind, a))
    return a[out].astype(np.int64), b[out].astype(np.int64), kind[out].astype(np.int64)


def _other_neighbour(idx: np.ndarray, nxt_c: np.ndarray, prv_c: np.ndarray, t: np.ndarray, v: np.ndarray):
    """For half-edges ``t`` with ``v`` at one end, ``v``'s neighbour in t's face other than t's far end."""
    starts_at_v = idx[t] == v
    return np.where(starts_at_v, idx[prv_c[t]], idx[nxt_c[nxt_c[t]]])


def _straight_lines(idx, nxt_c, prv_c, twin, counts, face, quad, n):
    """Bending springs of quads: through each vertex where two quads lie between two of its edges on one side."""
    is_quad_face = counts == 4
    boundary = np.zeros(n, dtype=bool)
    open_edge = twin < 0
    boundary[idx[open_edge]] = True
    boundary[idx[nxt_c[open_edge]]] = True
    faces_at = np.bincount(idx, minlength=n)
    quads_at = np.bincount(idx[quad], minlength=n)
    # Through v: the boundary on the other side, or two more quads there (four quads around v, nothing else).
    straight = boundary | ((faces_at == 4) & (quads_at == 4))
    out = []
    # Across the edge to the next corner, and across the edge from the previous one: both ways round v, so that the
    # faces' winding need not agree.
    for edge, near in ((np.arange(len(idx)), idx[prv_c]), (prv_c, idx[nxt_c])):
        t = twin[edge]
        ok = quad & (t >= 0) & straight[idx]
        ok[ok] &= is_quad_face[face[t[ok]]]
        far = _other_neighbour(idx, nxt_c, prv_c, t[ok], idx[ok])
        out.append((near[ok], far, BENDING))
    return out


def _across_edges(idx, prv_c, twin, face, triangle, counts):
    """Bending springs of triangles: the two vertices opposite each edge two triangles share."""
    t = twin
    ok = triangle & (t >= 0)
    ok[ok] &= counts[face[t[ok]]] == 3
    return idx[prv_c[ok]], idx[prv_c[t[ok]]], BENDING


def grid_quad_mesh(grid: ClothGrid) -> PolygonMesh:
    """A CS184 grid as a quad mesh: its rest positions and UVs, one quad per cell.

    Cell ``(x, y)`` with A = (x, y), B = (x + 1, y), C = (x, y + 1), D = (x + 1, y + 1) is the quad (B, A, C, D),
    whose fan triangles (B, A, C) and (B, C, D) are CS184's (:func:`warpcloth.model.grid_triangles`), wound alike.
    """
    nw, nh = grid.nw, grid.nh
    x, y = np.meshgrid(np.arange(nw - 1), np.arange(nh - 1))
    a = (y * nw + x).ravel()
    quads = np.stack([a + 1, a, a + nw, a + nw + 1], axis=1)
    return polygon_mesh(grid.rest_positions, np.full(len(quads), 4), quads.ravel(), uvs=grid_uvs(nw, nh),
                        source="<grid>")


def mesh_scene_from_grid(scene: Scene, path: str | os.PathLike) -> Scene:
    """``scene`` with its CS184 grid written as a quad-mesh OBJ at ``path`` and named as a mesh cloth: the same
    material, ``"mass": "uniform"``, the grid's pins as vertex indices, the same colliders and simulation.

    The density is the one that gives CS184's mass per point on the mesh's own area (a vertical cloth's z offsets
    make that area slightly larger than width x height), so that the two scenes hold the same masses."""
    grid = build_grid(scene)
    mesh = grid_quad_mesh(grid)
    write_obj(path, mesh)
    c = scene.cloth
    data = scene.to_dict()
    data["cloth"] = {
        "mesh": os.path.abspath(os.fspath(path)),
        "ks": c.ks,
        "density": grid.mass * grid.num_points / float(polygon_area(mesh).sum()),
        "damping": c.damping,
        "thickness": c.thickness,
        "enable_structural": c.enable_structural,
        "enable_shearing": c.enable_shearing,
        "enable_bending": c.enable_bending,
        "mass": "uniform",
        "pinned_vertices": list(c.pinned_indices),
    }
    return parse_scene(data, source=scene.source)
