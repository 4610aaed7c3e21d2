"""A USD stage as a scene: the cloth and the colliders are prims marked with warpcloth's attributes.

So that a cloth exported from Blender or another DCC tool can be simulated without writing JSON: mark the cloth's
``UsdGeom.Mesh`` with ``custom bool warpcloth:cloth = true`` and give it the material as attributes named like the
JSON keys of a mesh cloth (``warpcloth:ks``, ``warpcloth:density``, ``warpcloth:damping``,
``warpcloth:thickness``; optionally ``warpcloth:enable_structural`` and the other flags, ``warpcloth:mass``
("area" or "uniform"), ``warpcloth:pinned_vertices`` (``int[]``)) and, if wanted, the ``simulation`` keys
(``warpcloth:frames_per_sec``, ``warpcloth:simulation_steps``, ``warpcloth:gravity``, ...). Mark each collider
``UsdGeom.Mesh`` with ``warpcloth:collider = true`` and ``warpcloth:friction``; a ``UsdGeom.Sphere`` so marked is
the scene's sphere. Prims keep their transforms (applied as the stage composes them).

Gravity, unless ``warpcloth:gravity`` is given, is 9.8 m/s^2 down the stage's up axis, in the stage's units
(``metersPerUnit``): ``(0, 0, -9.8)`` for a Z-up stage in metres, ``(0, -980, 0)`` for a Y-up stage in centimetres.
The values are checked as the JSON scene's are, and a refusal names the stage, the prim and the attribute.
"""

from __future__ import annotations

import os
import re
from typing import Any

import numpy as np

from .scene import _MESH_CLOTH_KEYS, _MESH_CLOTH_OPTIONAL, _SIMULATION_KEYS, Scene, SceneError, parse_scene

__all__ = ["CLOTH_FLAG", "COLLIDER_FLAG", "NAMESPACE", "read_usd_scene"]

NAMESPACE = "warpcloth:"
CLOTH_FLAG = NAMESPACE + "cloth"
COLLIDER_FLAG = NAMESPACE + "collider"
STANDARD_GRAVITY = 9.8  # m/s^2, as CS184's scenes

# The attributes each kind of prim may carry (without the namespace), from the JSON keys they stand for.
_CLOTH_KEYS = tuple(k for k in (*_MESH_CLOTH_KEYS, *_MESH_CLOTH_OPTIONAL) if k not in ("mesh", "prim"))
_CLOTH_ATTRIBUTES = ("cloth", *_CLOTH_KEYS, "pinned_vertices", *_SIMULATION_KEYS)
_COLLIDER_ATTRIBUTES = ("collider", "cloth", "friction")  # "cloth": false is allowed, and ignored


def read_usd_scene(path: str | os.PathLike) -> Scene:
    """The scene a stage describes with warpcloth's attributes (see the module's text).

    Raises:
        SceneError: naming the stage and, where one is at fault, the prim and its attribute: the stage cannot be
            read, no prim or several are marked as the cloth, a marked prim is of a kind that cannot be one, an
            attribute is unknown, missing or holds a value its JSON key would not take, or the cloth mesh cannot
            be a cloth (:class:`~warpcloth.mesh_io.MeshError`).
    """
    from pxr import Usd, UsdGeom

    from .usd import _open_stage

    shown = os.fspath(path)
    path = os.path.abspath(shown)
    stage = _open_stage(shown)
    marked = {CLOTH_FLAG: [], COLLIDER_FLAG: []}
    for prim in stage.Traverse():
        for flag, prims in marked.items():
            if _flag(prim, flag, shown):
                prims.append(prim)
    clothes = marked[CLOTH_FLAG]
    if not clothes:
        raise SceneError(f"{shown}: no prim is marked as the cloth; give the cloth's Mesh the attribute "
                         f"`custom bool {CLOTH_FLAG} = true` (and {NAMESPACE}ks, {NAMESPACE}density, ...)")
    if len(clothes) > 1:
        raise SceneError(f"{shown}: {len(clothes)} prims are marked as the cloth "
                         f"({', '.join(str(p.GetPath()) for p in clothes[:6])}); a scene has one cloth")
    cloth = clothes[0]
    if not cloth.IsA(UsdGeom.Mesh):
        raise SceneError(f"{shown}: {cloth.GetPath()} is marked as the cloth ({CLOTH_FLAG}) but is a "
                         f"{cloth.GetTypeName() or 'typeless prim'}, not a Mesh")
    if cloth in marked[COLLIDER_FLAG]:
        raise SceneError(f"{shown}: {cloth.GetPath()} is marked both as the cloth and as a collider")
    values = _attributes(cloth, _CLOTH_ATTRIBUTES, shown)
    values.pop("cloth")
    simulation = {k: values.pop(k) for k in list(values) if k in _SIMULATION_KEYS}
    simulation.setdefault("gravity", _stage_gravity(stage))
    data: dict[str, Any] = {"cloth": {"mesh": path, "prim": str(cloth.GetPath()), **values},
                            "simulation": simulation}
    where = {"cloth": cloth, "simulation": cloth}
    meshes = []
    for prim in marked[COLLIDER_FLAG]:
        collider = _attributes(prim, _COLLIDER_ATTRIBUTES, shown)
        collider.pop("collider")
        collider.pop("cloth", None)
        if prim.IsA(UsdGeom.Sphere):
            if "sphere" in data:
                raise SceneError(f"{shown}: {prim.GetPath()} is a second sphere collider; a scene has one sphere "
                                 f"({where['sphere'].GetPath()} is the first)")
            data["sphere"] = {**_sphere(prim, Usd.TimeCode.EarliestTime(), shown), **collider}
            where["sphere"] = prim
        elif prim.IsA(UsdGeom.Mesh):
            where[f"meshes[{len(meshes)}]"] = prim
            meshes.append({"mesh": path, "prim": str(prim.GetPath()), **collider})
        else:
            raise SceneError(f"{shown}: {prim.GetPath()} is marked as a collider ({COLLIDER_FLAG}) but is a "
                             f"{prim.GetTypeName() or 'typeless prim'}; a collider is a Mesh or a Sphere")
    if meshes:
        data["meshes"] = meshes
    try:
        return parse_scene(data, source=shown, base_dir=os.path.dirname(path))
    except SceneError as e:
        raise type(e)(_in_usd_terms(str(e), where)) from None


