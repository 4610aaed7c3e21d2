"""CS184 ClothSim scene files: reading, validating and describing them.

The format is the one of the CS184 skeleton's ``loadObjectsFromFile`` (see ``scenes/`` for the five original
files): top-level objects ``cloth`` (required), ``sphere`` and ``plane`` (optional), plus optional keys of our
own: ``simulation``, whose defaults reproduce CS184, and ``meshes``, triangle-mesh colliders read from OBJ or USD
files (paths relative to the scene file). Units are the scene's own: lengths in scene units (metres by convention),
density in kg per square unit, ``ks`` in N per unit length, damping in percent per step.

Beyond CS184's rectangle, the cloth may be any polygon mesh: ``"cloth": {"mesh": "tablecloth.obj", ...}`` with
CS184's material keys and ``pinned_vertices`` (:class:`MeshCloth`).
"""

from __future__ import annotations

import difflib
import json
import math
import numbers
import os
import reprlib
from dataclasses import asdict, dataclass, field, fields
from typing import Any

__all__ = [
    "Cloth",
    "Keyframe",
    "MeshCloth",
    "MeshCollider",
    "Plane",
    "Pose",
    "Scene",
    "SceneError",
    "SimulationSettings",
    "Sphere",
    "load_scene",
    "parse_scene",
    "shipped_scenes",
]

HORIZONTAL = 0
VERTICAL = 1
REFERENCE_DT = 1.0 / 90.0 / 30.0  # CS184's default substep (s): the reference of the "per_second" damping mode
DAMPING_MODES = ("per_step", "per_second")
PROVOT_MODES = ("mean", "sequential")

# Ranges every scene value, and the quantities derived from them, must keep. The solver runs in float32 by default:
# a magnitude within [1e-12, 1e12] keeps a product or quotient of two or three scene numbers (mass per point, ks /
# mass, spacing squared, a dt squared) a normal float32, so that nothing over- or underflows during a step.
MIN_MAGNITUDE = 1e-12  # smallest non-zero magnitude of any scene number (and of the mass per point, spacing, dt)
MAX_MAGNITUDE = 1e12  # largest magnitude of any scene number (and of the mass per point, dt)
MAX_MASSES = 100_000_000  # num_width_points x num_height_points: int32 point indices, and gigabytes of state beyond
MAX_SUBSTEPS = 1_000_000  # simulation_steps: substeps per frame
MAX_SEED = 2**63 - 1  # the vertical cloth's offset seed: NumPy takes integers >= 0


class SceneError(ValueError):
    """A scene file or scene dictionary is invalid; the message names the source, the key and what was expected."""


@dataclass(frozen=True)
class Cloth:
    """The cloth object of a scene, with the CS184 keys and meanings."""

    width: float  # scene units, along x
    height: float  # scene units, along z (horizontal) or y (vertical)
    num_width_points: int
    num_height_points: int
    thickness: float  # scene units; self-collision radius is 2 * thickness
    orientation: int  # 0 = horizontal (xz-plane at y = 1), 1 = vertical (xy-plane)
    enable_structural: bool
    enable_shearing: bool
    enable_bending: bool
    damping: float  # percent of the velocity removed per step, in [0, 100]
    density: float  # kg per square unit
    ks: float  # spring constant, N per unit length; bending springs use 0.2 * ks
    pinned: tuple[tuple[int, int], ...] = ()  # (x, y) = (column, row)

    @property
    def num_points(self) -> int:
        return self.num_width_points * self.num_height_points

    @property
    def mass_per_point(self) -> float:
        """kg, as CS184 computes it: ``width * height * density / (nw * nh)``."""
        return self.width * self.height * self.density / (self.num_width_points * self.num_height_points)

    @property
    def pinned_indices(self) -> tuple[int, ...]:
        """Point indices ``y * num_width_points + x`` of the pinned masses."""
        return tuple(y * self.num_width_points + x for x, y in self.pinned)


@dataclass(frozen=True)
class Sphere:
    origin: tuple[float, float, float]  # scene units
    radius: float  # scene units
    friction: float  # in [0, 1]: fraction of the motion towards the surface point that is removed


@dataclass(frozen=True)
class Plane:
    point: tuple[float, float, float]  # a point on the plane, scene units
    normal: tuple[float, float, float]  # unit normal (normalised on load, as CS184's Plane constructor does)
    friction: float  # in [0, 1]


@dataclass(frozen=True)
class Pose:
    """A placement ``x -> translate + R (scale * x)``, as USD's xformOpOrder [translate, rotateXYZ, scale]."""

    translate: tuple[float, float, float] = (0.0, 0.0, 0.0)  # scene units
    rotate: tuple[float, float, float] = (0.0, 0.0, 0.0)  # degrees about x, then y, then z (USD's rotateXYZ)
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # along the mesh's own axes

    def to_dict(self) -> dict[str, list[float]]:
        return {"translate": list(self.translate), "rotate": list(self.rotate), "scale": list(self.scale)}


MASS_MODES = ("area", "uniform")  # a mesh cloth's masses: each vertex's share of its faces' area, or all equal


