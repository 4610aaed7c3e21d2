"""Mesh cloths in: OBJ and USD reading, and the checks a cloth mesh must pass."""

from pathlib import Path

import numpy as np
import pytest

from warpcloth import SceneError
from warpcloth.mesh_io import MeshError, PolygonMesh, check_cloth_mesh, polygon_mesh, read_mesh, write_obj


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
