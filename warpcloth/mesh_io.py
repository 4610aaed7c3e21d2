"""Polygon meshes read from OBJ files and USD stages, and the checks a mesh must pass to be a cloth.

A mesh is its points, its polygons (vertex counts per face, then their vertex indices, as USD stores them) and,
where the file has them, texture coordinates. Vertex indices are 0-based everywhere in warpcloth: the k-th ``v``
line of an OBJ file is vertex k - 1. The OBJ reader is our own (no dependency): ``v``, ``vt`` and ``f`` with its
``v``, ``v/vt``, ``v//vn`` and ``v/vt/vn`` forms, polygons of any size, negative (relative) indices and ``\\``
line continuations; every other OBJ statement (groups, materials, smoothing, lines) is read past. A USD stage is
read with usd-core (``pxr``, imported only here, when a stage is read): one ``UsdGeom.Mesh``, at its earliest time
sample, its local-to-world transform applied, ``primvars:st`` read as its texture coordinates.

Every refusal is a :class:`MeshError` (a :class:`~warpcloth.scene.SceneError`) naming the file and the face,
vertex or line that is wrong.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from .atomic import atomic_output
from .scene import SceneError

__all__ = [
    "MESH_SUFFIXES",
    "MeshError",
    "PolygonMesh",
    "check_cloth_mesh",
    "edge_faces",
    "fan_triangles",
    "load_mesh",
    "polygon_area",
    "polygon_mesh",
    "read_mesh",
    "transform_matrix",
    "write_obj",
]

OBJ_SUFFIXES = (".obj",)
USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
MESH_SUFFIXES = OBJ_SUFFIXES + USD_SUFFIXES

# Two vertices closer than this fraction of the mesh's bounding-box diagonal are one point given twice: an
# exporter's unwelded seam. Far below any spacing a cloth is simulated at (a 1024 x 1024 grid's is 7e-4 of its
# diagonal), far above float32 rounding of the positions (6e-8).
DUPLICATE_TOLERANCE = 1e-7
# A triangle whose area is at most this fraction of its longest edge squared (a height below 2e-10 of that edge)
# has no normal and no area to give its vertices mass: a zero-area triangle up to float64 rounding.
DEGENERATE_AREA = 1e-10

# Statements of the OBJ format (Wavefront's specification) that a mesh file may hold besides v, vt, vn and f; a
# line starting with anything else means the file is not OBJ.
_OBJ_OTHER = frozenset({
    "vp", "l", "p", "o", "g", "s", "mg", "usemtl", "mtllib", "cstype", "deg", "bmat", "step", "curv", "curv2",
    "surf", "parm", "trim", "hole", "scrv", "sp", "end", "con", "bevel", "c_interp", "d_interp", "lod",
    "shadow_obj", "trace_obj", "ctech", "stech", "maplib", "usemap",
})


class MeshError(SceneError):
    """A mesh file, or the mesh in it, cannot be used; the message names the file and the face, vertex or line."""


@dataclass(frozen=True, eq=False)
class PolygonMesh:
    """A polygon mesh as read from a file (its arrays are read-only: the reader may hand the same mesh out twice).

    Attributes:
        points: (N, 3) float64 vertex positions, in the file's units, the file's own transform applied.
        face_counts: (F,) int64 vertices per face, each >= 3.
        face_indices: (sum(face_counts),) int64 0-based vertex indices, face after face, each face's in order.
        uvs: (N, 2) float64 texture coordinates per vertex, or None: the file has none, or gives a vertex different
            ones in different faces (a UV seam; then ``corner_uvs`` holds them).
        corner_uvs: (sum(face_counts), 2) float64 texture coordinates per face corner, or None.
        source: the file, for messages.
        prim: the USD prim the mesh came from, or None for OBJ.
        face_lines, vertex_lines: (F,) and (N,) int64 OBJ line numbers of each face and vertex (messages), or None.
    """

    points: np.ndarray
    face_counts: np.ndarray
    face_indices: np.ndarray
    uvs: np.ndarray | None = None
    corner_uvs: np.ndarray | None = None
    source: str = "<mesh>"
    prim: str | None = None
    face_lines: np.ndarray | None = None
    vertex_lines: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        return len(self.points)

    @property
    def num_faces(self) -> int:
        return len(self.face_counts)

    @property
    def face_starts(self) -> np.ndarray:
        """(F,) int64: where each face's indices begin in ``face_indices``."""
        return np.concatenate([[0], np.cumsum(self.face_counts)[:-1]]).astype(np.int64)

    def where(self) -> str:
        """The file (and prim) for a message."""
        return self.source if self.prim is None else f"{self.source} ({self.prim})"

    def face_name(self, k: int) -> str:
        if self.face_lines is not None:
            return f"face {k} (line {int(self.face_lines[k])})"
        return f"face {k}"

    def vertex_name(self, i: int) -> str:
        if self.vertex_lines is not None:
            return f"vertex {i} (line {int(self.vertex_lines[i])})"
        return f"vertex {i}"

    def transformed(self, matrix: np.ndarray) -> PolygonMesh:
        """A copy with its points moved by the 4 x 4 ``matrix`` (column vectors: ``p' = M @ [p, 1]``)."""
        m = np.asarray(matrix, dtype=np.float64)
        points = self.points @ m[:3, :3].T + m[:3, 3]
        return replace(self, points=_frozen(points))