@dataclass(frozen=True)
class MeshCloth:
    """A cloth given as a polygon mesh (the ``"mesh"`` form of the scene's cloth); the material keys are CS184's.

    Springs, masses and pins are built from it by :func:`warpcloth.mesh_model.build_cloth_mesh`; its rest shape is
    the file's points (a USD stage's at its earliest time, the prim's transform applied), then ``transform``.
    """

    mesh: str  # absolute path of the OBJ file or USD stage
    thickness: float  # scene units; self-collision radius is 2 * thickness
    damping: float  # percent of the velocity removed per step, in [0, 100]
    density: float  # kg per square unit of the mesh's area
    ks: float  # spring constant, N per unit length; bending springs use 0.2 * ks
    enable_structural: bool = True
    enable_shearing: bool = True
    enable_bending: bool = True
    mass: str = "area"  # one of MASS_MODES
    pinned_vertices: tuple[int, ...] = ()  # 0-based vertex indices
    prim: str | None = None  # the UsdGeom.Mesh to read from a stage that holds several
    transform: Pose = field(default_factory=Pose)
    # The mesh as read, checked and transformed: rest points (N, 3), faces, UVs (a warpcloth.mesh_io.PolygonMesh).
    geometry: Any = field(default=None, compare=False, repr=False)

    @property
    def num_points(self) -> int:
        return self.geometry.num_points

    @property
    def pinned_indices(self) -> tuple[int, ...]:
        """The pinned vertices (as :attr:`Cloth.pinned_indices` for the grid)."""
        return self.pinned_vertices

    @property
    def mass_per_point(self) -> float:
        """kg: the mean vertex mass, the cloth's mass (density x its area) over its vertices, in either mass mode
        (the solver's ``mass``, which scales every vertex's own share)."""
        from .mesh_io import polygon_area

        return self.density * float(polygon_area(self.geometry).sum()) / self.num_points

    def to_dict(self) -> dict[str, Any]:
        # Field by field, not asdict: that would deep-copy the geometry's arrays.
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("geometry", "transform", "prim")}
        out["pinned_vertices"] = list(self.pinned_vertices)
        if self.prim is not None:
            out["prim"] = self.prim
        out["transform"] = self.transform.to_dict()
        return out


@dataclass(frozen=True)
class Keyframe:
    """The pose of a moving mesh collider at one frame (frame 0 is the initial state)."""

    frame: int
    pose: Pose


@dataclass(frozen=True)
class MeshCollider:
    """A triangle-mesh collider (``meshes`` in a scene); contact as for the plane, along each mass's motion.

    Its vertices at frame f are ``K(f) T P(f)``: ``P(f)`` the file's points (a USD stage's time samples at time code
    f, its prim transform applied), ``T`` the static ``transform``, ``K(f)`` the keyframes' pose interpolated
    linearly between keyframes and held before the first and after the last (the identity without keyframes).
    """

    mesh: str  # absolute path of the OBJ or USD file
    friction: float  # in [0, 1], as for the plane
    transform: Pose = field(default_factory=Pose)
    keyframes: tuple[Keyframe, ...] = ()
    prim: str | None = None  # the UsdGeom.Mesh of a stage that holds several

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"mesh": self.mesh, "friction": self.friction, "transform": self.transform.to_dict()}
        if self.prim is not None:
            out["prim"] = self.prim
        if self.keyframes:
            out["keyframes"] = [{"frame": k.frame, **k.pose.to_dict()} for k in self.keyframes]
        return out


@dataclass(frozen=True)
class SimulationSettings:
    """Our own optional ``simulation`` object; the defaults are CS184's."""

    frames_per_sec: float = 90.0
    simulation_steps: int = 30  # substeps per frame
    gravity: tuple[float, float, float] = (0.0, -9.8, 0.0)  # scene units per s^2
    seed: int = 0  # seed of the random z offset of vertical cloths
    self_collision: bool = True
    # "per_step": cloth.damping is the percent removed each substep, as CS184 (so another substep count is
    # another material). "per_second": cloth.damping is that percent at CS184's default substep (1/2700 s) and the
    # per-step factor is rescaled so the displacement decays by the same amount per second at any substep count.
    damping_mode: str = "per_step"
    # "mean": every Provot correction of a substep from one snapshot, each mass moved by the mean of its own (order
    # independent: parallel, the same on every device). "sequential": CS184's pass, spring by spring in CS184's
    # order and in place, each correction seeing the earlier ones (CS184's numbers; one thread per cloth copy).
    provot: str = "mean"
    # The depth (scene units) over which the sphere's and plane's friction ramps in with penetration: 0, CS184's,
    # applies all of it on the step a mass enters (a jump a gradient cannot see); a small depth such as the
    # cloth's thickness makes contact continuous for fits (kernels/collide.py friction_at_func, docs/gradients.md).
    friction_ramp: float = 0.0

    @property
    def dt(self) -> float:
        """Seconds per substep."""
        return 1.0 / self.frames_per_sec / self.simulation_steps

    def step_damping(self, damping_percent: float) -> float:
        """The fraction of the displacement removed per substep, for a cloth damping in percent."""
        d = damping_percent / 100.0
        if self.damping_mode == "per_step":
            return d
        return 1.0 - (1.0 - d) ** (self.dt / REFERENCE_DT)


