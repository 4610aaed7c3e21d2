"""Triangle-mesh colliders: their geometry frame by frame, and the stage that resolves them on the device.

A collider's file is read with warpcloth/mesh_io.py (OBJ, or one ``UsdGeom.Mesh`` of a USD stage with its transform
applied), its polygons fan-triangulated. A USD stage whose mesh has time-sampled points or transforms moves the
collider (time code k = frame k); keyframes in the scene move it rigidly (``warpcloth.scene.MeshCollider``). The
vertices of every frame up to the last one that moves are computed once, in float64, and the device interpolates
them linearly within a frame, substep by substep (kernels/collide_mesh.py ``collider_pose_kernel``), refitting the
BVH each substep.

A mesh whose every edge joins two triangles wound against each other is closed: it has an inside, its triangles are
wound outward, and the pass after Provot also pushes out any mass found inside it (a cloth placed through it).
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import warp as wp

from .kernels.collide_mesh import advance_clock_kernel, collider_pose_kernel, mesh_collider_kernel
from .mesh_io import MeshError, fan_triangles, read_mesh, transform_matrix
from .model import surface_offset
from .scene import MeshCollider, Pose, Scene

__all__ = ["ColliderGeometry", "MeshColliders", "collider_geometry"]

# The frames of a moving collider are kept on the device whole: refuse what would not fit in reason.
MAX_FRAME_BYTES = 2 * 1024**3
# Tolerances of the crossing test, as multiples of the precision's epsilon times the coordinates' magnitude: a
# point within this of a face's plane has its side decided by the test, not by rounding, and a crossing point
# within this of a triangle's edge counts as on it (faces overlap by rounding instead of leaving gaps); the float32
# broad phase's box grows by its rounding.
EDGE_TOLERANCE_ULPS = 64.0
BROAD_PHASE_ULPS = 16.0


@dataclass(frozen=True, eq=False)
class ColliderGeometry:
    """A collider's triangles and its vertices frame by frame.

    Attributes:
        triangles: (T, 3) int32 vertex indices; wound outward where ``closed``.
        frames: (F + 1, V, 3) float64 world positions at frames 0 to F, scene units; after F the collider holds
            still (F = 0: a static collider).
        closed: every edge joins exactly two triangles, wound against each other.
        source: the file (and prim), for messages.
    """

    triangles: np.ndarray
    frames: np.ndarray
    closed: bool
    source: str

    @property
    def last_frame(self) -> int:
        return len(self.frames) - 1

    @property
    def moving(self) -> bool:
        return self.last_frame > 0

    def points_at(self, frame: int) -> np.ndarray:
        """(V, 3) float64 vertex positions at a frame (the last frame's after it)."""
        return self.frames[min(max(int(frame), 0), self.last_frame)]


def collider_geometry(collider: MeshCollider) -> ColliderGeometry:
    """The collider's geometry, read from its file (cached while the file is unchanged).

    Raises:
        MeshError: the file is not a mesh this reader accepts, or its points change count or are not finite in a
            frame; or its frames would take more than ``MAX_FRAME_BYTES``.
    """
    try:
        stat = os.stat(collider.mesh)
    except OSError as e:
        raise MeshError(f"{collider.mesh}: cannot read the collider mesh ({e.strerror})") from None
    return _geometry(collider, stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=16)
def _geometry(collider: MeshCollider, mtime_ns: int, size: int) -> ColliderGeometry:
    mesh = read_mesh(collider.mesh, collider.prim)
    triangles, _ = fan_triangles(mesh.face_counts, mesh.face_indices)
    file_frames = _usd_frames(mesh) if mesh.prim is not None else np.asarray(mesh.points)[None]
    last = max(len(file_frames) - 1, collider.keyframes[-1].frame if collider.keyframes else 0)
    nbytes = (last + 1) * file_frames.shape[1] * 3 * 8
    if nbytes > MAX_FRAME_BYTES:
        raise MeshError(f"{mesh.where()}: the collider moves until frame {last}; its {file_frames.shape[1]} vertices "
                        f"over {last + 1} frames would take {nbytes / 1024**3:.1f} GiB, more than "
                        f"{MAX_FRAME_BYTES / 1024**3:.0f} GiB: use fewer frames or a coarser mesh")
    static = _pose_matrix(collider.transform)
    frames = np.empty((last + 1, file_frames.shape[1], 3))
    for f in range(last + 1):
        m = _keyframe_matrix(collider, f) @ static
        frames[f] = file_frames[min(f, len(file_frames) - 1)] @ m[:3, :3].T + m[:3, 3]
    if last > 0 and np.array_equal(frames, np.broadcast_to(frames[:1], frames.shape)):
        frames = frames[:1]  # keyframes that do not move it
    triangles, closed = _orient(triangles.astype(np.int64), frames[0])
    frames.flags.writeable = False
    return ColliderGeometry(triangles=triangles.astype(np.int32), frames=frames, closed=closed, source=mesh.where())


def _pose_matrix(pose: Pose) -> np.ndarray:
    return transform_matrix(scale=pose.scale, rotate=pose.rotate, translate=pose.translate)


def _keyframe_matrix(collider: MeshCollider, frame: int) -> np.ndarray:
    """The keyframes' pose at ``frame``: each component linear between the keyframes around it, held outside them."""
    keys = collider.keyframes
    if not keys:
        return np.eye(4)
    if frame <= keys[0].frame:
        return _pose_matrix(keys[0].pose)
    if frame >= keys[-1].frame:
        return _pose_matrix(keys[-1].pose)
    k = next(k for k in range(1, len(keys)) if keys[k].frame >= frame)
    a, b = keys[k - 1], keys[k]
    w = (frame - a.frame) / (b.frame - a.frame)

    def mix(x, y):
        return tuple((1.0 - w) * np.asarray(x) + w * np.asarray(y))

    return transform_matrix(scale=mix(a.pose.scale, b.pose.scale), rotate=mix(a.pose.rotate, b.pose.rotate),
                            translate=mix(a.pose.translate, b.pose.translate))


def _usd_frames(mesh) -> np.ndarray:
    """(F + 1, V, 3) world points of a stage's mesh at time codes 0 to F, F the last time sample of its points or
    of any transform above it (0 when nothing is time-sampled)."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(mesh.source)
    prim = stage.GetPrimAtPath(mesh.prim)
    points = UsdGeom.Mesh(prim).GetPointsAttr()
    times = list(points.GetTimeSamples())
    p = prim
    while p and not p.IsPseudoRoot():
        if p.IsA(UsdGeom.Xformable):
            times += UsdGeom.Xformable(p).GetTimeSamples()
        p = p.GetParent()
    last = max(0, math.ceil(max(times))) if times else 0
    if last == 0:
        return np.asarray(mesh.points)[None]
    out = np.empty((last + 1, mesh.num_points, 3))
    for f in range(last + 1):
        value = points.Get(f)
        local = np.asarray(value, dtype=np.float64) if value is not None else np.zeros((0, 3))
        if local.shape != (mesh.num_points, 3) or not np.isfinite(local).all():
            raise MeshError(f"{mesh.where()}: at time code {f} the mesh's points are {local.shape[0]} "
                            f"{'finite ' if np.isfinite(local).all() else 'non-finite '}points, expected the "
                            f"{mesh.num_points} finite points of its earliest sample")
        matrix = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(f))  # row vectors
        out[f] = local @ matrix[:3, :3] + matrix[3, :3]
    return out


def _orient(triangles: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, bool]:
    """The triangles wound outward if the mesh is closed (each directed edge once, and its reverse once)."""
    directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    n = len(points)
    forward = np.unique(directed[:, 0] * n + directed[:, 1], return_counts=True)
    backward = np.unique(directed[:, 1] * n + directed[:, 0])
    closed = bool((forward[1] == 1).all() and np.array_equal(forward[0], backward))
    if closed:
        a, b, c = (points[triangles[:, k]] for k in range(3))
        if np.einsum("ij,ij->", a, np.cross(b, c)) < 0.0:  # six times the signed volume
            triangles = triangles[:, [0, 2, 1]]
    return triangles, closed


Run = Callable[[object, object, object, object], None]


class _DeviceCollider:
    """One collider on the device: its BVH, its vertices in the cloth's precision, its frames and clock."""

    def __init__(self, collider: MeshCollider, geometry: ColliderGeometry, *, device, dtype, vec3, scale: float,
                 substeps: int, offset: float):
        self.geometry = geometry
        self.keep = dtype(1.0 - collider.friction)
        self.moving = geometry.moving
        self.substeps = substeps
        frames = geometry.frames
        with wp.ScopedDevice(device):
            self.points = wp.array(frames[0], dtype=vec3)
            self.points32 = wp.array(frames[0], dtype=wp.vec3)
            self.indices = wp.array(geometry.triangles.ravel(), dtype=wp.int32)
            self.mesh = wp.Mesh(points=self.points32, indices=self.indices, support_winding_number=geometry.closed)
            self.motion = wp.zeros(len(frames[0]), dtype=vec3)
            if self.moving:
                self.frames = wp.array(frames, dtype=vec3)
                self.clock = wp.zeros(1, dtype=wp.int32)
        eps = float(np.finfo(np.float32 if dtype == wp.float32 else np.float64).eps)
        step = np.linalg.norm(np.diff(frames, axis=0), axis=2).max() / substeps if self.moving else 0.0
        # Below the offset, so that a mass the contact left off a face is clear of the band the tolerance draws.
        self.tolerance = dtype(min(EDGE_TOLERANCE_ULPS * eps * scale, 0.25 * offset))
        self.pad = dtype(1.01 * step + 2.0 * float(self.tolerance)
                         + BROAD_PHASE_ULPS * float(np.finfo(np.float32).eps) * scale)
        lo, hi = frames.min(axis=(0, 1)), frames.max(axis=(0, 1))
        self.bounds = (vec3(*lo), vec3(*hi))
        self.max_dist = float(2.0 * np.linalg.norm(hi - lo) + 1.0)

    def set_substep(self, step: int) -> None:
        if self.moving:
            self.clock.fill_(step)


class MeshColliders:
    """The scene's mesh colliders on the device, and the runs of their passes (``run(material, last, src, dst)``).

    Args:
        scene: the scene (its ``meshes``, substep and substeps per frame).
        device, dtype, vec3: the solver's device and precision.
        copies, num_points: cloth copies and masses a copy.
        pinned: (num_points,) int32 device array, 1 for a pinned mass; ``has_pins``: whether any is.
        rest_positions: (num_points, 3) the cloth's initial positions (the scale of its coordinates).

    Raises:
        MeshError: a collider's file cannot be used (see :func:`collider_geometry`).
    """

    def __init__(self, scene: Scene, *, device, dtype, vec3, copies: int, num_points: int, pinned: wp.array,
                 has_pins: bool, rest_positions: np.ndarray):
        self.device, self.dtype, self.copies, self.num_points = device, dtype, copies, num_points
        self.pinned, self.has_pins = pinned, has_pins
        geometries = [collider_geometry(c) for c in scene.meshes]
        scale = max([float(np.abs(g.frames).max()) for g in geometries] + [float(np.abs(rest_positions).max())])
        sim = scene.simulation
        self.offset = dtype(surface_offset(sim.dt))
        self.colliders = [_DeviceCollider(c, g, device=device, dtype=dtype, vec3=vec3, scale=max(scale, 1e-30),
                                          substeps=sim.simulation_steps, offset=surface_offset(sim.dt))
                          for c, g in zip(scene.meshes, geometries)]

    def set_substep(self, step: int) -> None:
        """Sets the substeps done, from which moving colliders take their pose (a new run starts at 0)."""
        for c in self.colliders:
            c.set_substep(step)

    def contact_runs(self, launcher) -> list[Run]:
        """One run per collider, in the scene's order: a moving collider first takes its pose for the substep."""
        return [self._run(c, launcher, hold=False) for c in self.colliders]

    def hold_runs(self, launcher) -> list[Run]:
        """One run per collider, after Provot: the contact again along the whole step, without friction."""
        return [self._run(c, launcher, hold=True) for c in self.colliders]

    def _run(self, c: _DeviceCollider, launcher, hold: bool) -> Run:
        dim = self.copies * self.num_points
        kernel = mesh_collider_kernel(self.dtype, moving=c.moving, hold=hold, closed=c.geometry.closed,
                                      batched=self.copies > 1, has_pins=self.has_pins)
        collide = launcher(kernel, dim, self.device)
        keep = self.dtype(1.0) if hold else c.keep
        n = self.num_points
        constants = (n, self.pinned, c.mesh.id, c.points, c.indices, c.motion, keep, self.offset, c.pad, c.tolerance,
                     *c.bounds, c.max_dist)
        pose = None
        if c.moving and not hold:
            pose = launcher(collider_pose_kernel(self.dtype), len(c.geometry.frames[0]), self.device)
            advance = launcher(advance_clock_kernel, 1, self.device)

        def run(material, last, src, dst) -> None:
            if pose is not None:
                pose(c.frames, c.geometry.last_frame, c.substeps, c.clock, c.points, c.points32, c.motion)
                c.mesh.refit()
                advance(c.clock)
            collide(*constants, last.x, src.x, src.v, dst.x, dst.v)

        return run