def _frozen(a: np.ndarray | None) -> np.ndarray | None:
    if a is not None:
        a.flags.writeable = False
    return a


def fan_triangles(face_counts: np.ndarray, face_indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each polygon split into the fan of triangles around its first vertex.

    Returns:
        (T, 3) int64 vertex indices, face after face, and (T,) int64 the face each triangle comes from.
    """
    counts = np.asarray(face_counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    per_face = counts - 2
    tri_face = np.repeat(np.arange(len(counts), dtype=np.int64), per_face)
    first_of_face = np.concatenate([[0], np.cumsum(per_face)[:-1]]).astype(np.int64)
    k = np.arange(len(tri_face), dtype=np.int64) - np.repeat(first_of_face, per_face) + 1
    s = starts[tri_face]
    idx = np.asarray(face_indices, dtype=np.int64)
    return np.stack([idx[s], idx[s + k], idx[s + k + 1]], axis=1), tri_face


def _triangle_areas(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    a, b, c = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def polygon_area(mesh: PolygonMesh) -> np.ndarray:
    """(F,) float64 area of each face: the sum of its fan triangles' areas (a planar polygon's area)."""
    tris, tri_face = fan_triangles(mesh.face_counts, mesh.face_indices)
    return np.bincount(tri_face, weights=_triangle_areas(mesh.points, tris), minlength=mesh.num_faces)


def transform_matrix(
    scale: float | tuple[float, float, float] = 1.0,
    rotate: tuple[float, float, float] = (0.0, 0.0, 0.0),
    translate: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """The 4 x 4 matrix (column vectors) that scales, then rotates about x, y and z in that order (degrees, as USD's
    ``xformOp:rotateXYZ``), then translates."""
    s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
    m = np.diag(s)
    for axis, degrees in enumerate(rotate):
        c, si = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
        j, k = (axis + 1) % 3, (axis + 2) % 3
        r = np.eye(3)
        r[j, j], r[j, k], r[k, j], r[k, k] = c, -si, si, c
        m = r @ m
    out = np.eye(4)
    out[:3, :3] = m
    out[:3, 3] = translate
    return out


def read_mesh(path: str | os.PathLike, prim: str | None = None) -> PolygonMesh:
    """Reads the polygon mesh of an OBJ file or a USD stage (chosen by the file's extension).

    Args:
        path: ``.obj``, or ``.usd``/``.usda``/``.usdc``/``.usdz``.
        prim: for a stage, the path of the ``UsdGeom.Mesh`` to read; by default the stage's only mesh.

    The mesh is checked to be a mesh (faces of 3 or more vertices, indices in range, finite points), not yet to be
    a cloth (see :func:`check_cloth_mesh`).

    Raises:
        MeshError: naming the file, and the line, face or prim that is wrong.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in MESH_SUFFIXES:
        raise MeshError(f"{path}: not a mesh file this reader knows: expected a name ending in "
                        f"{', '.join(MESH_SUFFIXES)}")
    if ext in OBJ_SUFFIXES:
        if prim is not None:
            raise MeshError(f"{path}: an OBJ file has no prims; 'prim' ({prim!r}) names a mesh of a USD stage")
        mesh = _read_obj(path)
    else:
        mesh = _read_usd(path, prim)
    return _check_structure(mesh)


def polygon_mesh(
    points: np.ndarray,
    face_counts: np.ndarray,
    face_indices: np.ndarray,
    uvs: np.ndarray | None = None,
    source: str = "<mesh>",
) -> PolygonMesh:
    """A :class:`PolygonMesh` from arrays (copied), checked as :func:`read_mesh` checks a file's.

    Args:
        points: (N, 3) positions; face_counts: (F,) vertices per face; face_indices: their 0-based vertex indices;
        uvs: (N, 2) texture coordinates per vertex, or None; source: the name messages give the mesh.
    """
    mesh = PolygonMesh(
        points=np.array(points, dtype=np.float64).reshape(-1, 3),
        face_counts=np.array(face_counts, dtype=np.int64).ravel(),
        face_indices=np.array(face_indices, dtype=np.int64).ravel(),
        uvs=None if uvs is None else np.array(uvs, dtype=np.float64).reshape(-1, 2),
        source=source,
    )
    if mesh.uvs is not None and len(mesh.uvs) != mesh.num_points:
        raise MeshError(f"{source}: {len(mesh.uvs)} texture coordinates for {mesh.num_points} points")
    return _check_structure(mesh)


# The meshes load_mesh read last, by file identity: a scene re-validated with one value changed (Scene.with_cloth, a
# fit's parameters) reads its mesh again, and a garment's file takes seconds to parse and check.
_LOADED: dict[tuple, PolygonMesh] = {}
_LOADED_KEEP = 4


def load_mesh(
    path: str | os.PathLike,
    prim: str | None = None,
    matrix: np.ndarray | None = None,
    check: Callable[[PolygonMesh], None] | None = None,
) -> PolygonMesh:
    """:func:`read_mesh`, then moved by the 4 x 4 ``matrix`` (column vectors), then passed to ``check`` (such as
    :func:`check_cloth_mesh`); the last few results are kept and handed out again while the file is unchanged
    (same size and modification time)."""
    path = os.fspath(path)
    try:
        st = os.stat(path)
        identity = (os.path.abspath(path), st.st_size, st.st_mtime_ns)
    except OSError:
        identity = None  # read_mesh says why
    m = None if matrix is None else np.asarray(matrix, dtype=np.float64)
    key = None if identity is None else (identity, prim, None if m is None else m.tobytes(), check)
    if key in _LOADED:
        return _LOADED[key]
    mesh = read_mesh(path, prim)
    if m is not None:
        mesh = mesh.transformed(m)
    if check is not None:
        check(mesh)
    if key is not None:
        _LOADED[key] = mesh
        while len(_LOADED) > _LOADED_KEEP:
            _LOADED.pop(next(iter(_LOADED)))
    return mesh


# -- OBJ --------------------------------------------------------------------------------------------------------


def _read_bytes(path: str) -> bytes:
    if not os.path.exists(path):
        raise MeshError(f"{path}: no such mesh file")
    if os.path.isdir(path):
        raise MeshError(f"{path}: a folder, not a mesh file")
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise MeshError(f"{path}: cannot read the mesh file ({e.strerror})") from None


def _logical_lines(text: str):
    """(line number, line) of each statement: comments cut, ``\\``-continued lines joined (numbered by their first)."""
    pending, first = "", 0
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0]
        if not pending:
            first = number
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        yield first, pending + line
        pending = ""
    if pending:
        yield first, pending