@dataclass(frozen=True)
class Scene:
    cloth: Cloth | MeshCloth
    sphere: Sphere | None = None
    plane: Plane | None = None
    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    source: str = "<scene>"  # where the scene came from, for messages
    meshes: tuple[MeshCollider, ...] = ()  # triangle-mesh colliders, resolved after the plane and the sphere

    @property
    def self_collision_active(self) -> bool:
        """Self-collision runs as in CS184 unless the scene turns it off or its thickness is 0."""
        return self.simulation.self_collision and self.cloth.thickness > 0.0

    def with_cloth(self, **changes: Any) -> Scene:
        """A copy with some cloth parameters replaced (validated like a loaded scene)."""
        return parse_scene(_replace_in(self.to_dict(), "cloth", changes), source=self.source)

    def with_simulation(self, **changes: Any) -> Scene:
        """A copy with some simulation settings replaced (validated like a loaded scene)."""
        return parse_scene(_replace_in(self.to_dict(), "simulation", changes), source=self.source)

    def to_dict(self) -> dict[str, Any]:
        """The scene as a JSON-ready dictionary in the CS184 format (plus our ``simulation`` object)."""
        if isinstance(self.cloth, MeshCloth):
            out: dict[str, Any] = {"cloth": self.cloth.to_dict()}  # the mesh by absolute path, as the colliders'
        else:
            out = {"cloth": asdict(self.cloth)}
            out["cloth"]["pinned"] = [list(p) for p in self.cloth.pinned]
        if self.sphere is not None:
            out["sphere"] = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.sphere).items()}
        if self.plane is not None:
            out["plane"] = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.plane).items()}
        sim = asdict(self.simulation)
        sim["gravity"] = list(sim["gravity"])
        out["simulation"] = sim
        if self.meshes:
            out["meshes"] = [m.to_dict() for m in self.meshes]  # absolute paths: valid from any folder
        return out


def _replace_in(data: dict[str, Any], key: str, changes: dict[str, Any]) -> dict[str, Any]:
    section = dict(data.get(key, {}))
    section.update(changes)
    data = dict(data)
    data[key] = section
    return data


def load_scene(scene: str | os.PathLike) -> Scene:
    """Reads and validates a CS184 scene: a scene JSON file, or the name of a scene shipped with warpcloth.

    ``scene`` is read as a path first; only when no file exists there is it looked up among the shipped scenes
    (CS184's five: ``pinned2``, ``pinned4``, ``plane``, ``selfCollision``, ``sphere``; see
    :func:`shipped_scenes`), so ``load_scene("sphere")`` works from any folder. A file wins: if the current folder
    holds a file named ``sphere``, ``load_scene("sphere")`` reads that file. A shipped scene's ``source`` (used in
    messages) is its name.

    The file must be UTF-8 (a byte-order mark is allowed) JSON with each key once in each object; or a USD stage
    (``.usda``, ``.usd``, ``.usdc``, ``.usdz``) whose prims carry warpcloth's attributes
    (:func:`warpcloth.usd_scene.read_usd_scene`).

    Raises:
        SceneError: the file cannot be read, is empty, not UTF-8, not JSON, nested too deeply, repeats a key, or
            does not describe a valid scene (see :func:`parse_scene`); or ``scene`` is neither a file nor a shipped
            name (the message lists the shipped names). The message names the file, the key and what was expected.
        TypeError: ``scene`` is not a path or a name.
    """
    path = _scene_path(scene)
    if os.path.splitext(path)[1].lower() in _STAGE_SUFFIXES and os.path.isfile(path):
        from .usd_scene import read_usd_scene

        return read_usd_scene(path)
    if not os.path.isfile(path) and path in shipped_scenes():
        from importlib.resources import files

        raw = files("warpcloth.scenes").joinpath(f"{path}.json").read_bytes()
    elif not os.path.exists(path):
        raise SceneError(f"{path}: no such scene file, and not the name of a shipped scene ({_shipped_hint(path)})")
    else:
        try:
            with open(path, "rb") as f:
                raw = f.read()
        except OSError as e:
            raise SceneError(f"{path}: cannot read scene file ({e.strerror})") from None
    data = _parse_json(_decode(raw, path), path)
    if not os.path.isfile(path):  # a shipped scene: its mesh files ship beside it
        from importlib.resources import files

        return parse_scene(data, source=path, base_dir=str(files("warpcloth.scenes")))
    return parse_scene(data, source=path)


_STAGE_SUFFIXES = (".usda", ".usd", ".usdc", ".usdz")  # a scene given as a USD stage (warpcloth/usd_scene.py)


def _scene_path(scene: Any) -> str:
    if not isinstance(scene, (str, bytes, os.PathLike)):
        raise TypeError(f"load_scene: expected a scene file path (str or os.PathLike) or the name of a shipped scene, "
                        f"got {type(scene).__name__}")
    return os.fsdecode(scene)


_BOMS = (
    (b"\x00\x00\xfe\xff", "UTF-32 (big-endian)"),
    (b"\xff\xfe\x00\x00", "UTF-32 (little-endian)"),
    (b"\xfe\xff", "UTF-16 (big-endian)"),
    (b"\xff\xfe", "UTF-16 (little-endian)"),
)


def _decode(raw: bytes, path: str) -> str:
    """The text of a scene file: UTF-8, with or without a byte-order mark; any other encoding is refused."""
    for bom, encoding in _BOMS:
        if raw.startswith(bom):
            raise SceneError(f"{path}: the file is {encoding} encoded (it starts with that byte-order mark); scene "
                             "files must be UTF-8: save it as UTF-8")
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    nul = raw.find(b"\x00")
    if nul >= 0:
        raise SceneError(f"{path}: the file holds a NUL byte at offset {nul}: it is binary, or UTF-16/UTF-32 "
                         "without a byte-order mark; scene files must be UTF-8 JSON text")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: the file is not UTF-8: byte 0x{raw[e.start]:02x} at offset {e.start} is not "
                         "valid UTF-8 (Latin-1 or another 8-bit encoding?); scene files must be UTF-8: save it as "
                         "UTF-8") from None
    if not text.strip():
        raise SceneError(f"{path}: the file is empty; expected a JSON object with a 'cloth' key")
    return text


