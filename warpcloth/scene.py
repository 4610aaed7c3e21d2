"""CS184 ClothSim scene files: reading, validating and describing them.

The format is the one of the CS184 skeleton's ``loadObjectsFromFile`` (see ``scenes/`` for the five original
files): top-level objects ``cloth`` (required), ``sphere`` and ``plane`` (optional), plus one optional object of
our own, ``simulation``, whose defaults reproduce CS184. Units are the scene's own: lengths in scene units
(metres by convention), density in kg per square unit, ``ks`` in N per unit length, damping in percent per step.
"""

from __future__ import annotations

import difflib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = [
    "Cloth",
    "Plane",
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
    cloth: Cloth
    sphere: Sphere | None = None
    plane: Plane | None = None
    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    source: str = "<scene>"  # where the scene came from, for messages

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
        out: dict[str, Any] = {"cloth": asdict(self.cloth)}
        out["cloth"]["pinned"] = [list(p) for p in self.cloth.pinned]
        if self.sphere is not None:
            out["sphere"] = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.sphere).items()}
        if self.plane is not None:
            out["plane"] = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.plane).items()}
        sim = asdict(self.simulation)
        sim["gravity"] = list(sim["gravity"])
        out["simulation"] = sim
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

    Raises:
        SceneError: the file cannot be read, is not JSON, or does not describe a valid scene; or ``scene`` is
            neither a file nor a shipped name (the message lists the shipped names). The message names the file,
            the key and what was expected.
    """
    path = os.fspath(scene)
    if not os.path.isfile(path) and path in shipped_scenes():
        from importlib.resources import files

        text = files("warpcloth.scenes").joinpath(f"{path}.json").read_text(encoding="utf-8")
    elif not os.path.exists(path):
        raise SceneError(f"{path}: no such scene file, and not the name of a shipped scene ({_shipped_hint(path)})")
    else:
        try:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        except OSError as e:
            raise SceneError(f"{path}: cannot read scene file ({e.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise SceneError(f"{path}: malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}") from None
    return parse_scene(data, source=path)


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


# What each key must hold: (kind, required). Kinds are checked by _field below.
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
    "simulation_steps": "count",
    "gravity": "vec3",
    "seed": "int",
    "self_collision": "bool",
    "damping_mode": "damping_mode",
}


def parse_scene(data: Any, source: str = "<scene>") -> Scene:
    """Validates a scene dictionary (the parsed JSON) and builds a :class:`Scene`.

    Raises:
        SceneError: naming ``source``, the key and what was expected.
    """
    if not isinstance(data, dict):
        raise SceneError(f"{source}: the top level must be a JSON object, got {_kind_of(data)}")
    allowed = {"cloth", "sphere", "plane", "simulation"}
    for key in data:
        if key not in allowed:
            raise SceneError(f"{source}: unknown top-level key '{key}' (expected one of: {', '.join(sorted(allowed))})")
    if "cloth" not in data:
        raise SceneError(f"{source}: missing top-level key 'cloth'")

    cloth_data = _section(data, "cloth", source)
    values = _fields(cloth_data, "cloth", _CLOTH_KEYS, source, extra_allowed={"pinned"})
    pinned = _pins(cloth_data.get("pinned", []), values["num_width_points"], values["num_height_points"], source)
    cloth = Cloth(**values, pinned=pinned)

    sphere = None
    if "sphere" in data:
        sphere = Sphere(**_fields(_section(data, "sphere", source), "sphere", _SPHERE_KEYS, source))
    plane = None
    if "plane" in data:
        p = _fields(_section(data, "plane", source), "plane", _PLANE_KEYS, source)
        norm = math.sqrt(sum(c * c for c in p["normal"]))
        if norm == 0.0:
            raise SceneError(f"{source}: 'plane.normal' must be a non-zero vector, got {list(p['normal'])}")
        p["normal"] = tuple(c / norm for c in p["normal"])
        plane = Plane(**p)

    settings = SimulationSettings()
    if "simulation" in data:
        sim = _section(data, "simulation", source)
        settings = SimulationSettings(**_fields(sim, "simulation", _SIMULATION_KEYS, source, all_optional=True))
    return Scene(cloth=cloth, sphere=sphere, plane=plane, simulation=settings, source=source)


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
            raise SceneError(f"{source}: unknown key '{name}.{key}' (expected one of: {expected})")
    out = {}
    for key, kind in spec.items():
        if key not in section:
            if all_optional:
                continue
            raise SceneError(f"{source}: missing key '{name}.{key}' ({_EXPECTED[kind]})")
        out[key] = _field(section[key], f"{name}.{key}", kind, source)
    return out


_EXPECTED = {
    "positive": "expected a finite number > 0",
    "nonnegative": "expected a finite number >= 0",
    "percent": "expected a finite number in [0, 100]",
    "fraction": "expected a finite number in [0, 1]",
    "count": "expected an integer >= 1",
    "int": "expected an integer",
    "bool": "expected true or false",
    "orientation": "expected 0 (horizontal) or 1 (vertical)",
    "vec3": "expected a list of 3 finite numbers",
    "damping_mode": "expected \"per_step\" or \"per_second\"",
}


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _field(value: Any, where: str, kind: str, source: str) -> Any:
    def fail() -> SceneError:
        return SceneError(f"{source}: '{where}' {_EXPECTED[kind]}, got {json.dumps(value)}")

    if kind == "damping_mode":
        if value not in DAMPING_MODES:
            raise fail()
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise fail()
        return value
    if kind in ("count", "int", "orientation"):
        # JSON has one number type; accept 50.0 as 50 but not 50.5.
        if not _is_number(value) or not math.isfinite(value) or value != int(value):
            raise fail()
        value = int(value)
        if (kind == "count" and value < 1) or (kind == "orientation" and value not in (HORIZONTAL, VERTICAL)):
            raise fail()
        return value
    if kind == "vec3":
        if not isinstance(value, list) or len(value) != 3:
            raise fail()
        if not all(_is_number(c) and math.isfinite(c) for c in value):
            raise fail()
        return tuple(float(c) for c in value)
    if not _is_number(value) or not math.isfinite(value):
        raise fail()
    value = float(value)
    ok = {
        "positive": value > 0.0,
        "nonnegative": value >= 0.0,
        "percent": 0.0 <= value <= 100.0,
        "fraction": 0.0 <= value <= 1.0,
    }[kind]
    if not ok:
        raise fail()
    return value


def _pins(value: Any, nw: int, nh: int, source: str) -> tuple[tuple[int, int], ...]:
    if not isinstance(value, list):
        raise SceneError(f"{source}: 'cloth.pinned' expected a list of [x, y] pairs, got {json.dumps(value)}")
    pins = []
    for k, entry in enumerate(value):
        where = f"cloth.pinned[{k}]"
        if (
            not isinstance(entry, list)
            or len(entry) != 2
            or not all(_is_number(c) and math.isfinite(c) and c == int(c) for c in entry)
        ):
            raise SceneError(f"{source}: '{where}' expected an [x, y] pair of integers, got {json.dumps(entry)}")
        x, y = int(entry[0]), int(entry[1])
        if not (0 <= x < nw and 0 <= y < nh):
            raise SceneError(
                f"{source}: '{where}' = [{x}, {y}] is outside the {nw} x {nh} grid "
                f"(x must be in [0, {nw - 1}], y in [0, {nh - 1}])"
            )
        pins.append((x, y))
    return tuple(pins)

