"""Animated USD stages of a simulated cloth, written and read back with usd-core (``pxr``).

Stage layout: up axis Y, metersPerUnit 1, timeCodesPerSecond = framesPerSecond = the scene's frames_per_sec, time
code k = frame k (the state after k * simulation_steps substeps; frame 0 is the initial state). ``/World/Cloth`` is
a ``UsdGeom.Mesh`` whose topology, UVs (``primvars:st``) and display colour are written once and whose ``points``,
``normals`` and ``extent`` are sampled per frame:

- a CS184 grid: its triangles (two per cell, as CS184), UVs per vertex, points in the scene's order ``y * nw + x``
  and scene units with no transform;
- a mesh cloth: the input's own polygons (``faceVertexCounts`` and ``faceVertexIndices`` as read, quads and
  n-gons kept), its UVs per vertex, or per face corner (``faceVarying``) where the input has seams, none where it
  has none, and the transform that placed it (the scene's ``transform``, then a USD input's own local-to-world
  matrix) as the prim's xformOps, its points in the input's own coordinates: at frame 0 the prim is the input
  prim, moved only as the scene moved it. A USD input's up axis and metersPerUnit are the stage's.

``/World/Sphere`` and ``/World/Plane`` (a finite quad) stand for the colliders, and ``/World/MeshColliders/Mesh<k>``
for the scene's mesh colliders, each with its input's polygons (wound outward where it is closed) and its points
in the world, written once or, where it moves, at every frame up to the last one it moves in. The scene itself is
kept in the stage's customData (``warpcloth:scene``, JSON) so that a stage can be traced back to what produced it;
a mesh scene names its mesh files there by absolute path, and reading the stage back reads them.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass

import numpy as np

from .atomic import atomic_output
from .geometry import plane_square, vertex_normals
from .model import grid_triangles, grid_uvs
from .scene import MeshCloth, Scene, SceneError, parse_scene

__all__ = ["UsdTrajectory", "read_trajectory", "write_usd"]

CLOTH_PATH = "/World/Cloth"
MESH_COLLIDERS_PATH = "/World/MeshColliders"
SCENE_KEY = "warpcloth:scene"
CLOTH_COLOR = (0.75, 0.32, 0.28)
FLOAT32_MAX = float(np.finfo(np.float32).max)  # points are stored as float32 (point3f[])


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
    try:
        traj = np.asarray(trajectory, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: the trajectory must be an array of numbers of shape (frames + 1, N, 3): {e}") from None
    c = scene.cloth
    n = c.num_points
    if traj.ndim != 3 or traj.shape[1:] != (n, 3):
        raise ValueError(f"{path}: trajectory must have shape (frames + 1, {n}, 3) for this scene, got {traj.shape}")
    if not np.isfinite(traj).all():
        raise ValueError(f"{path}: trajectory holds non-finite positions; refusing to write them")
    if traj.size and np.abs(traj).max() > FLOAT32_MAX:
        raise ValueError(f"{path}: trajectory holds positions up to {np.abs(traj).max():.3g} in magnitude, beyond the "
                         f"{FLOAT32_MAX:.3g} of the stage's float32 points; refusing to write them as infinities")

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

        mesh = UsdGeom.Mesh.Define(stage, CLOTH_PATH)
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDoubleSidedAttr(True)
        mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*CLOTH_COLOR)]))
        if isinstance(c, MeshCloth):
            tris, traj_local = _mesh_cloth_layout(stage, mesh, c, traj)
        else:
            tris, traj_local = grid_triangles(c.num_width_points, c.num_height_points), traj
            mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(tris)))
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(tris.ravel().tolist()))
            st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                         UsdGeom.Tokens.vertex)
            st.Set(Vt.Vec2fArray.FromNumpy(grid_uvs(c.num_width_points, c.num_height_points).astype(np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        points_attr, normals_attr, extent_attr = mesh.CreatePointsAttr(), mesh.CreateNormalsAttr(), mesh.CreateExtentAttr()
        for k, frame in enumerate(traj_local):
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
        if scene.meshes:
            from .mesh_colliders import collider_geometry

            UsdGeom.Xform.Define(stage, MESH_COLLIDERS_PATH)  # a typed parent, as DCC tools expect of a group
            for k, collider in enumerate(scene.meshes):
                _write_mesh_collider(stage, f"{MESH_COLLIDERS_PATH}/Mesh{k}", collider, collider_geometry(collider),
                                     len(traj))

        data = {SCENE_KEY: json.dumps(scene.to_dict()), "warpcloth:source": scene.source}
        for key, value in (metadata or {}).items():
            data[f"warpcloth:{key}"] = value if isinstance(value, (str, int, float, bool)) else json.dumps(value)
        stage.GetRootLayer().customLayerData = data
        _export(stage.GetRootLayer(), tmp, layer_format, path)


def _mesh_cloth_layout(stage, mesh, cloth: MeshCloth, traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Writes a mesh cloth's polygons, UVs and placing transform on ``mesh``; returns its fan triangles (for the
    normals) and the trajectory in the prim's own coordinates (the inverse of that transform applied)."""
    from pxr import Gf, Sdf, UsdGeom, Vt

    from .mesh_io import fan_triangles

    g = cloth.geometry
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray(np.asarray(g.face_counts).tolist()))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(np.asarray(g.face_indices).tolist()))
    uvs, interpolation = (g.uvs, UsdGeom.Tokens.vertex) if g.uvs is not None else (g.corner_uvs,
                                                                                     UsdGeom.Tokens.faceVarying)
    if uvs is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, interpolation)
        st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(uvs, dtype=np.float32)))
    source = _source_matrix(g)
    if source is not None:
        UsdGeom.SetStageUpAxis(stage, source[1])
        UsdGeom.SetStageMetersPerUnit(stage, source[2])
    pose = cloth.transform
    xform = UsdGeom.Xformable(mesh)
    double = UsdGeom.XformOp.PrecisionDouble
    if pose.translate != (0.0, 0.0, 0.0):
        xform.AddTranslateOp(double).Set(Gf.Vec3d(*pose.translate))
    if pose.rotate != (0.0, 0.0, 0.0):
        xform.AddRotateXYZOp(double).Set(Gf.Vec3d(*pose.rotate))
    if pose.scale != (1.0, 1.0, 1.0):
        xform.AddScaleOp(double).Set(Gf.Vec3d(*pose.scale))
    if source is not None and source[0] is not None:
        xform.AddTransformOp(double, "source").Set(source[0])
    tris = fan_triangles(g.face_counts, g.face_indices)[0]
    if not xform.GetOrderedXformOps():
        return tris, traj
    row = np.array(xform.ComputeLocalToWorldTransform(0))  # as USD composes it: row vectors, p' = [p, 1] M
    local = (traj - row[3, :3]) @ np.linalg.inv(row[:3, :3])
    if not np.isfinite(local).all() or np.abs(local).max() > FLOAT32_MAX:
        raise ValueError(f"{cloth.mesh}: the cloth's transform cannot be undone in float32 (its matrix is "
                         "singular or too small); refusing to write its points")
    return tris, local


