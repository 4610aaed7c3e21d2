"""Mesh cloths in: OBJ and USD reading, the checks a cloth mesh must pass, the spring and mass rules against
independent NumPy constructions, the CS184 grid as a quad mesh, and the scene keys of a mesh cloth."""

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpcloth import SceneError, load_scene, parse_scene
from warpcloth.cloth_mesh import cloth_mesh_from_grid
from warpcloth.mesh_io import MeshError, PolygonMesh, check_cloth_mesh, polygon_mesh, read_mesh, write_obj
from warpcloth.mesh_model import (
    build_cloth_mesh,
    cloth_mesh_from_polygons,
    grid_quad_mesh,
    mesh_scene_from_grid,
    mesh_springs,
    vertex_masses,
)
from warpcloth.model import build_grid, grid_triangles

STRUCTURAL, SHEARING, BENDING = 0, 1, 2
MATERIAL = {"ks": 5000.0, "density": 150.0, "damping": 0.2, "thickness": 0.0095}


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def faces_of(mesh: PolygonMesh) -> list[list[int]]:
    out, start = [], 0
    for n in mesh.face_counts.tolist():
        out.append(mesh.face_indices[start:start + n].tolist())
        start += n
    return out


def mesh_from_faces(points, faces, **kw) -> PolygonMesh:
    return polygon_mesh(points, [len(f) for f in faces], [i for f in faces for i in f], **kw)


# -- reading ------------------------------------------------------------------------------------------------------


def test_obj_reader_takes_every_face_form(tmp_path):
    obj = write(tmp_path / "forms.obj", """# every face form, a polygon, negative indices, a continued line
mtllib cloth.mtl
o Cloth
v 0 0 0
v 1 0 0
v 1 1 0 1.0
v 0 1 0
v 2 0.5 0 0.2 0.3 0.4
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 1 0.5
vn 0 0 1
g front
usemtl red
s off
f 1/1/1 2/2/1 \\
  3/3/1 4/4/1
f 2//1 5//1 3//1
f -4/-4 -1/-1 -3/-3
l 1 2
""")
    mesh = read_mesh(obj)
    assert mesh.points.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0.5, 0]]
    assert faces_of(mesh) == [[0, 1, 2, 3], [1, 4, 2], [1, 4, 2]]
    assert mesh.face_lines.tolist() == [18, 20, 21]
    assert mesh.corner_uvs is None and mesh.uvs is None  # one face has no texture coordinates


def test_obj_uvs_per_vertex_and_across_a_seam(tmp_path):
    plain = read_mesh(write(tmp_path / "uv.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.5 0.25\nvt 1 0\nvt 0 1\n"
                                                 "f 1/1 2/2 3/3\n"))
    assert plain.uvs.tolist() == [[0.5, 0.25], [1, 0], [0, 1]]
    seam = read_mesh(write(tmp_path / "seam.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                                  "vt 1 1\nvt 0.9 0\nf 1/1 2/2 3/3\nf 2/5 4/4 3/3\n"))
    assert seam.uvs is None  # vertex 1 has two texture coordinates
    assert seam.corner_uvs.tolist() == [[0, 0], [1, 0], [0, 1], [0.9, 0], [1, 1], [0, 1]]


def test_obj_written_reads_back_exactly(tmp_path):
    rng = np.random.default_rng(3)
    mesh = mesh_from_faces(rng.normal(size=(5, 3)), [[0, 1, 2, 3], [1, 4, 2]], uvs=rng.uniform(size=(5, 2)))
    write_obj(tmp_path / "out.obj", mesh)
    back = read_mesh(tmp_path / "out.obj")
    assert np.array_equal(back.points, mesh.points) and np.array_equal(back.uvs, mesh.uvs)
    assert faces_of(back) == faces_of(mesh)


USD_MESH = """#usda 1.0
(
    upAxis = "Y"
)
def Xform "World"
{{
    double3 xformOp:translate = (1, 2, 3)
    float3 xformOp:rotateXYZ = (0, 0, 90)
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    def Mesh "Cloth"
    {{
        float3 xformOp:scale = (2, 2, 2)
        uniform token[] xformOpOrder = ["xformOp:scale"]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0.5, 0)]
        int[] faceVertexCounts = [4, 3]
        int[] faceVertexIndices = [0, 1, 2, 3, 1, 4, 2]
        {orientation}
        texCoord2f[] primvars:st = [(0, 0), (1, 0), (1, 1), (0, 1), (1, 0.5)] (interpolation = "faceVarying")
        int[] primvars:st:indices = [0, 1, 2, 3, 1, 4, 2]
    }}
    def Mesh "Other"
    {{
        point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
        int[] faceVertexCounts = [3]
        int[] faceVertexIndices = [0, 1, 2]
    }}
    def Xform "Empty"
    {{
    }}
}}
"""


def test_usd_mesh_with_its_transform_and_uvs(tmp_path):
    stage = write(tmp_path / "cloth.usda", USD_MESH.format(orientation=""))
    mesh = read_mesh(stage, "/World/Cloth")
    local = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0.5, 0]], dtype=float)
    # Scale 2, then a quarter turn about z ((x, y) -> (-y, x)), then the parent's translation.
    expected = np.stack([-2 * local[:, 1], 2 * local[:, 0], 2 * local[:, 2]], axis=1) + [1, 2, 3]
    assert np.allclose(mesh.points, expected, atol=1e-12)
    assert faces_of(mesh) == [[0, 1, 2, 3], [1, 4, 2]]
    assert mesh.uvs.tolist() == [[0, 0], [1, 0], [1, 1], [0, 1], [1, 0.5]]
    assert mesh.prim == "/World/Cloth"
    left = read_mesh(write(tmp_path / "left.usda", USD_MESH.format(orientation='uniform token orientation = '
                                                                              '"leftHanded"')), "/World/Cloth")
    assert faces_of(left) == [[0, 3, 2, 1], [1, 2, 4]]  # wound the other way, first vertex kept
    assert left.uvs.tolist() == mesh.uvs.tolist()