class _DuplicateKey(Exception):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _parse_json(text: str, path: str) -> Any:
    """Parses JSON text, refusing duplicate keys and nesting too deep for the parser with a SceneError."""
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as e:
        raise SceneError(f"{path}: malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}") from None
    except _DuplicateKey as e:
        raise SceneError(f"{path}: duplicate key {_shown_key(e.args[0])} in one JSON object; each key may appear "
                         "once (JSON readers disagree on which value would win)") from None
    except RecursionError:
        raise SceneError(f"{path}: JSON nested too deeply to read; a scene nests at most 4 levels "
                         "(scene, cloth, pinned, [x, y])") from None
    except ValueError as e:  # e.g. an integer literal beyond Python's digit limit
        raise SceneError(f"{path}: malformed JSON: {str(e).split(';')[0][:200]}") from None


def shipped_scenes() -> tuple[str, ...]:
    """The names of the scenes shipped with warpcloth (``scenes/*.json``), which :func:`load_scene` accepts."""
    from importlib.resources import files

    entries = files("warpcloth.scenes").iterdir()
    return tuple(sorted((e.name.removesuffix(".json") for e in entries if e.name.endswith(".json")), key=str.lower))


def _shipped_hint(given: str) -> str:
    """The shipped names, and for a bare name the one it most likely meant (``Sphere``, ``sphere.json``, ``shpere``)."""
    names = shipped_scenes()
    hint = f"shipped scenes: {', '.join(names)}"
    if os.path.dirname(given):
        return hint  # a path to a file that is not there: its name says nothing about the shipped ones
    stem = given.removesuffix(".json")
    close = [n for n in names if n.lower() == stem.lower()] or difflib.get_close_matches(stem, names, n=1)
    return f"{hint}; did you mean {close[0]!r}?" if close else hint


# What each key must hold. Kinds are checked by _field below.
_CLOTH_KEYS = {
    "width": "positive",
    "height": "positive",
    "num_width_points": "count",
    "num_height_points": "count",
    "thickness": "nonnegative",
    "orientation": "orientation",
    "enable_structural": "bool",
    "enable_shearing": "bool",
    "enable_bending": "bool",
    "damping": "percent",
    "density": "positive",
    "ks": "nonnegative",
}
_SPHERE_KEYS = {"origin": "vec3", "radius": "positive", "friction": "fraction"}
_PLANE_KEYS = {"point": "vec3", "normal": "vec3", "friction": "fraction"}
_SIMULATION_KEYS = {
    "frames_per_sec": "positive",
    "simulation_steps": "substeps",
    "gravity": "vec3",
    "seed": "seed",
    "self_collision": "bool",
    "damping_mode": "damping_mode",
    "provot": "provot_mode",
    "friction_ramp": "nonnegative",
}


def parse_scene(data: Any, source: str = "<scene>", base_dir: str | os.PathLike | None = None) -> Scene:
    """Validates a scene dictionary (the parsed JSON) and builds a :class:`Scene`.

    ``base_dir``: the folder that relative mesh paths are relative to; by default the folder of ``source`` where
    that is a file, else the current folder. A mesh file must exist (a collider's contents are read and checked
    when a simulation is built from the scene; a mesh cloth's here, by :func:`warpcloth.mesh_io.check_cloth_mesh`,
    since its vertex count decides which pins are valid).

    Numbers may be Python or NumPy numbers, lists may be lists, tuples or NumPy arrays (so a scene's own values,
    ``scene.cloth.pinned`` included, are accepted back). Every non-zero number, and the mass per point, the grid
    spacing and the substep derived from them, must have a magnitude within [``MIN_MAGNITUDE``,
    ``MAX_MAGNITUDE``] (what float32 arithmetic keeps finite and normal); the grid holds at most ``MAX_MASSES``
    masses and a frame at most ``MAX_SUBSTEPS`` substeps.

    Raises:
        SceneError: naming ``source``, the key, what was wrong and what is accepted.
    """
    if not isinstance(data, dict):
        raise SceneError(f"{source}: the top level must be a JSON object, got {_kind_of(data)}")
    allowed = {"cloth", "sphere", "plane", "simulation", "meshes"}
    for key in data:
        if key not in allowed:
            raise SceneError(f"{source}: unknown top-level key '{_key(key)}' (expected one of: "
                             f"{', '.join(sorted(allowed))})")
    if "cloth" not in data:
        raise SceneError(f"{source}: missing top-level key 'cloth'")

    cloth_data = _section(data, "cloth", source)
    if "mesh" in cloth_data:
        cloth = _mesh_cloth(cloth_data, source, _base_dir(source, base_dir))
    else:
        values = _fields(cloth_data, "cloth", _CLOTH_KEYS, source, extra_allowed={"pinned"})
        pinned = _pins(cloth_data.get("pinned", []), values["num_width_points"], values["num_height_points"], source)
        cloth = Cloth(**values, pinned=pinned)

    sphere = None
    if "sphere" in data:
        sphere = Sphere(**_fields(_section(data, "sphere", source), "sphere", _SPHERE_KEYS, source))
    plane = None
    if "plane" in data:
        p = _fields(_section(data, "plane", source), "plane", _PLANE_KEYS, source)
        p["normal"] = _unit_normal(p["normal"], source)
        plane = Plane(**p)

    settings = SimulationSettings()
    if "simulation" in data:
        sim = _section(data, "simulation", source)
        settings = SimulationSettings(**_fields(sim, "simulation", _SIMULATION_KEYS, source, all_optional=True))
    if isinstance(cloth, MeshCloth):
        _check_mesh_derived(cloth, settings, source)
    else:
        _check_derived(cloth, settings, source)
    meshes = _mesh_colliders(data["meshes"], source, _base_dir(source, base_dir)) if "meshes" in data else ()
    return Scene(cloth=cloth, sphere=sphere, plane=plane, simulation=settings, source=source, meshes=meshes)