class _ObjReader:
    def __init__(self, path: str):
        self.path = path
        self.points: list[tuple[float, float, float]] = []
        self.vertex_lines: list[int] = []
        self.texcoords: list[tuple[float, float]] = []
        self.num_normals = 0
        self.counts: list[int] = []
        self.vertex_refs: list[int] = []
        self.uv_refs: list[int] = []  # -1 where a corner has none
        self.face_lines: list[int] = []
        self.line = 0

    def fail(self, message: str) -> MeshError:
        return MeshError(f"{self.path}: line {self.line}: {message}")

    def numbers(self, tokens: list[str], low: int, high: int, what: str) -> list[float]:
        if not low <= len(tokens) <= high:
            raise self.fail(f"'{what}' takes {low} to {high} numbers, got {len(tokens)}")
        try:
            values = [float(t) for t in tokens]
        except ValueError:
            bad = next(t for t in tokens if not _is_float(t))
            raise self.fail(f"{bad[:40]!r} is not a number") from None
        if not all(math.isfinite(v) for v in values):
            raise self.fail(f"'{what}' holds a non-finite number ({' '.join(tokens)[:80]})")
        return values

    def index(self, text: str, count: int, what: str) -> int:
        """A 0-based index from an OBJ reference: 1-based, or negative counting back from the last one so far."""
        try:
            k = int(text)
        except ValueError:
            raise self.fail(f"{text[:40]!r} is not a {what} index") from None
        if k == 0:
            raise self.fail(f"{what} index 0: OBJ indices start at 1 (or count back from -1)")
        if k < 0:
            if -k > count:
                raise self.fail(f"{what} index {k} counts back past the first {what} ({count} defined so far)")
            return count + k
        return k - 1  # checked against the final count at the end: a file may define vertices after its faces

    def face(self, tokens: list[str]) -> None:
        if len(tokens) < 3:
            raise self.fail(f"a face needs at least 3 vertices, got {len(tokens)}")
        for token in tokens:
            parts = token.split("/")
            if len(parts) > 3 or not parts[0]:
                raise self.fail(f"{token[:40]!r} is not a face vertex (v, v/vt, v//vn or v/vt/vn)")
            self.vertex_refs.append(self.index(parts[0], len(self.points), "vertex"))
            has_uv = len(parts) > 1 and parts[1] != ""
            self.uv_refs.append(self.index(parts[1], len(self.texcoords), "texture coordinate") if has_uv else -1)
            if len(parts) == 3 and parts[2]:
                n = self.index(parts[2], self.num_normals, "normal")
                if n >= self.num_normals:
                    raise self.fail(f"normal index {n + 1} refers to a normal not defined before it")
        self.counts.append(len(tokens))
        self.face_lines.append(self.line)

    def statement(self, keyword: str, tokens: list[str]) -> None:
        if keyword == "v":
            # x y z, and optionally w or a vertex colour (r g b [a]): only the position is kept.
            self.points.append(tuple(self.numbers(tokens, 3, 7, "v")[:3]))
            self.vertex_lines.append(self.line)
        elif keyword == "vt":
            uv = self.numbers(tokens, 1, 3, "vt")
            self.texcoords.append((uv[0], uv[1] if len(uv) > 1 else 0.0))
        elif keyword == "vn":
            self.numbers(tokens, 3, 3, "vn")
            self.num_normals += 1
        elif keyword == "f":
            self.face(tokens)
        elif keyword not in _OBJ_OTHER:
            raise self.fail(f"{keyword[:40]!r} is not an OBJ statement: the file is not an OBJ mesh")

    def read(self, text: str) -> PolygonMesh:
        for self.line, line in _logical_lines(text):
            tokens = line.split()
            if tokens:
                self.statement(tokens[0], tokens[1:])
        refs = np.asarray(self.vertex_refs, dtype=np.int64)
        counts = np.asarray(self.counts, dtype=np.int64)
        face_lines = np.asarray(self.face_lines, dtype=np.int64)
        self.check_forward(refs, counts, face_lines, len(self.points), "vertex")
        uv_refs = np.asarray(self.uv_refs, dtype=np.int64)
        corner_uvs = None
        if len(uv_refs) and (uv_refs >= 0).all():
            self.check_forward(uv_refs, counts, face_lines, len(self.texcoords), "texture coordinate")
            corner_uvs = np.asarray(self.texcoords, dtype=np.float64).reshape(-1, 2)[uv_refs]
        points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        return PolygonMesh(points=points, face_counts=counts, face_indices=refs, corner_uvs=corner_uvs,
                           source=self.path, face_lines=face_lines,
                           vertex_lines=np.asarray(self.vertex_lines, dtype=np.int64))

    def check_forward(self, refs: np.ndarray, counts: np.ndarray, face_lines: np.ndarray, total: int, what: str):
        bad = np.nonzero(refs >= total)[0]
        if len(bad):
            face = int(np.searchsorted(np.cumsum(counts), bad[0], side="right"))
            raise MeshError(f"{self.path}: line {int(face_lines[face])}: {what} index {int(refs[bad[0]]) + 1} is "
                            f"beyond the file's {total} {_PLURAL[what] if total != 1 else what}")


