"""USD output of mesh cloths and mesh colliders: the input's polygons, UVs and transform survive, and the points
read back are the trajectory's.

No simulation is needed: ``write_usd`` takes any trajectory of the scene's shape, so each test writes a known
motion (the rest shape moved by a made-up displacement) and checks the stage against it, through usd-core's own
composition (``ComputeLocalToWorldTransform``) and through ``read_trajectory``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Usd, UsdGeom

import warpcloth
from warpcloth import parse_scene
from warpcloth.mesh_io import polygon_mesh, transform_matrix, write_obj
from warpcloth.usd import read_trajectory

MATERIAL = {"ks": 5000.0, "density": 150.0, "damping": 0.2, "thickness": 0.0}

# A strip of a triangle, two quads and a pentagon, in the xz-plane, with per-vertex UVs u = x / 4, v = z.
POINTS = np.array([
    [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0],  # the triangle (0, 2, 1)
    [1.0, 0.0, 1.0], [2.0, 0.0, 0.0], [2.0, 0.0, 1.0],  # quads (1, 2, 3, ...) and (1, 3, 5, 4)
    [3.0, 0.0, 0.0], [3.5, 0.0, 0.5], [3.0, 0.0, 1.0],  # the pentagon (4, 5, 8, 7, 6)
])
COUNTS = [3, 3, 4, 5]
INDICES = [0, 2, 1, 1, 2, 3, 1, 3, 5, 4, 4, 5, 8, 7, 6]


def strip(folder, uvs: bool = True) -> str:
    write_obj(folder / "strip.obj", polygon_mesh(POINTS, COUNTS, INDICES, uvs=POINTS[:, [0, 2]] / [4.0, 1.0]
                                                 if uvs else None))
    return "strip.obj"


def scene_of(folder, cloth: dict, **extra) -> warpcloth.Scene:
    return parse_scene({"cloth": {**MATERIAL, **cloth}, **extra}, source=str(folder / "scene.json"), base_dir=folder)


def motion(rest: np.ndarray, frames: int = 3) -> np.ndarray:
    """The rest shape, then lifted and swung a little more at each frame: (frames + 1, N, 3)."""
    rng = np.random.default_rng(4)
    wobble = rng.normal(scale=0.01, size=(frames + 1, *rest.shape))
    wobble[0] = 0.0
    lift = np.arange(frames + 1)[:, None, None] * np.array([0.0, -0.05, 0.02])
    return rest[None] + lift + wobble


def world_points(mesh: UsdGeom.Mesh, frame: int) -> np.ndarray:
    local = np.asarray(mesh.GetPointsAttr().Get(frame), dtype=np.float64)
    m = np.array(UsdGeom.Xformable(mesh).ComputeLocalToWorldTransform(frame))
    return local @ m[:3, :3] + m[3, :3]


def test_mesh_cloth_keeps_its_polygons_uvs_and_transform(tmp_path):
    pose = {"translate": [0.5, 1.0, -0.25], "rotate": [10.0, 30.0, -20.0], "scale": [2.0, 1.0, 0.5]}
    scene = scene_of(tmp_path, {"mesh": strip(tmp_path), "transform": pose})
    traj = motion(scene.cloth.geometry.points)
    warpcloth.write_usd(tmp_path / "out.usda", scene, traj)
    stage = Usd.Stage.Open(str(tmp_path / "out.usda"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cloth"))
    assert list(mesh.GetFaceVertexCountsAttr().Get()) == COUNTS  # the input's polygons, not their triangles
    assert list(mesh.GetFaceVertexIndicesAttr().Get()) == INDICES
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.vertex
    np.testing.assert_allclose(np.asarray(st.Get()), POINTS[:, [0, 2]] / [4.0, 1.0], atol=1e-7)
    # The scene's transform as the prim's ops, and the input's own points under it at frame 0.
    assert list(mesh.GetXformOpOrderAttr().Get()) == ["xformOp:translate", "xformOp:rotateXYZ", "xformOp:scale"]
    np.testing.assert_allclose(np.asarray(mesh.GetPointsAttr().Get(0)), POINTS, atol=1e-6)
    m = transform_matrix(scale=pose["scale"], rotate=pose["rotate"], translate=pose["translate"])
    np.testing.assert_allclose(np.array(UsdGeom.Xformable(mesh).ComputeLocalToWorldTransform(0)).T, m, atol=1e-12)
    for k in range(len(traj)):
        np.testing.assert_allclose(world_points(mesh, k), traj[k], atol=1e-6)
        normals = np.asarray(mesh.GetNormalsAttr().Get(k), dtype=np.float64)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # Flat at rest: every normal is the input's plane's, (0, +-1, 0) in the prim's own frame.
    np.testing.assert_allclose(np.abs(np.asarray(mesh.GetNormalsAttr().Get(0))), [[0.0, 1.0, 0.0]] * 9, atol=1e-6)
    back = read_trajectory(tmp_path / "out.usda")
    assert back.frames == [0, 1, 2, 3] and back.mesh_path == "/World/Cloth"
    np.testing.assert_allclose(back.points, traj, atol=1e-6)
    assert back.scene.cloth == scene.cloth


def test_an_untransformed_mesh_cloth_has_no_ops_and_no_uvs_it_did_not_have(tmp_path):
    scene = scene_of(tmp_path, {"mesh": strip(tmp_path, uvs=False)})
    traj = motion(POINTS)
    warpcloth.write_usd(tmp_path / "out.usdc", scene, traj)
    stage = Usd.Stage.Open(str(tmp_path / "out.usdc"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cloth"))
    assert not mesh.GetXformOpOrderAttr().HasValue()
    assert not UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    np.testing.assert_allclose(np.asarray(mesh.GetPointsAttr().Get(2)), traj[2], atol=1e-6)
    np.testing.assert_allclose(read_trajectory(tmp_path / "out.usdc").points, traj, atol=1e-6)


def test_uv_seams_are_written_face_varying(tmp_path):
    # A band of four quads closed into a square tube: the last quad's corners take u = 1 where the first's take 0.
    ring = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    points = np.concatenate([np.insert(ring, 1, 0.0, axis=1), np.insert(ring, 1, 1.0, axis=1)])
    faces = [[s, (s + 1) % 4, 4 + (s + 1) % 4, 4 + s] for s in range(4)]
    corner_uvs = [(u / 4.0, v) for s in range(4) for u, v in ((s, 0), (s + 1, 0), (s + 1, 1), (s, 1))]
    lines = [f"v {x} {y} {z}" for x, y, z in points] + [f"vt {u} {v}" for u, v in corner_uvs]
    lines += ["f " + " ".join(f"{i + 1}/{4 * s + k + 1}" for k, i in enumerate(face)) for s, face in enumerate(faces)]
    (tmp_path / "band.obj").write_text("\n".join(lines) + "\n")
    scene = scene_of(tmp_path, {"mesh": "band.obj"})
    assert scene.cloth.geometry.uvs is None  # the reader found the seam
    warpcloth.write_usd(tmp_path / "out.usda", scene, motion(points, 1))
    stage = Usd.Stage.Open(str(tmp_path / "out.usda"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cloth"))
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    np.testing.assert_allclose(np.asarray(st.Get()), corner_uvs, atol=1e-7)  # corner by corner, face by face
    assert list(mesh.GetFaceVertexIndicesAttr().Get()) == [i for face in faces for i in face]


USD_CLOTH = """#usda 1.0
(
    upAxis = "Z"
    metersPerUnit = 0.01
)
def Xform "Set"
{{
    double3 xformOp:translate = (10, 20, 30)
    float3 xformOp:scale = (2, 2, 2)
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]
    def Mesh "Cloth"
    {{
        float3 xformOp:rotateXYZ = (90, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
        point3f[] points = {points}
        int[] faceVertexCounts = {counts}
        int[] faceVertexIndices = {indices}
    }}
}}
"""


def test_a_usd_cloth_keeps_its_prim_transform_and_stage_units(tmp_path):
    text = USD_CLOTH.format(points=[tuple(p) for p in POINTS.tolist()], counts=COUNTS, indices=INDICES)
    (tmp_path / "set.usda").write_text(text)
    scene = scene_of(tmp_path, {"mesh": "set.usda", "transform": {"translate": [0.0, 0.0, 5.0]}},
                     simulation={"gravity": [0.0, 0.0, -980.0]})
    traj = motion(scene.cloth.geometry.points)
    warpcloth.write_usd(tmp_path / "out.usda", scene, traj)
    stage = Usd.Stage.Open(str(tmp_path / "out.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z and UsdGeom.GetStageMetersPerUnit(stage) == 0.01
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cloth"))
    assert list(mesh.GetXformOpOrderAttr().Get()) == ["xformOp:translate", "xformOp:transform:source"]
    source_stage = Usd.Stage.Open(str(tmp_path / "set.usda"))
    source = source_stage.GetPrimAtPath("/Set/Cloth")
    expected = np.array(UsdGeom.Xformable(source).ComputeLocalToWorldTransform(0))
    expected[3, 2] += 5.0  # the scene's translation, after the stage's own placement
    np.testing.assert_allclose(np.array(UsdGeom.Xformable(mesh).ComputeLocalToWorldTransform(0)), expected,
                               atol=1e-9)
    np.testing.assert_allclose(np.asarray(mesh.GetPointsAttr().Get(0)), POINTS, atol=1e-5)  # the file's own points
    np.testing.assert_allclose(read_trajectory(tmp_path / "out.usda").points, traj, atol=1e-5)


def test_mesh_colliders_keep_their_polygons_wound_outward(tmp_path):
    # A cube of quads wound inward: the collider turns its triangles out, and the stage its quads with them.
    corners = np.array([(x, y, z) for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)]) * 0.4 + 0.3
    outward = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    inward = [face[::-1] for face in outward]
    write_obj(tmp_path / "cube.obj", polygon_mesh(corners, [4] * 6, np.ravel(inward)))
    collider = {"mesh": "cube.obj", "friction": 0.3, "keyframes": [{"frame": 0}, {"frame": 2, "translate": [0, 1, 0]}]}
    scene = scene_of(tmp_path, {"mesh": strip(tmp_path)}, meshes=[collider])
    warpcloth.write_usd(tmp_path / "out.usda", scene, motion(POINTS, 3))
    stage = Usd.Stage.Open(str(tmp_path / "out.usda"))
    assert stage.GetPrimAtPath("/World/MeshColliders").IsA(UsdGeom.Xform)
    cube = UsdGeom.Mesh(stage.GetPrimAtPath("/World/MeshColliders/Mesh0"))
    assert list(cube.GetFaceVertexCountsAttr().Get()) == [4] * 6
    faces = np.asarray(cube.GetFaceVertexIndicesAttr().Get()).reshape(6, 4)
    points = np.asarray(cube.GetPointsAttr().Get(0), dtype=np.float64)
    np.testing.assert_allclose(points, corners, atol=1e-6)
    for face in faces:  # each face's normal points away from the cube's centre
        a, b, c = points[face[:3]]
        assert np.dot(np.cross(b - a, c - a), a - corners.mean(axis=0)) > 0.0
    assert {tuple(sorted(f)) for f in faces} == {tuple(sorted(f)) for f in outward}
    assert cube.GetPointsAttr().GetTimeSamples() == [0.0, 1.0, 2.0]  # moving up to frame 2, then held
    np.testing.assert_allclose(np.asarray(cube.GetPointsAttr().Get(1)), corners + [0.0, 0.5, 0.0], atol=1e-6)
    assert json.loads(stage.GetRootLayer().customLayerData["warpcloth:scene"])["meshes"][0]["friction"] == 0.3


def test_a_stage_whose_scene_lost_its_mesh_file_says_so(tmp_path):
    scene = scene_of(tmp_path, {"mesh": strip(tmp_path)})
    warpcloth.write_usd(tmp_path / "out.usda", scene, motion(POINTS, 1))
    (tmp_path / "strip.obj").unlink()
    with pytest.raises(warpcloth.SceneError, match=r"'cloth.mesh' = .*strip.obj.*: no such file"):
        read_trajectory(tmp_path / "out.usda")


def test_a_foreign_stage_is_read_in_the_world_under_an_animated_parent(tmp_path):
    # A mesh under an Xform that moves: each frame's points come back moved by that frame's transform.
    text = """#usda 1.0
def Xform "Rig"
{
    double3 xformOp:translate.timeSamples = {0: (0, 0, 0), 1: (0, 1, 0), 2: (0, 3, 0)}
    uniform token[] xformOpOrder = ["xformOp:translate"]
    def Mesh "Cloth"
    {
        point3f[] points.timeSamples = {0: [(0, 0, 0), (1, 0, 0), (0, 0, 1)], 1: [(0, 0, 0), (1, 0, 0), (0, 0, 1)],
                                        2: [(0, 0, 0), (1, 0, 0), (0, 0, 2)]}
        int[] faceVertexCounts = [3]
        int[] faceVertexIndices = [0, 2, 1]
    }
}
"""
    (tmp_path / "rig.usda").write_text(text)
    back = read_trajectory(tmp_path / "rig.usda")
    assert back.scene is None and back.frames == [0, 1, 2]
    np.testing.assert_allclose(back.points[:, :, 1], [[0, 0, 0], [1, 1, 1], [3, 3, 3]])
    np.testing.assert_allclose(back.points[2, 2], [0.0, 3.0, 2.0])
