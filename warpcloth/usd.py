"""Animated USD stages of a simulated cloth, written and read back with usd-core (``pxr``).

Stage layout: up axis Y, metersPerUnit 1, timeCodesPerSecond = framesPerSecond = the scene's frames_per_sec, time
code k = frame k (the state after k * simulation_steps substeps; frame 0 is the initial state). ``/World/Cloth`` is
a ``UsdGeom.Mesh`` whose topology, UVs (``primvars:st``) and display colour are written once and whose ``points``,
``normals`` and ``extent`` are sampled per frame, in the scene's point order ``y * nw + x`` and scene units with no
transform. ``/World/Sphere`` and ``/World/Plane`` (a finite quad) stand for the colliders. The scene itself is kept
in the stage's customData (``warpcloth:scene``, JSON) so that a stage can be traced back to what produced it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from .atomic import atomic_output
from .geometry import plane_square, vertex_normals
from .model import grid_triangles, grid_uvs
from .scene import Scene, SceneError, parse_scene

__all__ = ["UsdTrajectory", "read_trajectory", "write_usd"]

CLOTH_PATH = "/World/Cloth"
SCENE_KEY = "warpcloth:scene"
CLOTH_COLOR = (0.75, 0.32, 0.28)


def write_usd(path: str | os.PathLike, scene: Scene, trajectory: np.ndarray, metadata: dict | None = None) -> None:
    """Writes ``trajectory`` (F+1, N, 3) of ``scene`` as an animated stage at ``path``.

    ``.usda`` is written as text, ``.usd``/``.usdc`` as binary crate. The stage is written to a temporary file
    beside ``path`` and renamed over it only when complete, so a failure never leaves a half-written file.

    Raises:
        ValueError: the trajectory's shape does not match the scene, or it holds non-finite values.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".usda", ".usd", ".usdc"):
        raise ValueError(f"{path}: the output must end in .usda, .usd or .usdc")
    traj = np.asarray(trajectory, dtype=np.float64)
    c = scene.cloth
    n = c.num_points
    if traj.ndim != 3 or traj.shape[1:] != (n, 3):
        raise ValueError(f"trajectory must have shape (frames + 1, {n}, 3) for this scene, got {traj.shape}")
    if not np.isfinite(traj).all():
        raise ValueError("trajectory holds non-finite positions; refusing to write them")

    with atomic_output(path) as tmp:
        layer_format = "usda" if ext == ".usda" else "usdc"
        stage = Usd.Stage.CreateInMemory()
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        fps = scene.simulation.frames_per_sec
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(len(traj) - 1)
        world = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(world.GetPrim())

        tris = grid_triangles(c.num_width_points, c.num_height_points)
        mesh = UsdGeom.Mesh.Define(stage, CLOTH_PATH)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(tris)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(tris.ravel().tolist()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDoubleSidedAttr(True)
        mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*CLOTH_COLOR)]))
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.vertex)
        st.Set(Vt.Vec2fArray.FromNumpy(grid_uvs(c.num_width_points, c.num_height_points).astype(np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        points_attr, normals_attr, extent_attr = mesh.CreatePointsAttr(), mesh.CreateNormalsAttr(), mesh.CreateExtentAttr()
        for k, frame in enumerate(traj):
            p32 = frame.astype(np.float32)
            points_attr.Set(Vt.Vec3fArray.FromNumpy(p32), k)
            normals_attr.Set(Vt.Vec3fArray.FromNumpy(vertex_normals(frame, tris).astype(np.float32)), k)
            extent_attr.Set(Vt.Vec3fArray([Gf.Vec3f(*p32.min(axis=0).tolist()), Gf.Vec3f(*p32.max(axis=0).tolist())]), k)

        if scene.sphere is not None:
            sphere = UsdGeom.Sphere.Define(stage, "/World/Sphere")
            sphere.CreateRadiusAttr(scene.sphere.radius)
            r = scene.sphere.radius
            sphere.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-r, -r, -r), Gf.Vec3f(r, r, r)]))
            sphere.AddTranslateOp().Set(Gf.Vec3d(*scene.sphere.origin))
        if scene.plane is not None:
            # The square the renderer draws, its corners in counter-clockwise order about the normal.
            quad = plane_square(scene.plane.point, scene.plane.normal)[2][[0, 1, 3, 2]]
            plane = UsdGeom.Mesh.Define(stage, "/World/Plane")
            plane.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(quad.astype(np.float32)))
            plane.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
            plane.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
            plane.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*quad.min(0).tolist()), Gf.Vec3f(*quad.max(0).tolist())]))
            plane.CreateDoubleSidedAttr(True)

        data = {SCENE_KEY: json.dumps(scene.to_dict()), "warpcloth:source": scene.source}
        for key, value in (metadata or {}).items():
            data[f"warpcloth:{key}"] = value if isinstance(value, (str, int, float, bool)) else json.dumps(value)
        stage.GetRootLayer().customLayerData = data
        stage.GetRootLayer().Export(tmp, args={"format": layer_format})