_PLURAL = {"vertex": "vertices", "texture coordinate": "texture coordinates"}


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_obj(path: str) -> PolygonMesh:
    raw = _read_bytes(path)
    if not raw.strip():
        raise MeshError(f"{path}: the file is empty; expected an OBJ mesh (v and f lines)")
    nul = raw.find(b"\x00")
    if nul >= 0:
        raise MeshError(f"{path}: the file holds a NUL byte at offset {nul}: it is binary, not an OBJ text file")
    # Names and comments may be in any 8-bit encoding; the statements that matter are ASCII.
    return _ObjReader(path).read(raw.decode("utf-8", errors="replace"))


# -- USD --------------------------------------------------------------------------------------------------------


def _read_usd(path: str, prim_path: str | None) -> PolygonMesh:
    from pxr import Usd, UsdGeom

    from .usd import _open_stage

    stage = _open_stage(path)
    prim = _mesh_prim(stage, path, prim_path)
    where = f"{path} ({prim.GetPath()})"
    mesh = UsdGeom.Mesh(prim)
    time = Usd.TimeCode.EarliestTime()
    points = _usd_array(mesh.GetPointsAttr().Get(time), where, "points", np.float64)
    counts = _usd_array(mesh.GetFaceVertexCountsAttr().Get(time), where, "faceVertexCounts", np.int64)
    indices = _usd_array(mesh.GetFaceVertexIndicesAttr().Get(time), where, "faceVertexIndices", np.int64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise MeshError(f"{where}: points of shape {points.shape}, expected (N, 3)")
    matrix = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))  # row vectors: p' = [p, 1] M
    points = points @ matrix[:3, :3] + matrix[3, :3]
    corner_uvs, uvs = _usd_uvs(mesh, len(points), len(indices), where)
    if mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded and counts.sum() == len(indices):
        # Faces wound the other way round, so that every mesh warpcloth holds is right-handed.
        order = _reversed_corners(counts)
        indices = indices[order]
        corner_uvs = None if corner_uvs is None else corner_uvs[order]
    return PolygonMesh(points=points, face_counts=counts, face_indices=indices, uvs=uvs, corner_uvs=corner_uvs,
                       source=path, prim=str(prim.GetPath()))