def _source_matrix(geometry):
    """A USD input's ``(local-to-world matrix or None where it is the identity, up axis, metersPerUnit)``, at the
    time it was read; None for an OBJ input."""
    from pxr import Gf, Usd, UsdGeom

    if geometry.prim is None:
        return None
    stage = Usd.Stage.Open(geometry.source)
    matrix = UsdGeom.Xformable(stage.GetPrimAtPath(geometry.prim)).ComputeLocalToWorldTransform(
        Usd.TimeCode.EarliestTime())
    identity = Gf.IsClose(matrix, Gf.Matrix4d(1.0), 0.0)
    return None if identity else matrix, UsdGeom.GetStageUpAxis(stage), UsdGeom.GetStageMetersPerUnit(stage)


def _write_mesh_collider(stage, path: str, collider, geometry, frames: int) -> None:
    """A mesh collider as a ``UsdGeom.Mesh`` of its input's polygons (wound as its triangles were oriented): its
    points once, or at every frame up to the last one it moves in (USD holds the last sample after it, as the
    simulation held the collider)."""
    from pxr import Gf, Usd, UsdGeom, Vt

    counts, indices = _collider_polygons(collider, geometry)
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray(counts.tolist()))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(indices.tolist()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateDoubleSidedAttr(not geometry.closed)
    points_attr, extent_attr = mesh.CreatePointsAttr(), mesh.CreateExtentAttr()
    times = range(min(frames, geometry.last_frame + 1)) if geometry.moving else [Usd.TimeCode.Default()]
    for time in times:
        p32 = geometry.points_at(0 if isinstance(time, Usd.TimeCode) else time).astype(np.float32)
        points_attr.Set(Vt.Vec3fArray.FromNumpy(p32), time)
        extent_attr.Set(Vt.Vec3fArray([Gf.Vec3f(*p32.min(axis=0).tolist()), Gf.Vec3f(*p32.max(axis=0).tolist())]),
                        time)


def _collider_polygons(collider, geometry) -> tuple[np.ndarray, np.ndarray]:
    """The collider file's polygons (counts, indices), each reversed where the collider's triangles were turned to
    face out (warpcloth.mesh_colliders orients a closed mesh); its triangles where the file's fan is not theirs."""
    from .mesh_io import _reversed_corners, fan_triangles, read_mesh

    mesh = read_mesh(collider.mesh, collider.prim)
    counts, indices = np.asarray(mesh.face_counts), np.asarray(mesh.face_indices)
    fan = fan_triangles(counts, indices)[0]
    if np.array_equal(fan, geometry.triangles):
        return counts, indices
    if np.array_equal(fan[:, [0, 2, 1]], geometry.triangles):
        return counts, indices[_reversed_corners(counts)]
    return np.full(len(geometry.triangles), 3), np.asarray(geometry.triangles).ravel()


def _export(layer, tmp: str, layer_format: str, path: str) -> None:
    """Writes ``layer`` to ``tmp``; a failure (a full disk, a file-size limit) is an ``OSError`` naming ``path``.

    USD reports a failed write as a ``Tf.ErrorException`` holding a chain of C++ error records; its first record
    that quotes the system's reason ("No space left on device", "File too large") is the one a user can act on.
    """
    from pxr import Tf

    try:
        written = layer.Export(tmp, args={"format": layer_format})
    except Tf.ErrorException as e:
        reasons = re.findall(r"Error occurred writing file: ([^'\n]+)", str(e))
        reason = reasons[0] if reasons else str(e).strip().splitlines()[0][:200]
        raise OSError(f"{path}: could not write the stage: {reason}") from None
    if not written:
        raise OSError(f"{path}: could not write the stage (USD's export failed)")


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
    """Reads the animated points of ``/World/Cloth``, or of the one point-based mesh of another stage, in the world:
    the prim's transform (a mesh cloth's placing transform, or a foreign stage's xformOps) applied at each frame.

    Args:
        path: a .usda/.usd/.usdc stage.
        num_points: if given, the mesh must have this many points (the first mesh that has is taken).

    Raises:
        SceneError: naming the file: it is missing, empty, not a USD stage (truncated, random bytes, JSON under a
            USD name), holds no suitable mesh, a mesh whose points are missing, change count, are non-finite or do
            not match ``num_points`` or the stage's own scene, or its warpcloth scene is invalid.
    """
    path = os.fspath(path)
    stage = _open_stage(path)
    prim = _cloth_prim(stage, path, num_points)
    frames, points = _point_samples(prim, path)
    if num_points is not None and points.shape[1] != num_points:
        raise SceneError(f"{path}: the mesh {prim.GetPath()} has {points.shape[1]} points, expected {num_points} "
                         "(the scene's num_width_points x num_height_points)")
    scene = _stage_scene(stage, path)
    if scene is not None and scene.cloth.num_points != points.shape[1]:
        c = scene.cloth
        cloth = (f"a mesh cloth of {c.num_points} vertices" if isinstance(c, MeshCloth) else
                 f"{c.num_width_points} x {c.num_height_points} = {c.num_points}")
        raise SceneError(f"{path}: the mesh {prim.GetPath()} has {points.shape[1]} points, but the stage's own scene "
                         f"({SCENE_KEY}) has {cloth}: the stage was edited or is not one warpcloth wrote")
    return UsdTrajectory(points, frames, float(stage.GetTimeCodesPerSecond()), scene, str(prim.GetPath()))


def _open_stage(path: str):
    """The stage at ``path``, or a SceneError that names the file and says why it is not one."""
    from pxr import Usd

    if not os.path.exists(path):
        raise SceneError(f"{path}: no such stage")
    if os.path.isdir(path):
        raise SceneError(f"{path}: a folder, not a USD stage")
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError as e:
        raise SceneError(f"{path}: cannot read the stage ({e.strerror})") from None
    if not head:
        raise SceneError(f"{path}: the file is empty; expected a USD stage (.usda text or .usd/.usdc crate)")
    if head.lstrip()[:1] in (b"{", b"["):
        raise SceneError(f"{path}: the file holds JSON (a scene file?), not a USD stage; a stage is what "
                         "`warpcloth simulate --out` writes")
    try:
        stage = Usd.Stage.Open(path)
    except RuntimeError as e:  # pxr's Tf.ErrorException: a parse error, a truncated or foreign file
        raise SceneError(f"{path}: cannot open as a USD stage (truncated, damaged or not USD): "
                         f"{_usd_reason(e)}") from None
    if stage is None:
        raise SceneError(f"{path}: cannot open as a USD stage (truncated, damaged or not USD)")
    return stage


def _usd_reason(error: Exception) -> str:
    """What pxr says went wrong, without its C++ function and source line: "... : 'the reason'"."""
    text = " ".join(line.strip() for line in str(error).splitlines() if line.strip())
    found = re.search(r" : '(.*)'", text)
    return (found.group(1) if found else text or type(error).__name__)[:200]


def _point_count(prim) -> int | None:
    from pxr import UsdGeom

    attr = UsdGeom.PointBased(prim).GetPointsAttr()
    times = attr.GetTimeSamples()
    value = attr.Get(times[0]) if times else attr.Get()
    return None if value is None else len(value)


def _cloth_prim(stage, path: str, num_points: int | None):
    """``/World/Cloth``, else the one point-based mesh (with ``num_points`` points, where given)."""
    from pxr import UsdGeom

    prim = stage.GetPrimAtPath(CLOTH_PATH)
    if prim and prim.IsA(UsdGeom.PointBased):
        return prim
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.PointBased)]
    if not meshes:
        raise SceneError(f"{path}: the stage holds no cloth mesh: no {CLOTH_PATH} and no other point-based mesh")
    candidates = meshes if num_points is None else [p for p in meshes if _point_count(p) == num_points]
    if len(candidates) == 1:
        return candidates[0]
    listed = ", ".join(f"{p.GetPath()} ({_point_count(p)} points)" for p in meshes[:6])
    wanted = "" if num_points is None else f" with {num_points} points (the scene's)"
    raise SceneError(f"{path}: no {CLOTH_PATH}, and {len(candidates)} point-based meshes{wanted} where one was "
                     f"expected; the stage has {listed}")