def _flag(prim, name: str, shown: str) -> bool:
    attr = prim.GetAttribute(name)
    if not attr or not attr.HasAuthoredValue():
        return False
    value = attr.Get()
    if not isinstance(value, bool):
        raise SceneError(f"{shown}: {prim.GetPath()}: '{name}' must be a bool (true or false), got "
                         f"{attr.GetTypeName()} {_plain(value)!r}")
    return value


def _attributes(prim, allowed: tuple[str, ...], shown: str) -> dict[str, Any]:
    """The prim's ``warpcloth:`` attributes as the JSON values they stand for (arrays as lists, tokens as
    strings); an attribute the prim may not carry is refused here, the values are checked by parse_scene."""
    out = {}
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if not name.startswith(NAMESPACE) or not attr.HasAuthoredValue():
            continue
        key = name[len(NAMESPACE):]
        if key not in allowed:
            raise SceneError(f"{shown}: {prim.GetPath()}: unknown attribute '{name}' (expected one of: "
                             f"{', '.join(NAMESPACE + k for k in sorted(allowed))})")
        out[key] = _plain(attr.Get())
    return out


def _plain(value: Any) -> Any:
    """A USD value as JSON would hold it: numbers, strings, booleans, lists."""
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    try:
        return np.asarray(value).tolist()  # Vt arrays, Gf vectors
    except (TypeError, ValueError):
        return str(value)


def _stage_gravity(stage) -> list[float]:
    from pxr import UsdGeom

    g = STANDARD_GRAVITY / UsdGeom.GetStageMetersPerUnit(stage)
    return [0.0, 0.0, -g] if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z else [0.0, -g, 0.0]


def _sphere(prim, time, shown: str) -> dict[str, Any]:
    """The sphere's centre and radius in the world: its transform must scale it equally along every axis."""
    from pxr import UsdGeom

    m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))  # row vectors: p' = [p, 1] M
    scales = np.linalg.norm(m[:3, :3], axis=1)
    if not np.allclose(scales, scales[0], rtol=1e-6):
        raise SceneError(f"{shown}: {prim.GetPath()}: the sphere collider is scaled unevenly ({scales.tolist()}); "
                         "a sphere collider must stay a sphere")
    radius = UsdGeom.Sphere(prim).GetRadiusAttr().Get(time)
    return {"origin": m[3, :3].tolist(), "radius": float(radius) * float(scales[0])}


def _in_usd_terms(message: str, where: dict[str, Any]) -> str:
    """A parse_scene message about the JSON keys a stage's attributes stood for, about those attributes."""

    def attribute(match: re.Match) -> str:
        section, key, index = match.groups()
        prim = where.get(section)
        if prim is None:
            return match.group(0)
        if key in _SCHEMA_KEYS:  # a value of the prim's own schema (its points, a sphere's radius)
            return f"the {_SCHEMA_KEYS[key]} of {prim.GetPath()}"
        return f"'{NAMESPACE}{key}{index}' of {prim.GetPath()}"

    key = r"'([\w\[\]]+)\.(\w+)((?:\[\d+\])?)'"
    message = re.sub("missing key " + key, lambda m: "missing attribute " + attribute(m), message)
    return re.sub(key, attribute, message)


# JSON keys whose values a stage gives through the prim's schema, not through a warpcloth attribute.
_SCHEMA_KEYS = {"mesh": "mesh", "origin": "centre", "radius": "radius"}