def _reversed_corners(counts: np.ndarray) -> np.ndarray:
    """The corner order that reverses each face's winding and keeps its first vertex first."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    face = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(counts.sum()) - starts[face]
    return starts[face] + (counts[face] - local) % counts[face]


def _mesh_prim(stage, path: str, prim_path: str | None):
    from pxr import Sdf, UsdGeom

    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    listed = ", ".join(str(p.GetPath()) for p in meshes[:8]) + (", ..." if len(meshes) > 8 else "")
    if prim_path is None:
        if len(meshes) == 1:
            return meshes[0]
        if not meshes:
            raise MeshError(f"{path}: the stage holds no UsdGeom.Mesh")
        raise MeshError(f"{path}: the stage holds {len(meshes)} meshes ({listed}); name the one to read as the "
                        "prim (the scene key 'prim')")
    if not isinstance(prim_path, str) or not prim_path.startswith("/") or not Sdf.Path.IsValidPathString(prim_path):
        raise MeshError(f"{path}: {prim_path!r} is not a prim path (like /World/Cloth)")
    prim = stage.GetPrimAtPath(prim_path)
    if not prim:
        raise MeshError(f"{path}: no prim at {prim_path}; the stage's meshes: {listed or 'none'}")
    if not prim.IsA(UsdGeom.Mesh):
        raise MeshError(f"{path}: {prim_path} is a {prim.GetTypeName() or 'typeless prim'}, not a UsdGeom.Mesh; the "
                        f"stage's meshes: {listed or 'none'}")
    return prim


def _usd_array(value, where: str, name: str, dtype) -> np.ndarray:
    if value is None or len(value) == 0:
        raise MeshError(f"{where}: the mesh has no {name}")
    return np.asarray(value, dtype=dtype)


def _usd_uvs(mesh, num_points: int, num_corners: int, where: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(corner_uvs, uvs) from ``primvars:st``, per corner and per vertex as its interpolation gives them."""
    from pxr import UsdGeom

    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    if not primvar or not primvar.HasValue():
        return None, None
    value = primvar.ComputeFlattened()
    if value is None:
        return None, None
    st = np.asarray(value, dtype=np.float64)
    if st.ndim != 2 or st.shape[1] != 2:
        raise MeshError(f"{where}: primvars:st holds values of shape {st.shape}, expected (N, 2) texture coordinates")
    interpolation = primvar.GetInterpolation()
    if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        if len(st) != num_points:
            raise MeshError(f"{where}: primvars:st ({interpolation}) has {len(st)} values for {num_points} points")
        return None, st
    if interpolation == UsdGeom.Tokens.faceVarying:
        if len(st) != num_corners:
            raise MeshError(f"{where}: primvars:st (faceVarying) has {len(st)} values for {num_corners} face corners")
        return st, None
    return None, None  # constant or uniform: no texture coordinates to speak of