@pytest.mark.parametrize("prim, message", [
    (None, "holds 2 meshes (/World/Cloth, /World/Other); name the one to read as the prim"),
    ("/World/Nothing", "no prim at /World/Nothing; the stage's meshes: /World/Cloth, /World/Other"),
    ("/World/Empty", "/World/Empty is a Xform, not a UsdGeom.Mesh"),
    ("World", "'World' is not a prim path"),
])
def test_usd_prim_choice_errors(tmp_path, prim, message):
    stage = write(tmp_path / "cloth.usda", USD_MESH.format(orientation=""))
    with pytest.raises(MeshError, match="^" + str(stage) + ": ") as e:
        read_mesh(stage, prim)
    assert message in str(e.value)


# -- what is refused ----------------------------------------------------------------------------------------------

GOOD_SQUARE = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"


@pytest.mark.parametrize("text, message", [
    ("", "the file is empty"),
    ('{"cloth": {}}\n', "line 1: '{\"cloth\":' is not an OBJ statement: the file is not an OBJ mesh"),
    (GOOD_SQUARE, "the mesh has no faces (4 points and nothing joining them)"),
    (GOOD_SQUARE + "f 1 2\n", "line 5: a face needs at least 3 vertices, got 2"),
    (GOOD_SQUARE + "f 1 2 7\n", "line 5: vertex index 7 is beyond the file's 4 vertices"),
    (GOOD_SQUARE + "f 1 2 -5\n", "line 5: vertex index -5 counts back past the first vertex"),
    (GOOD_SQUARE + "f 0 1 2\n", "line 5: vertex index 0: OBJ indices start at 1"),
    (GOOD_SQUARE + "f 1 2 x\n", "line 5: 'x' is not a vertex index"),
    ("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "line 1: 'v' holds a non-finite number"),
    ("v 0 0\n", "line 1: 'v' takes 3 to 7 numbers, got 2"),
])
def test_obj_refusals_name_the_line(tmp_path, text, message):
    obj = write(tmp_path / "bad.obj", text)
    with pytest.raises(MeshError) as e:
        read_mesh(obj)
    assert str(e.value).startswith(f"{obj}: ") and message in str(e.value)


def test_files_that_are_not_meshes(tmp_path):
    binary = tmp_path / "bin.obj"
    binary.write_bytes(b"v 0 0 0\x00\x01")
    with pytest.raises(MeshError, match="NUL byte at offset 7: it is binary"):
        read_mesh(binary)
    with pytest.raises(MeshError, match="not a mesh file this reader knows"):
        read_mesh(write(tmp_path / "cloth.ply", "ply\n"))
    with pytest.raises(MeshError, match="no such mesh file"):
        read_mesh(tmp_path / "missing.obj")
    with pytest.raises(SceneError, match="cannot open as a USD stage"):
        read_mesh(write(tmp_path / "fake.usda", "#usda 1.0\ndef Mesh (\n"))
    with pytest.raises(MeshError, match="the stage holds no UsdGeom.Mesh"):
        read_mesh(write(tmp_path / "empty.usda", '#usda 1.0\ndef Xform "World"\n{\n}\n'))


@pytest.mark.parametrize("points, faces, message", [
    ([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]],
     "face 0 has zero area: its vertices are collinear"),
    ([[0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0]], [[0, 1, 2, 3]],
     "face 0 (its triangle [0, 1, 2]) has zero area"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], [[0, 1, 2], [3, 2, 0]],
     "vertex 1 and vertex 3 are at the same position [1.0, 0.0, 0.0]"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], [[0, 1, 2], [0, 1, 3], [0, 1, 4]],
     "the edge between vertices 0 and 1 is shared by 3 faces (face 0, face 1, face 2)"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], [[0, 1, 2]],
     "vertex 3 is used by no face"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2, 1]],
     "face 1 uses a vertex twice ([1, 3, 2, 1])"),
])
def test_cloth_mesh_refusals(points, faces, message):
    mesh = mesh_from_faces(points, faces)
    with pytest.raises(MeshError, match="^<mesh>: ") as e:
        check_cloth_mesh(mesh)
    assert message in str(e.value)