MESH_FORMATS = (".obj", ".usda", ".usd", ".usdc", ".usdz")
MAX_KEYFRAME = 10_000_000  # a keyframe's frame: the collider's frames are precomputed up to the last one
_MESH_KEYS = {"mesh": "mesh_path", "friction": "fraction"}
_POSE_KEYS = {"translate": "vec3", "rotate": "vec3", "scale": "scale"}


def _base_dir(source: str, base_dir: str | os.PathLike | None) -> str:
    if base_dir is not None:
        return os.fspath(base_dir)
    return os.path.dirname(os.path.abspath(source)) if os.path.isfile(source) else os.getcwd()


def _mesh_colliders(value: Any, source: str, base_dir: str) -> tuple[MeshCollider, ...]:
    value = _plain(value)
    if not isinstance(value, list):
        raise SceneError(f"{source}: 'meshes' expected a list of mesh colliders such as "
                         f"[{{\"mesh\": \"table.obj\", \"friction\": 0.3}}], got {_shown(value)}")
    return tuple(_mesh_collider(entry, f"meshes[{k}]", source, base_dir) for k, entry in enumerate(value))


def _mesh_collider(entry: Any, where: str, source: str, base_dir: str) -> MeshCollider:
    if not isinstance(entry, dict):
        raise SceneError(f"{source}: '{where}' must be a JSON object such as {{\"mesh\": \"table.obj\", "
                         f"\"friction\": 0.3}}, got {_kind_of(entry)}")
    values = _fields(entry, where, _MESH_KEYS, source, extra_allowed={"transform", "keyframes", "prim"})
    path = _mesh_file(values["mesh"], f"{where}.mesh", source, base_dir)
    prim = None
    if "prim" in entry:
        prim = _field(entry["prim"], f"{where}.prim", "prim", source)
        if os.path.splitext(path)[1].lower() == ".obj":
            raise SceneError(f"{source}: '{where}.prim' names a prim, but {_shown(values['mesh'])} is an OBJ file, "
                             "which has none")
    transform = Pose()
    if "transform" in entry:
        transform = _pose(entry["transform"], f"{where}.transform", source)
    keyframes = _keyframes(entry.get("keyframes", []), f"{where}.keyframes", source)
    return MeshCollider(mesh=path, friction=values["friction"], transform=transform, keyframes=keyframes, prim=prim)


# The mesh form of the cloth: the grid's material keys, its shape keys replaced by the mesh.
_MESH_CLOTH_KEYS = {"mesh": "mesh_path", "thickness": "nonnegative", "damping": "percent", "density": "positive",
                    "ks": "nonnegative"}
_MESH_CLOTH_OPTIONAL = {"enable_structural": "bool", "enable_shearing": "bool", "enable_bending": "bool",
                        "mass": "mass_mode", "prim": "prim"}
_GRID_ONLY_KEYS = ("width", "height", "num_width_points", "num_height_points", "orientation", "pinned")


def _mesh_cloth(section: dict, source: str, base_dir: str) -> MeshCloth:
    from .mesh_io import check_cloth_mesh

    for key in _GRID_ONLY_KEYS:
        if key in section:
            instead = "'pinned_vertices' (vertex indices)" if key == "pinned" else "nothing: the mesh gives the shape"
            raise SceneError(f"{source}: 'cloth.{key}' is a key of the CS184 grid; a cloth given by 'cloth.mesh' "
                             f"takes {instead}")
    extra = {"pinned_vertices", "transform"}
    values = _fields(section, "cloth", _MESH_CLOTH_KEYS, source, extra_allowed=extra | set(_MESH_CLOTH_OPTIONAL))
    values.update(_fields(section, "cloth", _MESH_CLOTH_OPTIONAL, source, extra_allowed=extra | set(_MESH_CLOTH_KEYS),
                          all_optional=True))
    path = _mesh_file(values.pop("mesh"), "cloth.mesh", source, base_dir)
    transform = _pose(section["transform"], "cloth.transform", source) if "transform" in section else Pose()
    geometry = _load_mesh(path, values.get("prim"), transform, "cloth.mesh", source, check_cloth_mesh)
    pinned = _vertex_indices(section.get("pinned_vertices", []), "cloth.pinned_vertices", geometry.num_points, source)
    return MeshCloth(mesh=path, **values, pinned_vertices=pinned, transform=transform, geometry=geometry)


