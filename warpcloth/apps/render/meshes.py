"""Triangle meshes of what is drawn: the cloth (a grid or any polygon mesh, rebuilt from positions each frame), the
sphere, the plane and the mesh colliders.

Every mesh carries what the materials need: positions, area-weighted normals, UVs and the two surface derivatives
``dP/du`` and ``dP/dv`` that span the tangent frame of bump mapping. Triangles wind counter-clockwise seen from the
side their normal points to, so ``gl_FrontFacing`` tells which side of the cloth the eye sees.

A mesh cloth or collider is drawn from its polygons' fan triangles (:func:`surface_mesh`): normals per vertex from
the triangles (a collider's kept sharp across creases of more than :data:`COLLIDER_CREASE_DEGREES`), its texture
coordinates per vertex or per face corner (a vertex on a UV seam is drawn once per side of the seam), and where it
has none, :func:`planar_uvs`: its rest shape projected onto the plane of its two longest principal axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry import PLANE_HALF_SIZE, crease_normals, plane_square, vertex_normals
from ...model import SPRING_DIRECTIONS, SPRING_KINDS, grid_springs, grid_triangles, grid_uvs
from .errors import RenderInputError, finite_points

__all__ = [
    "COLLIDER_CREASE_DEGREES",
    "Mesh",
    "check_drawable",
    "cloth_mesh",
    "collider_surface",
    "grid_triangles",
    "grid_uvs",
    "mesh_cloth_surface",
    "mesh_spring_pairs",
    "planar_uvs",
    "plane_quad",
    "spring_pairs",
    "surface_mesh",
    "uv_sphere",
    "vertex_normals",
]

# CS184 draws the sphere slightly smaller than it collides, so the cloth resting on it never dips into it on screen.
SPHERE_DRAW_SCALE = 0.92
# A collider (a table, a box, a chair) has edges meant to be sharp: faces meeting at more than this are shaded as
# an edge, not smoothed into one another. Surfaces of revolution and bodies tessellated at 45 degrees or finer stay
# smooth. A cloth is shaded smooth everywhere: its folds are its shape, not edges.
COLLIDER_CREASE_DEGREES = 50.0


@dataclass(frozen=True)
class Mesh:
    """An indexed triangle mesh in world space.

    Attributes:
        positions: (V, 3) float32, scene units.
        normals: (V, 3) float32, unit.
        uvs: (V, 2) float32.
        dp_du: (V, 3) float32, scene units per unit of u (the tangent of bump mapping).
        dp_dv: (V, 3) float32, scene units per unit of v.
        triangles: (T, 3) int32 vertex indices, counter-clockwise about the normal.
    """

    positions: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    dp_du: np.ndarray
    dp_dv: np.ndarray
    triangles: np.ndarray

    def interleaved(self) -> np.ndarray:
        """(V, 14) float32 rows ``position, normal, uv, dp_du, dp_dv`` for one vertex buffer."""
        return np.hstack([self.positions, self.normals, self.uvs, self.dp_du, self.dp_dv]).astype(np.float32)


def check_drawable(mesh: Mesh, option: str) -> None:
    """Refuses a mesh the renderer would draw as nothing or as garbage, naming it as ``option``.

    A mesh with no triangles draws nothing (an image of the background, with no error), and a NaN or infinite
    vertex makes its triangles vanish or streak across the image; an index past the vertices reads whatever the
    driver has there.

    Raises:
        RenderInputError: no triangles, triangles not (T, 3) vertex indices, or a vertex attribute not finite.
    """
    triangles = np.asarray(mesh.triangles)
    if triangles.ndim != 2 or triangles.shape[1] != 3 or len(triangles) == 0:
        raise RenderInputError(
            option,
            f"mesh has no triangles (triangles of shape {triangles.shape}); accepted: a (T, 3) array of vertex "
            "indices with T >= 1",
        )
    vertices = len(mesh.positions)
    if triangles.min() < 0 or triangles.max() >= vertices:
        raise RenderInputError(
            option,
            f"triangle indices run from {triangles.min()} to {triangles.max()}; accepted: 0 to {vertices - 1}, "
            "the mesh's vertices",
        )
    for name in ("positions", "normals", "uvs", "dp_du", "dp_dv"):
        values = np.asarray(getattr(mesh, name))
        if len(values) != vertices:
            raise RenderInputError(option, f"mesh has {len(values)} {name} for {vertices} vertices; accepted: one each")
        finite = np.isfinite(values.reshape(vertices, -1)).all(axis=1)
        if not finite.all():
            raise RenderInputError(
                option,
                f"{int((~finite).sum())} of {vertices} vertices have NaN or infinite {name}; accepted: finite values",
            )


def cloth_mesh(positions: np.ndarray, nw: int, nh: int) -> Mesh:
    """The cloth surface at one frame, with ``uv = (x / (nw - 1), y / (nh - 1))`` as CS184.

    Args:
        positions: (nw * nh, 3) point positions, index ``y * nw + x``.
        nw: grid points along the width (at least 2).
        nh: grid points along the height (at least 2).
    """
    if nw < 2 or nh < 2:
        raise ValueError(f"a cloth mesh needs at least 2 x 2 points, got {nw} x {nh}")
    p = finite_points(positions)
    if p.shape != (nw * nh, 3):
        raise RenderInputError(
            "positions", f"must have shape ({nw * nh}, 3) for a {nw} x {nh} cloth, got shape {p.shape}"
        )
    triangles = grid_triangles(nw, nh)
    grid = p.reshape(nh, nw, 3)
    # Derivatives by finite differences on the grid: u runs along x (columns), v along y (rows).
    dp_du = np.gradient(grid, axis=1) * (nw - 1)
    dp_dv = np.gradient(grid, axis=0) * (nh - 1)
    return Mesh(
        positions=p.astype(np.float32),
        normals=vertex_normals(p, triangles).astype(np.float32),
        uvs=grid_uvs(nw, nh).astype(np.float32),
        dp_du=dp_du.reshape(-1, 3).astype(np.float32),
        dp_dv=dp_dv.reshape(-1, 3).astype(np.float32),
        triangles=triangles,
    )


def uv_sphere(origin: tuple, radius: float, num_lat: int = 40, num_lon: int = 40) -> Mesh:
    """A latitude-longitude sphere, CS184's ``-a`` (latitude) and ``-o`` (longitude) resolution.

    ``u = longitude / 2 pi`` (0 facing +z), ``v = colatitude / pi`` (0 at the top); the seam and the poles repeat
    vertices so the UVs stay continuous.
    """
    if num_lat < 2 or num_lon < 3:
        raise RenderInputError(
            "sphere_resolution", f"got {num_lat} x {num_lon}; accepted: at least 2 latitudes and 3 longitudes"
        )
    theta = np.linspace(0.0, np.pi, num_lat + 1)  # colatitude
    phi = np.linspace(0.0, 2.0 * np.pi, num_lon + 1)
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    direction = np.stack([np.sin(tt) * np.sin(pp), np.cos(tt), np.sin(tt) * np.cos(pp)], axis=-1)
    # dP/du shrinks to zero at the poles; the first ring's length keeps the tangent frame defined there.
    ring = np.maximum(np.sin(tt), np.sin(np.pi / num_lat))
    dp_du = 2.0 * np.pi * radius * ring[..., None] * np.stack([np.cos(pp), np.zeros_like(pp), -np.sin(pp)], -1)
    dp_dv = np.pi * radius * np.stack([np.cos(tt) * np.sin(pp), -np.sin(tt), np.cos(tt) * np.cos(pp)], -1)
    i, j = np.meshgrid(np.arange(num_lat), np.arange(num_lon), indexing="ij")
    a = (i * (num_lon + 1) + j).ravel()
    b, c = a + 1, a + num_lon + 1
    d = c + 1
    # Counter-clockwise seen from outside; the pole rows' degenerate halves are dropped.
    top = np.stack([a, c, b], 1)[i.ravel() > 0]
    bottom = np.stack([b, c, d], 1)[i.ravel() < num_lat - 1]
    u = pp / (2.0 * np.pi)
    # One u for every copy of a pole, so displacement moves the copies together and the pole stays closed.
    u[0, :] = u[-1, :] = 0.5
    v = tt / np.pi
    return Mesh(
        positions=(np.asarray(origin) + radius * direction).reshape(-1, 3).astype(np.float32),
        normals=direction.reshape(-1, 3).astype(np.float32),
        uvs=np.stack([u.ravel(), v.ravel()], 1).astype(np.float32),
        dp_du=dp_du.reshape(-1, 3).astype(np.float32),
        dp_dv=dp_dv.reshape(-1, 3).astype(np.float32),
        triangles=np.concatenate([top, bottom]).astype(np.int32),
    )


def plane_quad(point: tuple, normal: tuple, half_size: float = PLANE_HALF_SIZE) -> Mesh:
    """The square CS184 draws for a plane, with one texture repeat per scene unit."""
    n, (parallel, cross), p = plane_square(point, normal, half_size)
    corners = np.array([[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]])  # (along parallel, along cross)
    # (parallel, cross, n) is right-handed, so (0, 1, 3) and (0, 3, 2) are counter-clockwise about n.
    triangles = np.array([[0, 1, 3], [0, 3, 2]], dtype=np.int32)
    return Mesh(
        positions=p.astype(np.float32),
        normals=np.tile(n, (4, 1)).astype(np.float32),
        uvs=((corners + 1.0) * half_size).astype(np.float32),
        dp_du=np.tile(parallel, (4, 1)).astype(np.float32),
        dp_dv=np.tile(cross, (4, 1)).astype(np.float32),
        triangles=triangles,
    )


def spring_pairs(nw: int, nh: int) -> dict[str, np.ndarray]:
    """The springs of an ``nw`` x ``nh`` grid by type, in the solver's layout (see :mod:`warpcloth.model`).

    Returns:
        ``{"structural": (M, 2), "shearing": (M, 2), "bending": (M, 2)}`` int32 point index pairs.
    """
    pairs: dict[str, list] = {kind: [] for kind in SPRING_KINDS}
    for (_, _, kind), (i, j) in zip(SPRING_DIRECTIONS, grid_springs(nw, nh)):
        pairs[SPRING_KINDS[kind]].append(np.stack([i, j], 1))
    return {kind: np.concatenate(p).astype(np.int32) for kind, p in pairs.items()}


def planar_uvs(points: np.ndarray) -> np.ndarray:
    """Texture coordinates for a mesh that has none: its points projected along the axis (x, y or z) in which their
    bounding box is thinnest, onto the other two in order (a horizontal cloth: ``u`` along x, ``v`` along z), one
    unit of u and v per the longer side of the box in that plane (so the texture's squares stay square), from 0.

    Args:
        points: (V, 3) positions: the rest shape, so that the texture stays on the surface as it moves.

    Returns:
        (V, 2) float64.
    """
    p = np.asarray(points, dtype=np.float64)
    extent = np.ptp(p, axis=0)
    kept = [axis for axis in range(3) if axis != int(np.argmin(extent))]
    uv = p[:, kept] - p[:, kept].min(axis=0)
    return uv / max(float(extent[kept].max()), 1e-300)


def surface_mesh(
    positions: np.ndarray,
    triangles: np.ndarray,
    corner_uvs: np.ndarray,
    crease_degrees: float | None = None,
) -> Mesh:
    """A drawable mesh of any triangles, with texture coordinates per triangle corner.

    Corners of one vertex that agree in their texture coordinates and (with ``crease_degrees``) in their normal's
    smoothing group become one drawn vertex; a vertex on a UV seam or a crease becomes one per side. Normals are
    area-weighted over each vertex's triangles (:func:`~warpcloth.geometry.vertex_normals`; across smooth edges only,
    :func:`~warpcloth.geometry.crease_normals`, where ``crease_degrees`` is given); ``dP/du`` and ``dP/dv`` are
    each triangle's (from its edges and their UV differences), area-weighted over the triangles of each drawn
    vertex; where no triangle's UVs span a plane (a vertex whose triangles are all flat in UV), ``dP/du`` is a
    direction across the normal and ``dP/dv`` the one across both, of the mesh's typical lengths.

    Args:
        positions: (V, 3) vertex positions, scene units.
        triangles: (T, 3) vertex indices.
        corner_uvs: (T, 3, 2) texture coordinates of each triangle corner.
        crease_degrees: break the normals across edges sharper than this (degrees); None shades smooth.
    """
    p = finite_points(positions)
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    uv = np.asarray(corner_uvs, dtype=np.float64).reshape(-1, 3, 2)
    if crease_degrees is None:
        groups, group_normals = tris, vertex_normals(p, tris)
    else:
        groups, group_normals = crease_normals(p, tris, crease_degrees)
    # One drawn vertex per distinct (group, u, v): the UVs compared by their bits, as given.
    bits = np.ascontiguousarray(uv.reshape(-1, 2)).view(np.int64)
    keys = np.concatenate([groups.reshape(-1, 1), bits], axis=1)
    _, first, drawn = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    drawn = drawn.reshape(-1, 3)
    vertex = tris.ravel()[first]
    out_p = p[vertex]
    out_uv = uv.reshape(-1, 2)[first]
    dp_du, dp_dv = _uv_derivatives(out_p, drawn, out_uv, group_normals[groups.ravel()[first]])
    return Mesh(
        positions=out_p.astype(np.float32),
        normals=group_normals[groups.ravel()[first]].astype(np.float32),
        uvs=out_uv.astype(np.float32),
        dp_du=dp_du.astype(np.float32),
        dp_dv=dp_dv.astype(np.float32),
        triangles=drawn.astype(np.int32),
    )


def _uv_derivatives(p: np.ndarray, tris: np.ndarray, uv: np.ndarray, normals: np.ndarray):
    """Per-vertex ``dP/du`` and ``dP/dv``: each triangle's solves ``[e1 e2] = [dP/du dP/dv] [duv1 duv2]``."""
    e1, e2 = p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]]
    d1, d2 = uv[tris[:, 1]] - uv[tris[:, 0]], uv[tris[:, 2]] - uv[tris[:, 0]]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    scale = np.maximum(np.abs(d1).max(axis=1), np.abs(d2).max(axis=1)) ** 2
    ok = np.abs(det) > 1e-12 * np.maximum(scale, 1e-300)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    du = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv
    dv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv
    weight = np.where(ok, area, 0.0)
    out_u, out_v, total = np.zeros_like(p), np.zeros_like(p), np.zeros(len(p))
    for k in range(3):
        np.add.at(out_u, tris[:, k], du * weight[:, None])
        np.add.at(out_v, tris[:, k], dv * weight[:, None])
        np.add.at(total, tris[:, k], weight)
    has = total > 0.0
    out_u[has] /= total[has, None]
    out_v[has] /= total[has, None]
    if not has.all():
        typical = float(np.median(np.linalg.norm(du[ok], axis=1))) if ok.any() else 1.0
        n = normals[~has]
        across = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
        t = np.cross(n, across)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
        out_u[~has] = typical * t
        out_v[~has] = typical * np.cross(n, t)
    return out_u, out_v