def test_structure_refusals_of_arrays():
    with pytest.raises(MeshError, match="face 1 has 2 vertices; a face needs at least 3"):
        polygon_mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [3, 2], [0, 1, 2, 0, 1])
    with pytest.raises(MeshError, match="face 0 uses vertex 3, out of range: the mesh has 3 points"):
        polygon_mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [3], [0, 1, 3])


def test_near_duplicates_within_the_tolerance_only():
    square = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    for offset, refused in ((1e-9, True), (1e-5, False)):
        points = square + [[1 + offset, 0, 0]]
        mesh = mesh_from_faces(points, [[0, 1, 3], [4, 2, 3]])
        if refused:
            with pytest.raises(MeshError, match="vertex 1 and vertex 4 are at the same position"):
                check_cloth_mesh(mesh)
        else:
            check_cloth_mesh(mesh)


# -- springs, against independent constructions -------------------------------------------------------------------


def spring_set(a, b, kind) -> set[tuple[int, int, int]]:
    return {(max(i, j), min(i, j), k) for i, j, k in zip(np.asarray(a).tolist(), np.asarray(b).tolist(),
                                                        np.asarray(kind).tolist())}


def scrambled(points: np.ndarray, faces: list[list[int]], seed: int) -> tuple[np.ndarray, list[list[int]]]:
    """The same mesh with its vertices renumbered at random, each face starting at a random corner and some
    faces wound the other way: the rules must not depend on any of these."""
    rng = np.random.default_rng(seed)
    new = rng.permutation(len(points))
    out = []
    for f in faces:
        f = [int(new[i]) for i in f]
        f = f[::-1] if rng.uniform() < 0.5 else f
        k = int(rng.integers(len(f)))
        out.append(f[k:] + f[:k])
    moved = np.empty_like(points)
    moved[new] = points
    return moved, out


def quad_grid_with_cells(keep) -> tuple[np.ndarray, list[list[int]]]:
    """A flat quad mesh of the unit cells (x, y) for which ``keep[y][x]``, its unused vertices dropped."""
    keep = np.asarray(keep, dtype=bool)
    faces = []
    for y, x in zip(*np.nonzero(keep)):
        faces.append([(y, x), (y, x + 1), (y + 1, x + 1), (y + 1, x)])
    corners = sorted({c for f in faces for c in f})
    number = {c: i for i, c in enumerate(corners)}
    tilt = np.array([[0.8, 0.6, 0.0], [-0.48, 0.64, 0.6], [0.36, -0.48, 0.8]])  # orthonormal: lines stay lines
    points = np.array([[x * 0.1, y * 0.1, 0.0] for y, x in corners]) @ tilt.T
    return points, [[number[c] for c in f] for f in faces]


def geometric_quad_springs(points, faces) -> set[tuple[int, int, int]]:
    """CS184's rule on a flat patch of a square grid, by geometry: edges, the two diagonals of every quad, and
    every pair of a vertex's edge-neighbours that lie on one straight line through it."""
    out, neighbours = set(), {}
    for f in faces:
        for k in range(4):
            i, j = f[k], f[(k + 1) % 4]
            out.add((max(i, j), min(i, j), STRUCTURAL))
            neighbours.setdefault(i, set()).add(j)
            neighbours.setdefault(j, set()).add(i)
        for i, j in ((f[0], f[2]), (f[1], f[3])):
            out.add((max(i, j), min(i, j), SHEARING))
    for v, near in neighbours.items():
        for p, r in itertools.combinations(sorted(near), 2):
            d1, d2 = points[p] - points[v], points[r] - points[v]
            if np.dot(d1, d2) < -(1 - 1e-9) * np.linalg.norm(d1) * np.linalg.norm(d2):
                out.add((max(p, r), min(p, r), BENDING))
    return out


@pytest.mark.parametrize("keep", [
    np.ones((3, 4)),  # a rectangle
    [[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 0, 0]],  # an L: its inner corner has three quads
    [[1, 1, 1, 1, 1], [1, 1, 0, 1, 1], [1, 1, 1, 1, 1], [1, 1, 1, 1, 1]],  # a hole
], ids=["rectangle", "L", "hole"])
def test_quad_springs_against_the_grid_rule_by_geometry(keep):
    points, faces = quad_grid_with_cells(keep)
    expected = geometric_quad_springs(points, faces)
    for seed in range(3):
        p, f = scrambled(points, faces, seed)
        a, b, kind = mesh_springs(mesh_from_faces(p, f))
        new = np.random.default_rng(seed).permutation(len(points))
        renamed = {(max(new[i], new[j]), min(new[i], new[j]), k) for i, j, k in expected}
        assert spring_set(a, b, kind) == renamed
        assert len(a) == len(renamed)  # one spring per pair


