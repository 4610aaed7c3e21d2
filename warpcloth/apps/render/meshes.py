"""Triangle meshes of what is drawn: the cloth grid (rebuilt from positions each frame), the sphere and the plane.

Every mesh carries what the materials need: positions, area-weighted normals, UVs and the two surface derivatives
``dP/du`` and ``dP/dv`` that span the tangent frame of bump mapping. Triangles wind counter-clockwise seen from the
side their normal points to, so ``gl_FrontFacing`` tells which side of the cloth the eye sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry import PLANE_HALF_SIZE, plane_square, vertex_normals
from ...model import SPRING_DIRECTIONS, SPRING_KINDS, grid_springs, grid_triangles, grid_uvs
from .errors import RenderInputError, finite_points

__all__ = [
    "Mesh",
    "check_drawable",
    "cloth_mesh",
    "grid_triangles",
    "grid_uvs",
    "plane_quad",
    "spring_pairs",
    "uv_sphere",
    "vertex_normals",
]

# CS184 draws the sphere slightly smaller than it collides, so the cloth resting on it never dips into it on screen.
SPHERE_DRAW_SCALE = 0.92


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