# -- checks -----------------------------------------------------------------------------------------------------


def _check_structure(mesh: PolygonMesh) -> PolygonMesh:
    """Refuses what is not a polygon mesh: no faces, a face of fewer than 3 vertices, an index out of range, a
    non-finite point. Returns the mesh with per-vertex texture coordinates derived from per-corner ones where they
    agree, and its arrays read-only."""
    where = mesh.where()
    counts, indices, n = mesh.face_counts, mesh.face_indices, mesh.num_points
    if len(counts) == 0:
        raise MeshError(f"{where}: the mesh has no faces ({n} points and nothing joining them)")
    small = np.nonzero(counts < 3)[0]
    if len(small):
        k = int(small[0])
        raise MeshError(f"{where}: {mesh.face_name(k)} has {int(counts[k])} vertices; a face needs at least 3")
    if int(counts.sum()) != len(indices):
        raise MeshError(f"{where}: the face vertex counts add up to {int(counts.sum())}, but there are "
                        f"{len(indices)} face vertex indices")
    bad = np.nonzero((indices < 0) | (indices >= n))[0]
    if len(bad):
        face = int(np.searchsorted(np.cumsum(counts), bad[0], side="right"))
        raise MeshError(f"{where}: {mesh.face_name(face)} uses vertex {int(indices[bad[0]])}, out of range: the "
                        f"mesh has {n} points (0 to {n - 1})")
    finite = np.isfinite(mesh.points).all(axis=1)
    if not finite.all():
        i = int(np.argmin(finite))
        raise MeshError(f"{where}: {mesh.vertex_name(i)} is not finite: {mesh.points[i].tolist()}")
    uvs = mesh.uvs
    if uvs is None and mesh.corner_uvs is not None:
        uvs = _vertex_uvs(mesh.corner_uvs, indices, n)
    mesh = replace(mesh, uvs=uvs)
    for name in ("points", "face_counts", "face_indices", "uvs", "corner_uvs", "face_lines", "vertex_lines"):
        _frozen(getattr(mesh, name))
    return mesh