def test_irregular_quad_vertices_bend_no_line():
    """Five quads around a vertex (and three around another): no straight line runs through either."""
    ring = [[math.cos(2 * math.pi * k / 5), math.sin(2 * math.pi * k / 5), 0.0] for k in range(5)]
    mids = [[1.6 * math.cos(2 * math.pi * (k + 0.5) / 5), 1.6 * math.sin(2 * math.pi * (k + 0.5) / 5), 0.0]
            for k in range(5)]
    points = np.array([[0.0, 0.0, 0.0]] + ring + mids)
    faces = [[0, 1 + k, 6 + k, 1 + (k + 1) % 5] for k in range(5)]
    a, b, kind = mesh_springs(mesh_from_faces(points, faces))
    bends = {(i, j) for i, j, k in zip(a.tolist(), b.tolist(), kind.tolist()) if k == BENDING}
    # Only along the border: ring vertex k's two boundary edges run to mids k - 1 and k, with two quads between
    # them on the inside (a boundary vertex with two quads: a straight border, by the rule's topology).
    expected = {(max(6 + k, 6 + (k - 1) % 5), min(6 + k, 6 + (k - 1) % 5)) for k in range(5)}
    assert bends == expected


def triangle_oracle(faces) -> set[tuple[int, int, int]]:
    """Edges of the triangles; across each edge two triangles share, their two other vertices (bending)."""
    out = set()
    for f in faces:
        for k in range(3):
            i, j = f[k], f[(k + 1) % 3]
            out.add((max(i, j), min(i, j), STRUCTURAL))
    for f, g in itertools.combinations(faces, 2):
        shared = set(f) & set(g)
        if len(shared) == 2:
            (p,), (r,) = set(f) - shared, set(g) - shared
            out.add((max(p, r), min(p, r), BENDING))
    return out


