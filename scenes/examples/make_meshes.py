"""Writes the mesh examples' OBJ files and scene files into this folder: ``python scenes/examples/make_meshes.py``.

Every mesh is made here from formulas (no third-party asset), so the files can be regenerated and checked
(tests/test_examples.py compares them with what this script writes):

- ``tablecloth.json``: a round tablecloth (a disc of concentric rings of triangles, ``tablecloth.obj``) dropping
  onto a round pedestal table (``table.obj``: a top with a rounded rim and a pedestal, two closed surfaces of
  revolution in one collider) standing on the floor plane.
- ``torus_drape.json``: a square cloth of near-equilateral triangles (``drape.obj``) falling over a torus
  (``torus.obj``, quads) lying on the floor.
- ``skirt.json``: an A-line skirt, a tube of quads open at both ends and wider at the hem than at the waist
  (``tube.obj``, its texture coordinates seamed where the tube closes), falling over the head and chest of a dress
  form built from capsules and a sphere (``body.obj``) until its waist catches on the hips. (A tube of one width
  would catch by its hem and fold up on itself.)

Lengths are metres, y is up. Points are written rounded to 1e-6 (a micrometre) to keep the files small.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROUND = 6  # decimals of the written points and texture coordinates

# The material of the shipped CS184 scenes (scenes/sphere.json): kg per square metre, N/m, percent per step, metres.
MATERIAL = {"ks": 5000.0, "density": 150.0, "damping": 0.2, "thickness": 0.0095}


# -- surfaces ---------------------------------------------------------------------------------------------------


def zip_rows(a: list[int], b: list[int], ta: np.ndarray, tb: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangles between two rows of vertices ``a`` and ``b`` whose positions along the rows are ``ta`` and ``tb``
    (each increasing, both rows starting together and ending together): each step takes the row whose next vertex
    comes first, so every triangle joins neighbours of both rows."""
    tris = []
    i = j = 0
    while i < len(a) - 1 or j < len(b) - 1:
        if j == len(b) - 1 or (i < len(a) - 1 and ta[i + 1] <= tb[j + 1]):
            tris.append((a[i], a[i + 1], b[j]))
            i += 1
        else:
            tris.append((a[i], b[j + 1], b[j]))
            j += 1
    return tris


def disc(radius: float, rings: int) -> tuple[np.ndarray, list[list[int]]]:
    """A disc in the xz-plane of concentric rings, ring k of 6k vertices (a hexagonal disc rounded): triangles of
    nearly one size, about ``radius / rings`` a side, wound so that their normal is +y."""
    points = [(0.0, 0.0, 0.0)]
    ring_ids, ring_angles = [[0] * 7], [np.linspace(0.0, 2.0 * math.pi, 7)]
    for k in range(1, rings + 1):
        n = 6 * k
        angles = 2.0 * math.pi * np.arange(n) / n
        start = len(points)
        points += [(radius * k / rings * math.cos(t), 0.0, radius * k / rings * math.sin(t)) for t in angles]
        ring_ids.append(list(range(start, start + n)) + [start])  # closed: the first vertex again at 2 pi
        ring_angles.append(np.append(angles, 2.0 * math.pi))
    faces = []
    for k in range(rings):
        faces += zip_rows(ring_ids[k], ring_ids[k + 1], ring_angles[k], ring_angles[k + 1])
    # The centre is one vertex repeated round ring 0: its steps along that ring are no triangles.
    return np.array(points), [list(f) for f in faces if len(set(f)) == 3]


def triangle_square(size: float, columns: int) -> tuple[np.ndarray, list[list[int]]]:
    """A square in the xz-plane, centred on the origin, of near-equilateral triangles: rows ``size / columns *
    sqrt(3) / 2`` apart, every other row shifted by half a side (its ends cut to the square's edge)."""
    side = size / columns
    rows = max(1, round(size / (side * math.sqrt(3.0) / 2.0)))
    points, ids, xs = [], [], []
    for r in range(rows + 1):
        if r % 2 == 0:
            x = np.arange(columns + 1) * side
        else:
            x = np.concatenate([[0.0], (np.arange(columns) + 0.5) * side, [size]])
        z = size * r / rows
        ids.append(list(range(len(points), len(points) + len(x))))
        points += [(xi - size / 2.0, 0.0, z - size / 2.0) for xi in x]
        xs.append(x)
    faces = []
    for r in range(rows):
        faces += zip_rows(ids[r], ids[r + 1], xs[r], xs[r + 1])
    return np.array(points), [list(f) for f in faces]