def _point_samples(prim, path: str) -> tuple[list[int], np.ndarray]:
    """The frames and (F, N, 3) float64 points of a mesh, refused unless every sample is N finite points."""
    from pxr import Usd, UsdGeom

    attr = UsdGeom.PointBased(prim).GetPointsAttr()
    times = attr.GetTimeSamples()
    frames = [round(t) for t in times] if times else [0]
    if len(set(frames)) != len(frames):
        raise SceneError(f"{path}: the mesh {prim.GetPath()} has time samples that do not round to distinct frames")
    samples = [attr.Get(t) for t in times] if times else [attr.Get(Usd.TimeCode.Default())]
    arrays = [_frame_points(value, prim, frame, path) for frame, value in zip(frames, samples)]
    counts = sorted({len(a) for a in arrays})
    if len(counts) > 1:
        raise SceneError(f"{path}: the mesh {prim.GetPath()} changes its point count between frames ({counts[0]} to "
                         f"{counts[-1]}); a cloth keeps the same points in every frame")
    points = _in_world(prim, times, np.stack(arrays))
    finite = np.isfinite(points).all(axis=(1, 2))
    if not finite.all():
        first = frames[int(np.argmin(finite))]
        raise SceneError(f"{path}: the mesh {prim.GetPath()} holds non-finite points (NaN or infinity) in "
                         f"{int((~finite).sum())} of its {len(frames)} frames, first at frame {first}")
    return frames, points


