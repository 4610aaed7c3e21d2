"""USD stages written by warpcloth reopen with usd-core and hold the layout the core issue specifies."""

import json
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom

import warpcloth
from warpcloth import Simulator, load_scene
from warpcloth.usd import read_trajectory

SCENES = Path(__file__).resolve().parent.parent / "scenes"


@pytest.fixture(scope="module")
def sphere_run():
    sc = load_scene(SCENES / "sphere.json")
    return sc, Simulator(sc).rollout(4)


@pytest.mark.parametrize("ext", [".usda", ".usdc", ".usd"])
def test_stage_layout(tmp_path, sphere_run, ext):
    sc, traj = sphere_run
    path = tmp_path / f"out{ext}"
    warpcloth.write_usd(path, sc, traj)
    text_head = path.read_bytes()[:8]
    assert text_head.startswith(b"#usda") == (ext == ".usda")  # .usd and .usdc are binary crate
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 90 and stage.GetFramesPerSecond() == 90
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 4)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cloth"))
    assert mesh
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get())
    assert len(counts) == 2 * 49 * 49 and (counts == 3).all()
    assert not mesh.GetFaceVertexIndicesAttr().GetTimeSamples()  # topology written once
    assert mesh.GetPointsAttr().GetTimeSamples() == [0, 1, 2, 3, 4]
    assert mesh.GetNormalsAttr().GetTimeSamples() == [0, 1, 2, 3, 4]
    assert mesh.GetExtentAttr().GetTimeSamples() == [0, 1, 2, 3, 4]
    for k in range(5):
        points = np.array(mesh.GetPointsAttr().Get(k))
        assert np.allclose(points, traj[k], atol=1e-7)  # scene order, scene units, no transform
        lo, hi = np.array(mesh.GetExtentAttr().Get(k))
        assert np.allclose(lo, points.min(0)) and np.allclose(hi, points.max(0))
        normals = np.array(mesh.GetNormalsAttr().Get(k))
        assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert np.allclose(np.array(mesh.GetNormalsAttr().Get(0)), [0, 1, 0], atol=1e-6)  # flat horizontal cloth, up
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    uv = np.array(st.Get())
    assert st.GetInterpolation() == UsdGeom.Tokens.vertex and uv.shape == (2500, 2)
    assert np.allclose(uv[0], [0, 0]) and np.allclose(uv[-1], [1, 1])
    assert mesh.GetDisplayColorAttr().Get() is not None
    assert not mesh.GetPrim().GetAttribute("xformOpOrder").HasValue()
    sphere = UsdGeom.Sphere(stage.GetPrimAtPath("/World/Sphere"))
    assert sphere.GetRadiusAttr().Get() == pytest.approx(0.2)
    world = UsdGeom.Xformable(sphere).ComputeLocalToWorldTransform(0).ExtractTranslation()
    assert np.allclose(list(world), [0.5, 0.2, 0.5])
    data = stage.GetRootLayer().customLayerData
    assert json.loads(data["warpcloth:scene"])["cloth"]["ks"] == 5000.0


def test_plane_is_a_finite_quad(tmp_path):
    sc = load_scene(SCENES / "plane.json")
    path = tmp_path / "plane.usda"
    warpcloth.write_usd(path, sc, Simulator(sc).rollout(1))
    stage = Usd.Stage.Open(str(path))  # keep the stage alive while its prims are used
    plane = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Plane"))
    corners = np.array(plane.GetPointsAttr().Get())
    assert corners.shape == (4, 3) and np.allclose(corners[:, 1], 0.0)
    assert list(plane.GetFaceVertexCountsAttr().Get()) == [4]


def test_read_back_round_trip(tmp_path, sphere_run):
    sc, traj = sphere_run
    path = tmp_path / "round.usdc"
    warpcloth.write_usd(path, sc, traj)
    back = read_trajectory(path)
    assert back.frames == [0, 1, 2, 3, 4] and back.frames_per_sec == 90
    assert np.allclose(back.points, traj, atol=1e-7)
    assert back.scene.cloth == sc.cloth and back.scene.sphere == sc.sphere


def test_failed_write_leaves_nothing_and_keeps_old_file(tmp_path, sphere_run):
    sc, traj = sphere_run
    path = tmp_path / "keep.usda"
    path.write_text("previous content")
    bad = traj.copy()
    bad[2, 10, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        warpcloth.write_usd(path, sc, bad)
    with pytest.raises(ValueError, match="shape"):
        warpcloth.write_usd(path, sc, traj[:, :100])
    assert path.read_text() == "previous content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.usda"]