def lathe(profile: list[tuple[float, float]], segments: int) -> tuple[np.ndarray, list[list[int]]]:
    """The closed surface swept by a profile ``(r, y)`` turning about the y axis; the profile starts and ends on
    the axis (r = 0), where it closes in one vertex. Quads between rings, triangles at the two poles."""
    assert profile[0][0] == 0.0 and profile[-1][0] == 0.0
    angles = 2.0 * math.pi * np.arange(segments) / segments
    points = [(0.0, profile[0][1], 0.0)]
    for r, y in profile[1:-1]:
        points += [(r * math.cos(t), y, r * math.sin(t)) for t in angles]
    points.append((0.0, profile[-1][1], 0.0))
    rings = len(profile) - 2
    last = len(points) - 1

    def at(ring: int, s: int) -> int:
        return 1 + ring * segments + s % segments

    faces = [[0, at(0, s + 1), at(0, s)] for s in range(segments)]
    for ring in range(rings - 1):
        faces += [[at(ring, s), at(ring, s + 1), at(ring + 1, s + 1), at(ring + 1, s)] for s in range(segments)]
    faces += [[last, at(rings - 1, s), at(rings - 1, s + 1)] for s in range(segments)]
    return np.array(points), faces


def arc(centre: tuple[float, float], radius: float, start: float, end: float, steps: int) -> list[tuple[float, float]]:
    """Points of a circular arc in the profile plane, from angle ``start`` to ``end`` (degrees), both included."""
    t = np.radians(np.linspace(start, end, steps + 1))
    return [(centre[0] + radius * math.cos(a), centre[1] + radius * math.sin(a)) for a in t]