@dataclass(frozen=True)
class UsdTrajectory:
    """Point samples of one point-based mesh read from a stage.

    Attributes:
        points: (F, N, 3) float64, scene units, one row per entry of ``frames``.
        frames: time codes of the samples (frame numbers for a stage written by warpcloth).
        frames_per_sec: the stage's timeCodesPerSecond.
        scene: the Scene the stage was written from (``None`` for a stage not written by warpcloth).
        mesh_path: the prim the points came from.
    """

    points: np.ndarray
    frames: list[int]
    frames_per_sec: float
    scene: Scene | None
    mesh_path: str


def read_trajectory(path: str | os.PathLike, num_points: int | None = None) -> UsdTrajectory:
    """Reads the animated points of ``/World/Cloth``, or of the one point-based mesh of another stage.

    Args:
        path: a .usda/.usd/.usdc stage.
        num_points: if given, the mesh must have this many points (the first mesh that has is taken).

    Raises:
        SceneError: the stage cannot be opened, holds no suitable mesh, or its warpcloth scene is invalid.
    """
    from pxr import Usd, UsdGeom

    path = os.fspath(path)
    if not os.path.exists(path):
        raise SceneError(f"{path}: no such stage")
    stage = Usd.Stage.Open(path)
    if stage is None:
        raise SceneError(f"{path}: cannot open as a USD stage")
    prim = stage.GetPrimAtPath(CLOTH_PATH)
    if not prim or not prim.IsA(UsdGeom.PointBased):
        candidates = [p for p in stage.Traverse() if p.IsA(UsdGeom.PointBased)]
        if num_points is not None:
            candidates = [p for p in candidates if len(UsdGeom.PointBased(p).GetPointsAttr().Get() or []) == num_points]
        if len(candidates) != 1:
            raise SceneError(f"{path}: expected {CLOTH_PATH} or exactly one point-based mesh"
                             f"{'' if num_points is None else f' with {num_points} points'}, found {len(candidates)}")
        prim = candidates[0]
    attr = UsdGeom.PointBased(prim).GetPointsAttr()
    times = attr.GetTimeSamples()
    if not times:
        times = [Usd.TimeCode.Default()]
        frames = [0]
    else:
        frames = [int(round(t)) for t in times]
    points = np.stack([np.asarray(attr.Get(t), dtype=np.float64) for t in times])
    if num_points is not None and points.shape[1] != num_points:
        raise SceneError(f"{path}: the mesh {prim.GetPath()} has {points.shape[1]} points, expected {num_points}")
    scene = None
    data = stage.GetRootLayer().customLayerData
    if SCENE_KEY in data:
        scene = parse_scene(json.loads(data[SCENE_KEY]), source=f"{path} (customData)")
    return UsdTrajectory(points, frames, float(stage.GetTimeCodesPerSecond()), scene, str(prim.GetPath()))