def _load_mesh(path: str, prim: str | None, pose: Pose, where: str, source: str, check):
    """The mesh at ``path`` read, moved by ``pose`` and checked; a refusal names the scene, the key and the mesh."""
    from .mesh_io import load_mesh, transform_matrix

    matrix = None if pose == Pose() else transform_matrix(pose.scale, pose.rotate, pose.translate)
    try:
        return load_mesh(path, prim, matrix, check)
    except SceneError as e:
        raise type(e)(f"{source}: '{where}': {e}") from None


def _vertex_indices(value: Any, where: str, count: int, source: str) -> tuple[int, ...]:
    value = _plain(value)
    if not isinstance(value, list):
        raise SceneError(f"{source}: '{where}' expected a list of vertex indices (0-based), got {_shown(value)}")
    out = []
    for k, entry in enumerate(value):
        try:
            i = _PIN_COORDINATE(_plain(entry))
        except _Refused:
            raise SceneError(f"{source}: '{where}[{k}]' expected a vertex index (an integer >= 0), got "
                             f"{_shown(entry)}") from None
        if not 0 <= i < count:
            raise SceneError(f"{source}: '{where}[{k}]' = {i} is out of range: the mesh has {count} vertices "
                             f"(0 to {count - 1})")
        out.append(i)
    return tuple(out)


def _check_mesh_derived(cloth: MeshCloth, settings: SimulationSettings, source: str) -> None:
    """Refuses a mesh cloth whose vertex count, masses, edge lengths or substep float32 arithmetic cannot hold."""
    import numpy as np

    from .mesh_io import edge_faces
    from .mesh_model import vertex_masses

    mesh = cloth.geometry
    if mesh.num_points > MAX_MASSES:
        raise SceneError(f"{source}: 'cloth.mesh' has {mesh.num_points} vertices, more than the {MAX_MASSES} "
                         "masses a scene may hold")
    masses = vertex_masses(mesh, cloth.density, cloth.mass)
    for value, which in ((masses.min(), "smallest"), (masses.max(), "largest")):
        _check_derived_magnitude(source, f"the {which} vertex mass ('cloth.density' x the vertex's share of the "
                                 f"mesh's area, 'cloth.mass' = {cloth.mass!r}),", float(value), "kg")
    a, b = np.divmod(edge_faces(mesh)[0], mesh.num_points)
    shortest = float(np.linalg.norm(mesh.points[a] - mesh.points[b], axis=1).min())
    _check_derived_magnitude(source, "the shortest edge of 'cloth.mesh'", shortest, "units")
    _check_derived_magnitude(source, "the substep, 1 / ('simulation.frames_per_sec' x 'simulation.simulation_steps'),",
                             settings.dt, "s")


def _mesh_file(name: str, where: str, source: str, base_dir: str) -> str:
    if os.path.splitext(name)[1].lower() not in MESH_FORMATS:
        raise SceneError(f"{source}: '{where}' = {_shown(name)} is not an OBJ or USD file: expected a name ending "
                         f"in {', '.join(MESH_FORMATS)}")
    path = os.path.normpath(os.path.join(base_dir, os.path.expanduser(name)))
    if not os.path.isfile(path):
        why = "a folder, not a file" if os.path.isdir(path) else "no such file"
        raise SceneError(f"{source}: '{where}' = {_shown(name)}: {why} ({path}; a relative path is relative to "
                         "the scene file's folder)")
    return path


def _pose(value: Any, where: str, source: str) -> Pose:
    if not isinstance(value, dict):
        raise SceneError(f"{source}: '{where}' must be a JSON object with some of translate, rotate, scale, got "
                         f"{_kind_of(value)}")
    return Pose(**_fields(value, where, _POSE_KEYS, source, all_optional=True))


def _keyframes(value: Any, where: str, source: str) -> tuple[Keyframe, ...]:
    value = _plain(value)
    if not isinstance(value, list):
        raise SceneError(f"{source}: '{where}' expected a list of keyframes such as [{{\"frame\": 0}}, "
                         f"{{\"frame\": 90, \"translate\": [0, 1, 0]}}], got {_shown(value)}")
    out: list[Keyframe] = []
    for k, entry in enumerate(value):
        here = f"{where}[{k}]"
        if not isinstance(entry, dict):
            raise SceneError(f"{source}: '{here}' must be a JSON object with a frame and some of translate, "
                             f"rotate, scale, got {_kind_of(entry)}")
        if "frame" not in entry:
            raise SceneError(f"{source}: missing key '{here}.frame' ({_EXPECTED['frame']})")
        frame = _field(entry["frame"], f"{here}.frame", "frame", source)
        pose = _pose({key: v for key, v in entry.items() if key != "frame"}, here, source)
        if out and frame <= out[-1].frame:
            raise SceneError(f"{source}: '{here}.frame' = {frame} does not come after the frame {out[-1].frame} "
                             "of the keyframe before it: keyframes must be in increasing frame order")
        out.append(Keyframe(frame=frame, pose=pose))
    return tuple(out)


def _unit_normal(normal: tuple[float, float, float], source: str) -> tuple[float, float, float]:
    # hypot scales internally: no square of a component over- or underflows on the way to the length.
    norm = math.hypot(*normal)
    if norm == 0.0:
        raise SceneError(f"{source}: 'plane.normal' must be a non-zero vector, got {list(normal)}")
    return tuple(c / norm for c in normal)