def _vertex_uvs(corner_uvs: np.ndarray, indices: np.ndarray, n: int) -> np.ndarray | None:
    """Per-vertex texture coordinates, if every corner of each vertex has the same ones (no UV seam)."""
    uvs = np.zeros((n, 2))
    uvs[indices] = corner_uvs  # any one corner's; the others must agree
    return uvs if np.array_equal(uvs[indices], corner_uvs) else None


def check_cloth_mesh(mesh: PolygonMesh) -> None:
    """Refuses a mesh that cannot be a mass-spring cloth.

    Checked, in this order: a face that uses a vertex twice; a vertex no face uses (it would be a mass without
    springs); a zero-area triangle of a face's fan (:data:`DEGENERATE_AREA`); two vertices at one position
    (:data:`DUPLICATE_TOLERANCE` of the bounding-box diagonal): an unwelded seam, whose sides would fall apart;
    an edge shared by more than two faces (non-manifold).

    Raises:
        MeshError: naming the file, the faces or vertices, and what to do.
    """
    where = mesh.where()
    counts, indices = mesh.face_counts, mesh.face_indices
    face_of_corner = np.repeat(np.arange(mesh.num_faces), counts)
    key = np.sort(face_of_corner * mesh.num_points + indices)  # by face, then vertex: a repeat sits beside itself
    repeats = np.nonzero(key[1:] == key[:-1])[0]
    if len(repeats):
        k = int(key[repeats[0]] // mesh.num_points)
        face = indices[mesh.face_starts[k]:mesh.face_starts[k] + counts[k]].tolist()
        raise MeshError(f"{where}: {mesh.face_name(k)} uses a vertex twice ({face}); a face's vertices must be "
                        "distinct")
    used = np.zeros(mesh.num_points, dtype=bool)
    used[indices] = True
    if not used.all():
        i = int(np.argmin(used))
        raise MeshError(f"{where}: {mesh.vertex_name(i)} is used by no face ({int((~used).sum())} such vertices); "
                        "a cloth's every vertex is part of a face: remove the loose vertices")
    _check_areas(mesh, where)
    _check_duplicates(mesh, where)
    _check_manifold(mesh, where)


def _check_areas(mesh: PolygonMesh, where: str) -> None:
    tris, tri_face = fan_triangles(mesh.face_counts, mesh.face_indices)
    a, b, c = (mesh.points[tris[:, k]] for k in range(3))
    longest2 = np.max([np.einsum("ij,ij->i", e, e) for e in (b - a, c - b, a - c)], axis=0)
    flat = np.nonzero(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1) <= DEGENERATE_AREA * longest2)[0]
    if len(flat):
        t = int(flat[0])
        k = int(tri_face[t])
        part = "" if mesh.face_counts[k] == 3 else f" (its triangle {tris[t].tolist()})"
        raise MeshError(f"{where}: {mesh.face_name(k)}{part} has zero area: its vertices are collinear; remove it "
                        "or move its vertices apart")


