"""Surface geometry that both the USD export and the renderer need: vertex normals, normals kept sharp across creases,
and the plane's drawn square."""

from __future__ import annotations

import numpy as np

__all__ = ["PLANE_HALF_SIZE", "crease_normals", "plane_square", "vertex_normals"]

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


def crease_normals(positions: np.ndarray, triangles: np.ndarray, crease_degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted normals that stay smooth across an edge whose two faces meet at less than ``crease_degrees``
    and break across a sharper one: each vertex's corners split into the groups that smooth edges join, and each
    group has its own normal (a box shows six flat faces, a cylinder a smooth side and flat caps).

    Args:
        positions: (V, 3) vertex positions.
        triangles: (T, 3) vertex indices.
        crease_degrees: the angle between two faces' normals from which their shared edge is a crease; 180 or
            more gives :func:`vertex_normals`' normals.

    Returns:
        ``(groups, normals)``: (T, 3) int64, each triangle corner's group, and (G, 3) float64 unit normals of the
        groups; a group with no area gets (0, 1, 0).
    """
    p = np.asarray(positions, dtype=np.float64)
    tris = np.asarray(triangles, dtype=np.int64)
    face = np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])
    unit = face / np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-300)
    # Half-edges (triangle t, corner k) from corner k to corner k + 1; an edge's two half-edges sort together.
    start, end = tris, np.roll(tris, -1, axis=1)
    key = (np.minimum(start, end) * len(p) + np.maximum(start, end)).ravel()
    order = np.argsort(key, kind="stable")
    pair = np.nonzero(key[order][1:] == key[order][:-1])[0]
    h1, h2 = order[pair], order[pair + 1]
    t1, t2 = h1 // 3, h2 // 3
    smooth = np.einsum("ij,ij->i", unit[t1], unit[t2]) > np.cos(np.radians(min(crease_degrees, 180.0))) - 1e-12
    h1, h2, t1, t2 = h1[smooth], h2[smooth], t1[smooth], t2[smooth]
    # Join the corners at each end of a smooth edge: the corner of t1 at vertex v with the corner of t2 at v.
    joins = []
    for here in (h1, t1 * 3 + (h1 % 3 + 1) % 3):  # the edge's two ends, as corners of t1
        v = tris.ravel()[here]
        other = t2[:, None] * 3 + np.arange(3)
        match = other[tris.ravel()[other] == v[:, None]]
        joins.append(np.stack([here, match], axis=1))
    joins = np.concatenate(joins) if joins else np.zeros((0, 2), dtype=np.int64)
    label = np.arange(tris.size)
    while True:  # the smallest corner index of each connected set of corners, by propagation and pointer jumps
        low = np.minimum(label[joins[:, 0]], label[joins[:, 1]])
        new = label.copy()
        np.minimum.at(new, joins[:, 0], low)
        np.minimum.at(new, joins[:, 1], low)
        new = new[new]
        if np.array_equal(new, label):
            break
        label = new
    groups_of, groups = np.unique(label, return_inverse=True)
    summed = np.zeros((len(groups_of), 3))
    for axis in range(3):
        summed[:, axis] = np.bincount(groups, weights=np.repeat(face[:, axis], 3), minlength=len(groups_of))
    length = np.linalg.norm(summed, axis=1, keepdims=True)
    normals = np.where(length > 1e-20, summed / np.maximum(length, 1e-20), np.array([0.0, 1.0, 0.0]))
    return groups.reshape(-1, 3).astype(np.int64), normals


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