def _check_derived(cloth: Cloth, settings: SimulationSettings, source: str) -> None:
    """Refuses a scene whose values are each acceptable but whose grid, mass per point, spacing or substep is not."""
    nw, nh = cloth.num_width_points, cloth.num_height_points
    if nw * nh > MAX_MASSES:
        raise SceneError(f"{source}: 'cloth.num_width_points' x 'cloth.num_height_points' = {nw} x {nh} = "
                         f"{nw * nh} masses, more than the {MAX_MASSES} a scene may hold")
    _check_derived_magnitude(source, "the mass per point, 'cloth.width' x 'cloth.height' x 'cloth.density' / "
                             "(num_width_points x num_height_points),", cloth.mass_per_point, "kg")
    for size, count, axis in ((cloth.width, nw, "width"), (cloth.height, nh, "height")):
        if count > 1:
            _check_derived_magnitude(source, f"the grid spacing along the {axis}, 'cloth.{axis}' / "
                                     f"('cloth.num_{axis}_points' - 1),", size / (count - 1), "units")
    _check_derived_magnitude(source, "the substep, 1 / ('simulation.frames_per_sec' x 'simulation.simulation_steps'),",
                             settings.dt, "s")


def _check_derived_magnitude(source: str, what: str, value: float, unit: str) -> None:
    if not MIN_MAGNITUDE <= value <= MAX_MAGNITUDE:
        raise SceneError(f"{source}: {what} is {value:.3g} {unit}, outside [{_e(MIN_MAGNITUDE)}, "
                         f"{_e(MAX_MAGNITUDE)}] where float32 arithmetic stays finite and normal; change those keys")


def _e(x: float) -> str:
    """1e12 and 1e-12 as people write them (not 1e+12)."""
    return f"{x:.0e}".replace("e+", "e")


def _kind_of(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(value), "a number")


def _section(data: dict, key: str, source: str) -> dict:
    value = data[key]
    if not isinstance(value, dict):
        raise SceneError(f"{source}: '{key}' must be a JSON object, got {_kind_of(value)}")
    return value


def _fields(
    section: dict,
    name: str,
    spec: dict[str, str],
    source: str,
    extra_allowed: frozenset | set = frozenset(),
    all_optional: bool = False,
) -> dict[str, Any]:
    for key in section:
        if key not in spec and key not in extra_allowed:
            expected = ", ".join(sorted(set(spec) | set(extra_allowed)))
            raise SceneError(f"{source}: unknown key '{name}.{_key(key)}' (expected one of: {expected})")
    out = {}
    for key, kind in spec.items():
        if key not in section:
            if all_optional:
                continue
            raise SceneError(f"{source}: missing key '{name}.{key}' ({_EXPECTED[kind]})")
        out[key] = _field(section[key], f"{name}.{key}", kind, source)
    return out


_MAGNITUDES = f"{_e(MIN_MAGNITUDE)} to {_e(MAX_MAGNITUDE)}"
_EXPECTED = {
    "positive": f"expected a finite number > 0, from {_MAGNITUDES}",
    "nonnegative": f"expected a finite number >= 0: 0 or from {_MAGNITUDES}",
    "percent": f"expected a finite number in [0, 100]: 0 or from {_e(MIN_MAGNITUDE)}",
    "fraction": f"expected a finite number in [0, 1]: 0 or from {_e(MIN_MAGNITUDE)}",
    "count": f"expected an integer >= 1, at most {MAX_MASSES}",
    "substeps": f"expected an integer >= 1, at most {MAX_SUBSTEPS}",
    "seed": "expected an integer >= 0, below 2**63",
    "bool": "expected true or false",
    "orientation": "expected 0 (horizontal) or 1 (vertical)",
    "mass_mode": "expected \"area\" or \"uniform\"",
    "prim": "expected the path of a prim, such as \"/World/Cloth\"",
    "vec3": f"expected a list of 3 finite numbers, each 0 or of magnitude {_MAGNITUDES}",
    "damping_mode": "expected \"per_step\" or \"per_second\"",
    "mesh_path": "expected the path of an OBJ or USD file, relative to the scene file's folder",
    "scale": f"expected a number > 0 or a list of 3 numbers > 0, each from {_MAGNITUDES}",
    "frame": f"expected an integer >= 0, at most {MAX_KEYFRAME}",
    "provot_mode": "expected \"mean\" or \"sequential\"",
}


class _Refused(Exception):
    """A value its key does not accept; the argument, where there is one, says what about it is wrong."""


def _field(value: Any, where: str, kind: str, source: str) -> Any:
    value = _plain(value)
    try:
        return _CONVERT[kind](value)
    except _Refused as e:
        why = f": {e.args[0]}" if e.args else ""
        raise SceneError(f"{source}: '{where}' {_EXPECTED[kind]}, got {_shown(value)}{why}") from None


def _plain(value: Any) -> Any:
    """NumPy scalars and arrays as Python numbers and lists, and tuples as lists, so that they pass wherever the
    JSON values do (a scene's own tuples included)."""
    if isinstance(value, tuple):
        return list(value)
    if hasattr(value, "dtype") and hasattr(value, "tolist"):
        return value.tolist()
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _real(value: Any) -> float:
    """A finite number whose magnitude, unless it is 0, float32 arithmetic keeps finite and normal."""
    if not _is_number(value):
        raise _Refused()
    try:
        x = float(value)
    except OverflowError:
        raise _Refused("an integer too large for a float") from None
    if not math.isfinite(x):
        raise _Refused()
    if abs(x) > MAX_MAGNITUDE:
        raise _Refused(f"above {_e(MAX_MAGNITUDE)} in magnitude, where float32 products overflow")
    if x != 0.0 and abs(x) < MIN_MAGNITUDE:
        raise _Refused(f"non-zero and below {_e(MIN_MAGNITUDE)} in magnitude, where float32 products underflow")
    return x


