"""Surface geometry that both the USD export and the renderer need: vertex normals and the plane's drawn square."""

from __future__ import annotations

import numpy as np

__all__ = ["PLANE_HALF_SIZE", "plane_square", "vertex_normals"]

# CS184 draws a plane as a square reaching 2 scene units from its point along both in-plane axes.
PLANE_HALF_SIZE = 2.0


def vertex_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals: the sum of the unnormalised face normals around each vertex, normalised.

    Args:
        positions: (V, 3) vertex positions.
        triangles: (T, 3) vertex indices.

    Returns:
        (V, 3) float64 unit normals; a vertex with no area around it gets (0, 1, 0).
    """
    p = np.asarray(positions, dtype=np.float64)
    face = np.cross(p[triangles[:, 1]] - p[triangles[:, 0]], p[triangles[:, 2]] - p[triangles[:, 0]])
    normals = np.zeros_like(p)
    for k in range(3):
        for axis in range(3):
            normals[:, axis] += np.bincount(triangles[:, k], weights=face[:, axis], minlength=len(p))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.where(length > 1e-20, normals / np.maximum(length, 1e-20), np.array([0.0, 1.0, 0.0]))


def plane_square(point, normal, half_size: float = PLANE_HALF_SIZE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The square CS184 draws for a plane: its unit normal, in-plane axes and corners.

    Returns:
        ``(n, axes, corners)``: the unit normal (3,), the in-plane axes (2, 3) with ``(axes[0], axes[1], n)``
        right-handed, and the corners (4, 3) at ``point + half_size * (+-axes[0] +- axes[1])`` in the order
        (-, -), (+, -), (-, +), (+, +).
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    # CS184's in-plane axis; any vector not parallel to n would do.
    parallel = np.array([n[1] - n[2], n[2] - n[0], n[0] - n[1]])
    if np.linalg.norm(parallel) < 1e-9:  # n along (1, 1, 1) / sqrt(3)
        parallel = np.cross(n, [1.0, 0.0, 0.0])
    parallel /= np.linalg.norm(parallel)
    cross = np.cross(n, parallel)
    signs = np.array([[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]])
    corners = np.asarray(point, dtype=np.float64) + half_size * (signs[:, :1] * parallel + signs[:, 1:] * cross)
    return n, np.stack([parallel, cross]), corners