def _in_world(prim, times, points: np.ndarray) -> np.ndarray:
    """(F, N, 3) points moved by the prim's local-to-world transform at each sample's time (unchanged where it is
    the identity, as on a grid cloth's stage)."""
    from pxr import Usd, UsdGeom

    xform = UsdGeom.Xformable(prim)
    moving, p = False, prim
    while p and not p.IsPseudoRoot():  # the prim's own ops or any parent's may be animated
        moving = moving or (p.IsA(UsdGeom.Xformable) and UsdGeom.Xformable(p).TransformMightBeTimeVarying())
        p = p.GetParent()
    at = list(times) if times and moving else [times[0] if times else Usd.TimeCode.Default()]
    out = points
    for k, time in enumerate(at):
        row = np.array(xform.ComputeLocalToWorldTransform(time))  # row vectors: p' = [p, 1] M
        if np.array_equal(row, np.eye(4)):
            continue
        rows = slice(k, k + 1) if len(at) > 1 else slice(None)
        out = out.copy() if out is points else out
        out[rows] = points[rows] @ row[:3, :3] + row[3, :3]
    return out


def _frame_points(value, prim, frame: int, path: str) -> np.ndarray:
    if value is None or len(value) == 0:
        raise SceneError(f"{path}: the mesh {prim.GetPath()} has no points at frame {frame}")
    points = np.asarray(value, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise SceneError(f"{path}: the mesh {prim.GetPath()} holds points of shape {points.shape} at frame {frame}, "
                         "expected (N, 3)")
    return points


def _stage_scene(stage, path: str) -> Scene | None:
    """The scene kept in the stage's customData, or None for a stage warpcloth did not write."""
    data = stage.GetRootLayer().customLayerData
    if SCENE_KEY not in data:
        return None
    text = data[SCENE_KEY]
    where = f"{path} (customData {SCENE_KEY})"
    if not isinstance(text, str):
        raise SceneError(f"{where}: expected the scene as a JSON string, got {type(text).__name__}")
    try:
        scene_data = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise SceneError(f"{where}: not a valid JSON scene ({str(e)[:200]})") from None
    return parse_scene(scene_data, source=f"{path} (customData)")