def _in_range(low: float, high: float) -> Any:
    def convert(value: Any) -> float:
        x = _real(value)
        if not low <= x <= high:
            raise _Refused()
        return x

    return convert


def _positive(value: Any) -> float:
    x = _real(value)
    if not x > 0.0:
        raise _Refused()
    return x


def _integer(low: int, high: int, cap: bool = True) -> Any:
    """An integer in [low, high]; JSON has one number type, so 50.0 passes as 50 but 50.5 does not. ``cap``: high is
    a limit of size (a message says a value above it is too large), not one of meaning."""

    def convert(value: Any) -> int:
        if not _is_number(value):
            raise _Refused()
        if not isinstance(value, numbers.Integral):
            try:
                x = float(value)
            except OverflowError:
                raise _Refused("too large") from None
            if not math.isfinite(x) or x != math.floor(x):
                raise _Refused()
            value = x
        n = int(value)
        if n > high:
            raise _Refused("too large") if cap else _Refused()
        if n < low:
            raise _Refused()
        return n

    return convert


def _boolean(value: Any) -> bool:
    if not isinstance(value, bool):
        raise _Refused()
    return value


def _mass_mode(value: Any) -> str:
    if not isinstance(value, str) or value not in MASS_MODES:
        raise _Refused()
    return value


def _prim(value: Any) -> str:
    if not isinstance(value, str) or not value.startswith("/") or "\x00" in value:
        raise _Refused()
    return value


def _vec3(value: Any) -> tuple[float, float, float]:
    if not isinstance(value, list) or len(value) != 3:
        raise _Refused()
    return tuple(_real(_plain(c)) for c in value)


def _scale(value: Any) -> tuple[float, float, float]:
    components = value if isinstance(value, list) else [value] * 3
    if len(components) != 3:
        raise _Refused()
    return tuple(_positive(_plain(c)) for c in components)


def _mesh_path(value: Any) -> str:
    if not isinstance(value, str) or not value.strip() or "\x00" in value:
        raise _Refused()
    return value


def _choice(choices: tuple[str, ...]) -> Any:
    def convert(value: Any) -> str:
        if not isinstance(value, str) or value not in choices:
            raise _Refused()
        return value

    return convert


_CONVERT = {
    "positive": _positive,
    "nonnegative": _in_range(0.0, math.inf),
    "percent": _in_range(0.0, 100.0),
    "fraction": _in_range(0.0, 1.0),
    "count": _integer(1, MAX_MASSES),
    "substeps": _integer(1, MAX_SUBSTEPS),
    "seed": _integer(0, MAX_SEED),
    "orientation": _integer(HORIZONTAL, VERTICAL, cap=False),
    "bool": _boolean,
    "mass_mode": _mass_mode,
    "prim": _prim,
    "vec3": _vec3,
    "scale": _scale,
    "mesh_path": _mesh_path,
    "frame": _integer(0, MAX_KEYFRAME),
    "damping_mode": _choice(DAMPING_MODES),
    "provot_mode": _choice(PROVOT_MODES),
}

# How a message shows a value: short whatever its size or depth.
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 3, 6, 4, 60, 60


def _shown(value: Any) -> str:
    """A value as a message shows it: as JSON writes it where JSON can hold it (NaN, Infinity, true, null), and
    never long, deep or slow to write (a huge integer, a deeply nested list)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    if value is None or isinstance(value, (bool, int, float)) or (isinstance(value, str) and len(value) <= 60):
        return json.dumps(value)
    try:
        return _REPR.repr(value)
    except ValueError:  # a container of an integer beyond the digit limit of int-to-str
        return f"a {type(value).__name__}"


def _key(key: Any) -> str:
    """A key as a message names it, cut short."""
    text = str(key)
    return text if len(text) <= 60 else text[:57] + "..."


def _shown_key(key: Any) -> str:
    return f"'{_key(key)}'"


_PIN_COORDINATE = _integer(-(2**63), 2**63 - 1)


def _pins(value: Any, nw: int, nh: int, source: str) -> tuple[tuple[int, int], ...]:
    value = _plain(value)
    if not isinstance(value, list):
        raise SceneError(f"{source}: 'cloth.pinned' expected a list of [x, y] pairs, got {_shown(value)}")
    return tuple(_pin(_plain(entry), f"cloth.pinned[{k}]", nw, nh, source) for k, entry in enumerate(value))


def _pin(entry: Any, where: str, nw: int, nh: int, source: str) -> tuple[int, int]:
    try:
        if not isinstance(entry, list) or len(entry) != 2:
            raise _Refused()
        x, y = (_PIN_COORDINATE(_plain(c)) for c in entry)
    except _Refused:
        raise SceneError(f"{source}: '{where}' expected an [x, y] pair of integers, got {_shown(entry)}") from None
    if not (0 <= x < nw and 0 <= y < nh):
        raise SceneError(
            f"{source}: '{where}' = [{x}, {y}] is outside the {nw} x {nh} grid "
            f"(x must be in [0, {nw - 1}], y in [0, {nh - 1}])"
        )
    return x, y