def _fan_corners(face_counts: np.ndarray) -> np.ndarray:
    """(T, 3) indices into a mesh's face corners of each of its fan triangles (as warpcloth.mesh_io splits them)."""
    from ...mesh_io import fan_triangles

    counts = np.asarray(face_counts, dtype=np.int64)
    return fan_triangles(counts, np.arange(int(counts.sum())))[0]


def mesh_cloth_surface(positions: np.ndarray, geometry) -> Mesh:
    """A mesh cloth at one frame: its polygons' fan triangles, smooth normals, its UVs (per vertex, or per corner
    where it has seams) or, where it has none, :func:`planar_uvs` of its rest shape.

    Args:
        positions: (N, 3) vertex positions, scene units.
        geometry: the cloth's :class:`~warpcloth.mesh_io.PolygonMesh` (``scene.cloth.geometry``): its faces, UVs
            and rest points.
    """
    p = finite_points(positions)
    if p.shape != (geometry.num_points, 3):
        raise RenderInputError(
            "positions", f"must have shape ({geometry.num_points}, 3) for the mesh cloth's {geometry.num_points} "
            f"vertices, got shape {p.shape}"
        )
    corners = _fan_corners(geometry.face_counts)
    tris = np.asarray(geometry.face_indices, dtype=np.int64)[corners]
    if geometry.uvs is not None:
        corner_uvs = np.asarray(geometry.uvs)[tris]
    elif geometry.corner_uvs is not None:
        corner_uvs = np.asarray(geometry.corner_uvs)[corners]
    else:
        corner_uvs = planar_uvs(geometry.points)[tris]
    return surface_mesh(p, tris, corner_uvs)