def _check_duplicates(mesh: PolygonMesh, where: str) -> None:
    """Finds two vertices within the tolerance: cells of twice the tolerance, on each of the 8 grids shifted by
    half a cell along each axis, hold any two points closer than the tolerance together in at least one of them.
    Sorting each grid's cells brings a cell's points together; only cells of two or more are looked into."""
    p = mesh.points
    extent = p.max(axis=0) - p.min(axis=0)
    tol = DUPLICATE_TOLERANCE * float(np.linalg.norm(extent))
    if tol == 0.0:
        raise MeshError(f"{where}: all {mesh.num_points} vertices are at one point")
    base = (p - p.min(axis=0)) / (2.0 * tol)
    found = []
    for shift in np.ndindex(2, 2, 2):
        cells = np.floor(base + 0.5 * np.asarray(shift)).astype(np.int64)
        order = np.lexsort(cells.T[::-1])
        ordered = cells[order]
        shared = np.nonzero((ordered[1:] == ordered[:-1]).all(axis=1))[0]
        for run in np.split(shared, np.nonzero(np.diff(shared) > 1)[0] + 1) if len(shared) else []:
            members = sorted(order[run[0]:run[-1] + 2].tolist())
            found += [(i, j) for x, i in enumerate(members) for j in members[x + 1:]
                      if np.linalg.norm(p[i] - p[j]) <= tol]
    if found:
        i, j = min(found)
        raise MeshError(f"{where}: {mesh.vertex_name(i)} and {mesh.vertex_name(j)} are at the same position "
                        f"{p[i].tolist()} (distance {np.linalg.norm(p[i] - p[j]):.3g}, within {tol:.3g}): a seam "
                        "left unwelded; merge the vertices by distance so that the faces on both sides share them")


def edge_faces(mesh: PolygonMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The undirected edges of the faces: each corner's edge to the next corner of its face.

    Returns:
        (keys, inverse, counts): the sorted unique edge keys ``min * N + max``, each corner's edge as an index
        into them, and how many corners (faces, in a mesh without repeated vertices in a face) share each edge.
    """
    counts, indices = mesh.face_counts, mesh.face_indices
    starts = mesh.face_starts
    face = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(len(indices)) - starts[face]
    nxt = indices[starts[face] + (local + 1) % counts[face]]
    lo, hi = np.minimum(indices, nxt), np.maximum(indices, nxt)
    keys, inverse, shared = np.unique(lo * mesh.num_points + hi, return_inverse=True, return_counts=True)
    return keys, inverse.ravel(), shared


def _check_manifold(mesh: PolygonMesh, where: str) -> None:
    keys, inverse, shared = edge_faces(mesh)
    over = np.nonzero(shared > 2)[0]
    if len(over):
        e = int(over[0])
        a, b = divmod(int(keys[e]), mesh.num_points)
        faces = np.repeat(np.arange(mesh.num_faces), mesh.face_counts)[inverse == e]
        named = ", ".join(mesh.face_name(int(k)) for k in faces[:4])
        raise MeshError(f"{where}: the edge between vertices {a} and {b} is shared by {int(shared[e])} faces "
                        f"({named}); a cloth's edge borders at most two faces (a non-manifold edge)")


# -- writing ----------------------------------------------------------------------------------------------------


def write_obj(path: str | os.PathLike, mesh: PolygonMesh) -> None:
    """Writes ``mesh`` as an OBJ file: points to float64's full precision (they read back exactly), texture
    coordinates per vertex (or per corner where the mesh has a seam), faces as ``v/vt`` or ``v``.

    The file is written whole or not at all (a temporary file renamed into place)."""
    path = os.fspath(path)
    lines = ["# warpcloth mesh"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(mesh.points, dtype=np.float64).tolist()]
    corners = np.asarray(mesh.face_indices, dtype=np.int64) + 1
    if mesh.uvs is not None:
        lines += [f"vt {u!r} {v!r}" for u, v in np.asarray(mesh.uvs, dtype=np.float64).tolist()]
        refs = [f"{i}/{i}" for i in corners.tolist()]
    elif mesh.corner_uvs is not None:
        lines += [f"vt {u!r} {v!r}" for u, v in np.asarray(mesh.corner_uvs, dtype=np.float64).tolist()]
        refs = [f"{i}/{c + 1}" for c, i in enumerate(corners.tolist())]
    else:
        refs = [str(i) for i in corners.tolist()]
    start = 0
    for n in np.asarray(mesh.face_counts, dtype=np.int64).tolist():
        lines.append("f " + " ".join(refs[start:start + n]))
        start += n
    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")