def irregular_triangles(seed: int = 0, n: int = 5):
    """A jittered, non-planar grid, each cell split along a random diagonal."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n), np.arange(n))
    points = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1) * 0.1
    points += rng.uniform(-0.02, 0.02, size=points.shape)
    faces = []
    for cy in range(n - 1):
        for cx in range(n - 1):
            a, b, c, d = cy * n + cx, cy * n + cx + 1, (cy + 1) * n + cx, (cy + 1) * n + cx + 1
            faces += [[a, b, d], [a, d, c]] if rng.uniform() < 0.5 else [[a, b, c], [b, d, c]]
    return points, faces


def test_triangle_springs_against_brute_force():
    points, faces = irregular_triangles()
    expected = triangle_oracle(faces)
    p, f = scrambled(points, faces, 7)
    a, b, kind = mesh_springs(mesh_from_faces(p, f))
    new = np.random.default_rng(7).permutation(len(points))
    assert spring_set(a, b, kind) == {(max(new[i], new[j]), min(new[i], new[j]), k) for i, j, k in expected}


def test_mixed_faces_and_a_polygon_by_hand():
    """Two quads in a row, a triangle on each end, a hexagon below (split into its fan from vertex 0)."""
    points = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0], [-1, 0.5, 0],
                       [3, 0.5, 0], [0.5, -1, 0], [1.5, -1, 0], [2.2, -0.5, 0]], dtype=float)
    faces = [[0, 1, 4, 3], [1, 2, 5, 4], [6, 0, 3], [2, 7, 5], [0, 8, 9, 10, 2, 1]]
    a, b, kind = mesh_springs(mesh_from_faces(points, faces))
    edges = {(0, 1), (1, 4), (4, 3), (3, 0), (1, 2), (2, 5), (5, 4), (6, 0), (3, 6), (2, 7), (7, 5),
             (0, 8), (8, 9), (9, 10), (10, 2)}
    fan = {(0, 9), (0, 10), (0, 2)}  # the hexagon's fan: (0, 8, 9), (0, 9, 10), (0, 10, 2), (0, 2, 1)
    shear = {(0, 4), (1, 3), (1, 5), (2, 4)}
    bend = {(0, 2), (3, 5),  # through 1 and 4: two quads on one side, the boundary on the other
            (8, 10), (9, 2), (10, 1)}  # across the fan's inner edges (0, 9), (0, 10), (0, 2)
    # (0, 2) is also a fan edge: one spring, structural. Triangle (6, 0, 3) and (2, 7, 5) share edges with quads
    # only, and the fan triangle (0, 2, 1) shares (0, 1) and (1, 2) with quads: no triangle pairs there.
    expected = ({(max(e), min(e), STRUCTURAL) for e in edges | fan} | {(max(e), min(e), SHEARING) for e in shear}
                | {(max(e), min(e), BENDING) for e in bend - fan})
    assert spring_set(a, b, kind) == expected


def test_cloth_mesh_pins_and_their_range():
    points, faces = irregular_triangles(seed=1, n=3)
    cm = cloth_mesh_from_polygons(mesh_from_faces(points, faces), density=1.0, pinned=[8, 0, 8])
    assert cm.pinned.nonzero()[0].tolist() == [0, 8]
    with pytest.raises(SceneError, match="pinned vertex 9 is out of range: the mesh has 9 vertices"):
        cloth_mesh_from_polygons(mesh_from_faces(points, faces), density=1.0, pinned=[9])


def test_springs_order_and_rest_lengths():
    points, faces = irregular_triangles(seed=2)
    mesh = mesh_from_faces(points, faces)
    cm = cloth_mesh_from_polygons(mesh, density=2.0)
    keys = list(zip(cm.spring_a.tolist(), cm.spring_kind.tolist(), cm.spring_b.tolist()))
    assert keys == sorted(keys) and (cm.spring_a > cm.spring_b).all()
    expected = [math.dist(points[i], points[j]) for i, j in zip(cm.spring_a.tolist(), cm.spring_b.tolist())]
    assert np.allclose(cm.rest_length, expected, rtol=1e-15)
    again = cloth_mesh_from_polygons(mesh_from_faces(points, faces), density=2.0)
    assert np.array_equal(again.spring_a, cm.spring_a) and np.array_equal(again.spring_b, cm.spring_b)


# -- masses -------------------------------------------------------------------------------------------------------


def heron(p, q, r) -> float:
    a, b, c = math.dist(p, q), math.dist(q, r), math.dist(r, p)
    s = (a + b + c) / 2
    return math.sqrt(max(s * (s - a) * (s - b) * (s - c), 0.0))


def test_area_masses_against_heron():
    rng = np.random.default_rng(5)
    points = np.array([[0, 0, 0], [1, 0, 0.1], [2.2, 0.1, 0], [0, 1, -0.1], [1.1, 1.2, 0.2], [2, 1, 0],
                       [1, 2.1, 0.1], [2.5, 2, 0]]) + rng.uniform(-0.05, 0.05, size=(8, 3))
    faces = [[0, 1, 4, 3], [1, 2, 5, 4], [3, 4, 6], [4, 5, 7, 6]]
    density = 150.0
    expected = np.zeros(len(points))
    total = 0.0
    for f in faces:
        area = sum(heron(points[f[0]], points[f[k]], points[f[k + 1]]) for k in range(1, len(f) - 1))
        total += area
        for i in f:
            expected[i] += density * area / len(f)
    mesh = mesh_from_faces(points, faces)
    masses = vertex_masses(mesh, density, "area")
    assert np.allclose(masses, expected, rtol=1e-12)
    assert masses.sum() == pytest.approx(density * total, rel=1e-12)
    uniform = vertex_masses(mesh, density, "uniform")
    assert np.allclose(uniform, density * total / len(points), rtol=1e-12)


def test_uniform_mass_is_cs184s_on_the_grid():
    scene = load_scene("pinned2")
    mesh = grid_quad_mesh(build_grid(scene))
    assert np.allclose(vertex_masses(mesh, scene.cloth.density, "uniform"), scene.cloth.mass_per_point, rtol=1e-14)
    area = vertex_masses(mesh, scene.cloth.density, "area")
    h2 = (1 / 49) ** 2 * scene.cloth.density
    assert area[51] == pytest.approx(h2, rel=1e-12) and area[1] == pytest.approx(h2 / 2, rel=1e-12)
    assert area[0] == pytest.approx(h2 / 4, rel=1e-12)


# -- the CS184 grid as a quad mesh --------------------------------------------------------------------------------


def small_grid_scene(nw: int, nh: int, pinned, orientation: int = 0):
    data = json.loads(Path(__file__).resolve().parent.parent.joinpath("scenes", "pinned2.json").read_text())
    data["cloth"].update(num_width_points=nw, num_height_points=nh, pinned=pinned, orientation=orientation)
    return parse_scene(data, source="small")


@pytest.mark.parametrize("nw, nh, pinned, orientation", [
    (7, 5, [[0, 0], [6, 0]], 0),  # pinned2-like
    (6, 6, [[0, 0], [0, 5], [5, 0], [5, 5]], 0),  # pinned4-like
    (5, 8, [], 1),  # vertical, selfCollision-like: z offsets
    (2, 3, [[1, 2]], 0),
])
def test_grid_as_quad_obj_has_the_grids_springs(tmp_path, nw, nh, pinned, orientation):
    scene = small_grid_scene(nw, nh, pinned, orientation)
    grid = build_grid(scene)
    mesh_scene = mesh_scene_from_grid(scene, tmp_path / "grid.obj")
    assert mesh_scene.cloth.mass == "uniform"
    cm = build_cloth_mesh(mesh_scene)
    a, b, kind, rest = grid.spring_list()
    assert spring_set(cm.spring_a, cm.spring_b, cm.spring_kind) == spring_set(a, b, kind)
    assert cm.num_springs == len(a)
    grid_rest = {(max(i, j), min(i, j)): r for i, j, r in zip(a.tolist(), b.tolist(), rest.tolist())}
    mesh_rest = {(i, j): r for i, j, r in zip(cm.spring_a.tolist(), cm.spring_b.tolist(), cm.rest_length.tolist())}
    assert mesh_rest == grid_rest  # the OBJ holds the grid's float64 positions exactly
    assert np.array_equal(cm.rest_positions, grid.rest_positions)
    assert np.allclose(cm.mass, grid.mass, rtol=1e-15, atol=0)
    assert np.array_equal(cm.pinned, grid.pinned)
    cs184 = {tuple(np.roll(t, -int(np.argmin(t)))) for t in grid_triangles(nw, nh).tolist()}
    assert {tuple(np.roll(t, -int(np.argmin(t)))) for t in cm.triangles.tolist()} == cs184
    assert np.array_equal(cm.uvs, cloth_mesh_from_grid(grid).uvs)


def test_build_cloth_mesh_of_a_grid_scene_is_the_grids():
    scene = small_grid_scene(4, 3, [[0, 0]])
    cm, expected = build_cloth_mesh(scene), cloth_mesh_from_grid(build_grid(scene))
    for name in ("spring_a", "spring_b", "spring_kind", "rest_length", "mass", "pinned", "triangles"):
        assert np.array_equal(getattr(cm, name), getattr(expected, name)), name


# -- scene keys ---------------------------------------------------------------------------------------------------


@pytest.fixture
def square_obj(tmp_path) -> Path:
    """A 3 x 3 quad grid (16 vertices) in a folder of its own, beside where the scene file goes."""
    points, faces = quad_grid_with_cells(np.ones((3, 3)))
    (tmp_path / "meshes").mkdir()
    path = tmp_path / "meshes" / "square.obj"
    write_obj(path, mesh_from_faces(points, faces))
    return path


def mesh_cloth(**changes):
    return {"cloth": {"mesh": "meshes/square.obj", **MATERIAL, **changes}}


def test_mesh_scene_loads_relative_to_the_scene_file(tmp_path, square_obj, monkeypatch):
    scene_file = write(tmp_path / "scene.json", json.dumps(mesh_cloth(pinned_vertices=[0, 3], mass="uniform",
                                                                      transform={"translate": [0, 1, 0]})))
    monkeypatch.chdir(square_obj.parent)  # not the scene's folder
    scene = load_scene(scene_file)
    c = scene.cloth
    assert c.mesh == str(square_obj) and c.pinned_indices == (0, 3) and c.num_points == 16
    assert c.enable_structural and c.enable_shearing and c.enable_bending
    assert np.allclose(c.geometry.points, read_mesh(square_obj).points + [0, 1, 0])
    again = parse_scene(json.loads(json.dumps(scene.to_dict())), source=scene.source)
    assert again == scene
    assert scene.with_cloth(ks=10.0).cloth.ks == 10.0
    cm = build_cloth_mesh(scene)
    assert cm.pinned.nonzero()[0].tolist() == [0, 3]
    assert cm.mass.sum() == pytest.approx(150.0 * 0.09, rel=1e-12)


def test_mesh_scene_transform_scales_rotates_then_translates(tmp_path, square_obj):
    data = mesh_cloth(transform={"scale": 2, "rotate": [90, 0, 0], "translate": [1, 0, 0]})
    scene = parse_scene(data, source="t.json", base_dir=tmp_path)
    p = read_mesh(square_obj).points
    # Scale 2, then a quarter turn about x ((y, z) -> (-z, y)), then the translation.
    expected = np.stack([2 * p[:, 0] + 1, -2 * p[:, 2], 2 * p[:, 1]], axis=1)
    assert np.allclose(scene.cloth.geometry.points, expected, atol=1e-12)


@pytest.mark.parametrize("changes, message", [
    ({"foo": 1}, "unknown key 'cloth.foo' (expected one of: damping, density, enable_bending"),
    ({"ks": "stiff"}, "'cloth.ks' expected a finite number >= 0"),
    ({"enable_bending": 1}, "'cloth.enable_bending' expected true or false, got 1"),
    ({"mass": "lumped"}, "'cloth.mass' expected \"area\" or \"uniform\", got \"lumped\""),
    ({"pinned_vertices": [0, 16]}, "'cloth.pinned_vertices[1]' = 16 is out of range: the mesh has 16 vertices (0 to 15)"),
    ({"pinned_vertices": [-1]}, "'cloth.pinned_vertices[0]' = -1 is out of range"),
    ({"pinned_vertices": [[0, 0]]}, "'cloth.pinned_vertices[0]' expected a vertex index (an integer >= 0)"),
    ({"pinned_vertices": 3}, "'cloth.pinned_vertices' expected a list of vertex indices (0-based), got 3"),
    ({"pinned": [[0, 0]]}, "a cloth given by 'cloth.mesh' takes 'pinned_vertices'"),
    ({"num_width_points": 4}, "'cloth.num_width_points' is a key of the CS184 grid"),
    ({"mesh": "meshes/none.obj"}, "'cloth.mesh' = \"meshes/none.obj\": no such file"),
    ({"mesh": 3}, "'cloth.mesh' expected the path of an OBJ or USD file"),
    ({"mesh": "meshes/square.stl"}, "is not an OBJ or USD file"),
    ({"prim": "/World/Cloth"}, "an OBJ file has no prims"),
    ({"prim": "World"}, "'cloth.prim' expected the path of a prim"),
    ({"transform": {"scale": -1}}, "'cloth.transform.scale' expected a number > 0"),
    ({"transform": {"shear": 1}}, "unknown key 'cloth.transform.shear'"),
    ({"density": 1e-12}, "the smallest vertex mass ('cloth.density' x the vertex's share"),
])
def test_mesh_scene_key_errors(tmp_path, square_obj, changes, message):
    data = mesh_cloth(**changes)
    with pytest.raises(SceneError) as e:
        parse_scene(data, source="scene.json", base_dir=tmp_path)
    assert str(e.value).startswith("scene.json: ") and message in str(e.value)


def test_mesh_scene_needs_the_material(tmp_path, square_obj):
    for key in MATERIAL:
        data = mesh_cloth()
        data["cloth"].pop(key)
        with pytest.raises(SceneError, match=f"^scene.json: missing key 'cloth.{key}' "):
            parse_scene(data, source="scene.json", base_dir=tmp_path)


def test_mesh_scene_names_the_mesh_file_and_face(tmp_path):
    write(tmp_path / "flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with pytest.raises(MeshError) as e:
        parse_scene({"cloth": {"mesh": "flat.obj", **MATERIAL}}, source="scene.json", base_dir=tmp_path)
    assert str(e.value) == (f"scene.json: 'cloth.mesh': {tmp_path / 'flat.obj'}: face 0 (line 4) has zero area: "
                            "its vertices are collinear; remove it or move its vertices apart")


def test_reading_an_obj_scene_loads_no_usd():
    code = ("import sys, tempfile, os\n"
            "from warpcloth import parse_scene\n"
            "from warpcloth.mesh_model import build_cloth_mesh\n"
            "d = tempfile.mkdtemp(); p = os.path.join(d, 't.obj')\n"
            "open(p, 'w').write('v 0 0 0\\nv 1 0 0\\nv 0 1 0\\nf 1 2 3\\n')\n"
            "s = parse_scene({'cloth': {'mesh': p, 'ks': 1, 'density': 1, 'damping': 0, 'thickness': 0}})\n"
            "build_cloth_mesh(s)\n"
            "print('pxr' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# -- a USD stage as the scene -------------------------------------------------------------------------------------

STAGE = """#usda 1.0
(
    upAxis = "{up}"
    metersPerUnit = {units}
)
def Xform "World"
{{
    def Mesh "Cloth"
    {{
        double3 xformOp:translate = (0, 1, 0)
        uniform token[] xformOpOrder = ["xformOp:translate"]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 0, 1), (1, 0, 1), (2, 0, 1)]
        int[] faceVertexCounts = [4, 4]
        int[] faceVertexIndices = [0, 3, 4, 1, 1, 4, 5, 2]
        custom bool warpcloth:cloth = true
        {cloth}
    }}
    def Sphere "Ball"
    {{
        double radius = 0.5
        double3 xformOp:translate = (1, 0.2, 0.5)
        float3 xformOp:scale = (2, 2, 2)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]
        custom bool warpcloth:collider = true
        custom double warpcloth:friction = 0.4
    }}
    {extra}
}}
"""
CLOTH_ATTRIBUTES = """custom double warpcloth:ks = 5000
        custom double warpcloth:density = 150
        custom double warpcloth:damping = 0.2
        custom double warpcloth:thickness = 0.01
        custom int[] warpcloth:pinned_vertices = [0, 2]
        custom bool warpcloth:enable_bending = false
        custom string warpcloth:mass = "uniform"
        custom int warpcloth:simulation_steps = 20"""


def stage_file(tmp_path, up="Y", units=1.0, cloth=CLOTH_ATTRIBUTES, extra=""):
    return write(tmp_path / "stage.usda", STAGE.format(up=up, units=units, cloth=cloth, extra=extra))


def test_usd_stage_as_a_scene(tmp_path):
    path = stage_file(tmp_path)
    scene = load_scene(path)
    c = scene.cloth
    assert (c.mesh, c.prim) == (str(path), "/World/Cloth")
    assert (c.ks, c.density, c.damping, c.thickness, c.mass) == (5000, 150, 0.2, 0.01, "uniform")
    assert c.pinned_vertices == (0, 2) and not c.enable_bending and c.enable_shearing
    assert np.allclose(c.geometry.points[:, 1], 1.0)  # the prim's transform applied
    assert scene.simulation.simulation_steps == 20 and scene.simulation.gravity == (0.0, -9.8, 0.0)
    assert scene.sphere.origin == (1.0, 0.2, 0.5) and scene.sphere.radius == 1.0 and scene.sphere.friction == 0.4
    assert build_cloth_mesh(scene).num_points == 6
    z_up_cm = load_scene(stage_file(tmp_path, up="Z", units=0.01))
    assert z_up_cm.simulation.gravity == pytest.approx((0.0, 0.0, -980.0))


@pytest.mark.parametrize("cloth, message", [
    (CLOTH_ATTRIBUTES.replace("custom double warpcloth:ks = 5000", ""),
     "missing attribute 'warpcloth:ks' of /World/Cloth (expected a finite number >= 0"),
    (CLOTH_ATTRIBUTES.replace("warpcloth:ks = 5000", "warpcloth:ks = -1"),
     "'warpcloth:ks' of /World/Cloth expected a finite number >= 0"),
    (CLOTH_ATTRIBUTES + "\n        custom double warpcloth:stiffness = 1",
     "/World/Cloth: unknown attribute 'warpcloth:stiffness' (expected one of:"),
    (CLOTH_ATTRIBUTES.replace("[0, 2]", "[0, 6]"),
     "'warpcloth:pinned_vertices[1]' of /World/Cloth = 6 is out of range: the mesh has 6 vertices"),
    (CLOTH_ATTRIBUTES.replace('"uniform"', '"x"'),
     "'warpcloth:mass' of /World/Cloth expected \"area\" or \"uniform\", got \"x\""),
])
def test_usd_stage_refusals_name_prim_and_attribute(tmp_path, cloth, message):
    path = stage_file(tmp_path, cloth=cloth)
    with pytest.raises(SceneError) as e:
        load_scene(path)
    assert str(e.value).startswith(f"{path}: ") and message in str(e.value)


def test_usd_stage_marks(tmp_path):
    path = write(tmp_path / "none.usda", '#usda 1.0\ndef Mesh "M"\n{\n    custom int warpcloth:cloth = 1\n}\n')
    with pytest.raises(SceneError, match="/M: 'warpcloth:cloth' must be a bool"):
        load_scene(path)
    path = write(tmp_path / "none.usda", '#usda 1.0\ndef Xform "M"\n{\n}\n')
    with pytest.raises(SceneError, match="no prim is marked as the cloth; give the cloth's Mesh the attribute"):
        load_scene(path)
    path = write(tmp_path / "cube.usda", '#usda 1.0\ndef Cube "C"\n{\n    custom bool warpcloth:cloth = true\n}\n')
    with pytest.raises(SceneError, match="/C is marked as the cloth .* but is a Cube, not a Mesh"):
        load_scene(path)
    cube = 'def Cube "Box"\n    {\n        custom bool warpcloth:collider = true\n    }'
    with pytest.raises(SceneError, match="/World/Box is marked as a collider .* but is a Cube; a collider is a Mesh"):
        load_scene(stage_file(tmp_path, extra=cube))


TABLE = """def Mesh "Table"
    {{
        point3f[] points = [(-1, 0, -1), (3, 0, -1), (3, 0, 2), (-1, 0, 2)]
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 3, 2, 1]
        custom bool warpcloth:collider = true
        {table}
    }}"""


def test_usd_stage_mesh_colliders(tmp_path):
    scene = load_scene(stage_file(tmp_path, extra=TABLE.format(table="custom double warpcloth:friction = 0.3")))
    assert [(m.prim, m.friction) for m in scene.meshes] == [("/World/Table", 0.3)]
    for table, message in (("", "missing attribute 'warpcloth:friction' of /World/Table"),
                           ("custom double warpcloth:friction = 2",
                            "'warpcloth:friction' of /World/Table expected a finite number in [0, 1]"),
                           ("custom bool warpcloth:cloth = true", "2 prims are marked as the cloth")):
        with pytest.raises(SceneError) as e:
            load_scene(stage_file(tmp_path, extra=TABLE.format(table=table)))
        assert message in str(e.value)