def capsule(a, b, radius: float, segments: int = 32, cap_steps: int = 8, body_steps: int = 4):
    """A closed capsule from point ``a`` to point ``b`` (the centres of its end spheres): a lathe about y, turned
    onto the axis a -> b. ``a == b`` gives a sphere."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    length = float(np.linalg.norm(b - a))
    profile = arc((0.0, 0.0), radius, -90.0, 0.0, cap_steps)
    if length > 0.0:
        profile += [(radius, length * k / body_steps) for k in range(1, body_steps)]
    profile += arc((0.0, length), radius, 0.0, 90.0, cap_steps)[0 if length > 0.0 else 1:]
    profile = [(0.0 if abs(r) < 1e-12 else r, y) for r, y in profile]
    points, faces = lathe(profile, segments)
    axis = (b - a) / length if length > 0.0 else np.array([0.0, 1.0, 0.0])
    return points @ rotation_from_y(axis).T + a, faces


def rotation_from_y(axis: np.ndarray) -> np.ndarray:
    """The rotation that takes +y to the unit vector ``axis`` (Rodrigues' formula about y x axis)."""
    y = np.array([0.0, 1.0, 0.0])
    c = float(np.dot(y, axis))
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(y, axis)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def torus(major: float, minor: float, around: int, tube: int) -> tuple[np.ndarray, list[list[int]]]:
    """A torus about the y axis through the origin, of ``around`` x ``tube`` quads, wound outward."""
    u = 2.0 * math.pi * np.arange(around) / around
    v = 2.0 * math.pi * np.arange(tube) / tube
    uu, vv = np.meshgrid(u, v, indexing="ij")
    r = major + minor * np.cos(vv)
    points = np.stack([r * np.cos(uu), minor * np.sin(vv), r * np.sin(uu)], axis=-1).reshape(-1, 3)

    def at(i: int, j: int) -> int:
        return (i % around) * tube + j % tube

    faces = [[at(i, j), at(i, j + 1), at(i + 1, j + 1), at(i + 1, j)] for i in range(around) for j in range(tube)]
    return points, faces


def tube(bottom: float, top: float, height: float, around: int, rows: int):
    """An open tube about the y axis from y = 0 (radius ``bottom``) to ``height`` (radius ``top``), of quads, and
    its texture coordinates per face corner: u around (0 to 1, so the faces that close the tube take u = 1 where
    their neighbours take 0: the seam), v up."""
    angles = 2.0 * math.pi * np.arange(around) / around
    radii = bottom + (top - bottom) * np.arange(rows + 1) / rows
    points = np.array([(radii[r] * math.cos(t), height * r / rows, radii[r] * math.sin(t))
                       for r in range(rows + 1) for t in angles])
    faces, uvs = [], []
    for r in range(rows):
        for s in range(around):
            corners = [(r, s), (r + 1, s), (r + 1, s + 1), (r, s + 1)]
            faces.append([row * around + col % around for row, col in corners])
            uvs += [(col / around, row / rows) for row, col in corners]
    return points, faces, np.array(uvs)


def merge(*parts: tuple[np.ndarray, list[list[int]]]) -> tuple[np.ndarray, list[list[int]]]:
    """Several meshes as one (their vertices one after the other)."""
    points, faces = [], []
    offset = 0
    for p, f in parts:
        points.append(p)
        faces += [[i + offset for i in face] for face in f]
        offset += len(p)
    return np.concatenate(points), faces


def outward(points: np.ndarray, faces: list[list[int]]) -> list[list[int]]:
    """The faces wound so that a closed mesh's normals point out (its signed volume is positive)."""
    volume = sum(np.dot(points[f[0]], np.cross(points[f[k]], points[f[k + 1]]))
                 for f in faces for k in range(1, len(f) - 1))
    return faces if volume > 0.0 else [f[::-1] for f in faces]


def facing_up(points: np.ndarray, faces: list[list[int]]) -> list[list[int]]:
    """The faces of a flat xz-plane mesh wound so that their normals point up (+y)."""
    f = faces[0]
    normal = np.cross(points[f[1]] - points[f[0]], points[f[2]] - points[f[0]])
    return faces if normal[1] > 0.0 else [face[::-1] for face in faces]


# -- files ------------------------------------------------------------------------------------------------------


def obj_text(points: np.ndarray, faces: list[list[int]], uvs: np.ndarray | None = None,
             corner_uvs: np.ndarray | None = None, comment: str = "") -> str:
    """An OBJ file: ``v`` lines, ``vt`` lines per vertex (``uvs``) or per face corner (``corner_uvs``), ``f``."""
    lines = [f"# {line}" for line in comment.splitlines()]
    lines += [f"v {_number(x)} {_number(y)} {_number(z)}" for x, y, z in points]
    texture = uvs if uvs is not None else corner_uvs
    if texture is not None:
        lines += [f"vt {_number(u)} {_number(v)}" for u, v in texture]
    corner = 0
    for face in faces:
        if uvs is not None:
            refs = [f"{i + 1}/{i + 1}" for i in face]
        elif corner_uvs is not None:
            refs = [f"{i + 1}/{corner + k + 1}" for k, i in enumerate(face)]
        else:
            refs = [str(i + 1) for i in face]
        corner += len(face)
        lines.append("f " + " ".join(refs))
    return "\n".join(lines) + "\n"


def _number(x: float) -> str:
    text = f"{round(float(x), ROUND):.{ROUND}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def scene_files() -> dict[str, str]:
    """Every file this script writes, by name, as text."""
    files: dict[str, str] = {}
    credit = "made by scenes/examples/make_meshes.py"

    # A round tablecloth, 0.75 m in radius, over a table whose top is 0.45 m in radius and 0.75 m high.
    cloth, cloth_faces = disc(0.75, 30)
    cloth_faces = facing_up(cloth, cloth_faces)
    uvs = 0.5 + cloth[:, [0, 2]] / 1.5
    files["tablecloth.obj"] = obj_text(cloth, cloth_faces, uvs=uvs, comment=f"round tablecloth, r = 0.75 m; {credit}")
    top_profile = ([(0.0, 0.7)] + arc((0.425, 0.725), 0.025, -90.0, 90.0, 10) + [(0.0, 0.75)])
    foot_profile = ([(0.0, 0.0)] + arc((0.24, 0.015), 0.015, -90.0, 90.0, 4)
                    + arc((0.07, 0.07), 0.04, -90.0, -180.0, 4) + [(0.03, 0.4), (0.03, 0.71), (0.0, 0.71)])
    top, foot = lathe(top_profile, 64), lathe(foot_profile, 32)
    table = merge((top[0], outward(*top)), (foot[0], outward(*foot)))
    files["table.obj"] = obj_text(*table, comment=f"pedestal table, top r = 0.45 m at y = 0.75 m; {credit}")
    files["tablecloth.json"] = _scene_json({
        "cloth": {"mesh": "tablecloth.obj", **MATERIAL, "mass": "area", "transform": {"translate": [0.0, 0.85, 0.0]}},
        "meshes": [{"mesh": "table.obj", "friction": 0.4}],
        "plane": {"point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0], "friction": 0.5},
    })

    # A 1.2 m square cloth over a torus of radii 0.35 m and 0.12 m.
    drape, drape_faces = triangle_square(1.2, 44)
    drape_faces = facing_up(drape, drape_faces)
    drape[:, 1] = 0.45
    files["drape.obj"] = obj_text(drape, drape_faces, uvs=(drape[:, [0, 2]] + 0.6) / 1.2,
                                  comment=f"square cloth of triangles, 1.2 m; {credit}")
    ring, ring_faces = torus(0.35, 0.12, 48, 20)
    ring[:, 1] += 0.12
    files["torus.obj"] = obj_text(ring, outward(ring, ring_faces), comment=f"torus, radii 0.35 m and 0.12 m; {credit}")
    # Its rows' cut ends make edges of half a side (0.0136 m): a thinner cloth keeps its self-collision reach
    # (twice the thickness) below them.
    files["torus_drape.json"] = _scene_json({
        "cloth": {"mesh": "drape.obj", **MATERIAL, "thickness": 0.006},
        "meshes": [{"mesh": "torus.obj", "friction": 0.3}],
        "plane": {"point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0], "friction": 0.5},
    })

    # A skirt 0.15 m in radius at the waist falling over a dress form whose hips are 0.48 m across, stiffer than
    # CS184's cloth so that its waist, holding the skirt's weight, stretches too little to slip over the hips.
    skirt, skirt_faces, skirt_uvs = tube(0.3, 0.15, 0.5, 48, 24)
    skirt[:, 1] += 1.1
    files["tube.obj"] = obj_text(skirt, skirt_faces, corner_uvs=skirt_uvs,
                                 comment=f"open tube, r = 0.3 m at the hem, 0.15 m at the waist, 0.5 m long; {credit}")
    parts = [
        capsule((0.0, 1.55, 0.0), (0.0, 1.55, 0.0), 0.1),  # head
        capsule((0.0, 1.02, 0.0), (0.0, 1.36, 0.0), 0.12),  # torso
        capsule((-0.1, 0.95, 0.0), (0.1, 0.95, 0.0), 0.14),  # hips
        capsule((-0.11, 0.1, 0.0), (-0.11, 0.88, 0.0), 0.08),  # legs
        capsule((0.11, 0.1, 0.0), (0.11, 0.88, 0.0), 0.08),
    ]
    body = merge(*((p, outward(p, f)) for p, f in parts))
    files["body.obj"] = obj_text(*body, comment=f"dress form of capsules and a sphere, 1.65 m tall; {credit}")
    files["skirt.json"] = _scene_json({
        "cloth": {"mesh": "tube.obj", **MATERIAL, "ks": 20000.0},
        "meshes": [{"mesh": "body.obj", "friction": 0.5}],
        "plane": {"point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0], "friction": 0.5},
    })
    return files


def _scene_json(data: dict) -> str:
    """Indented JSON with each list of numbers on one line, as the CS184 scene files are written."""
    text = json.dumps(data, indent=2)
    return re.sub(r"\[[-0-9.,\s]+\]", lambda m: json.dumps(json.loads(m.group(0))), text) + "\n"


def main(folder: str | os.PathLike = HERE) -> list[Path]:
    """Writes every file into ``folder``; returns their paths."""
    written = []
    for name, text in scene_files().items():
        path = Path(folder) / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


if __name__ == "__main__":
    for path in main(sys.argv[1] if len(sys.argv) > 1 else HERE):
        print(f"wrote {path}")