def collider_surface(geometry, frame: int = 0, inset: float = 0.0) -> Mesh:
    """A mesh collider at one frame (:class:`~warpcloth.mesh_colliders.ColliderGeometry`): its triangles, normals
    sharp across creases of more than :data:`COLLIDER_CREASE_DEGREES`, :func:`planar_uvs` of its frame-0 shape.

    Args:
        geometry: the collider's triangles and frames.
        frame: the frame whose pose is drawn (a moving collider's; the last one's after it stops).
        inset: scene units each vertex is moved in along its smooth normal. A cloth resting on a curved collider
            touches it at its vertices, and its flat triangles between them cut through the curve, so the collider
            would show through the cloth; drawn slightly inside itself, it does not (CS184 draws its sphere at 0.92
            of its radius for the same reason). Only a closed collider, whose normals point out, is moved.
    """
    tris = np.asarray(geometry.triangles, dtype=np.int64)
    uvs = planar_uvs(geometry.points_at(0))
    points = geometry.points_at(frame)
    if inset > 0.0 and geometry.closed:
        points = points - inset * _angle_weighted_normals(points, tris)
    return surface_mesh(points, tris, uvs[tris], COLLIDER_CREASE_DEGREES)


def _angle_weighted_normals(p: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Vertex normals weighted by each triangle's angle at the vertex: independent of how the faces around it are
    split into triangles, so moving a box's corners along them keeps its faces flat."""
    out = np.zeros_like(p)
    face = np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])
    unit = face / np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-300)
    for k in range(3):
        a = p[tris[:, (k + 1) % 3]] - p[tris[:, k]]
        b = p[tris[:, (k + 2) % 3]] - p[tris[:, k]]
        angle = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))
        np.add.at(out, tris[:, k], unit * angle[:, None])
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def mesh_spring_pairs(geometry) -> dict[str, np.ndarray]:
    """The springs of a mesh cloth by type (:func:`warpcloth.mesh_model.mesh_springs`), as :func:`spring_pairs`."""
    from ...mesh_model import mesh_springs

    a, b, kind = mesh_springs(geometry)
    ends = np.stack([a, b], axis=1).astype(np.int32)
    return {name: ends[kind == k] for k, name in enumerate(SPRING_KINDS)}
