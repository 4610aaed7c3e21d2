"""The scene parameters that can be differentiated and fitted, and how each one maps onto the solver's material.

A parameter is named and valued as in the scene file: ``ks`` (N per unit length), ``damping`` (percent, read
through the scene's ``damping_mode``), ``density`` (kg per square unit), ``sphere_friction`` and
``plane_friction`` (in [0, 1]); ``friction`` stands for the friction of the scene's only collider. Each maps to one
field of :class:`warpcloth.solver.Material` through a smooth function, whose derivative carries the tape's
gradient back to the scene's units (chain rule).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from ..scene import REFERENCE_DT, Scene, parse_scene
from ..stability import stiffness_factor

__all__ = ["PARAMETER_NAMES", "Parameter", "resolve_parameters", "material_values", "scene_with"]

PARAMETER_NAMES = ("ks", "damping", "density", "friction", "sphere_friction", "plane_friction")


@dataclass(frozen=True)
class Parameter:
    """One fitted or differentiated scene parameter.

    Attributes:
        name: the name the caller used (``friction`` stays ``friction``).
        key: the scene parameter it stands for: ks, damping, density, sphere_friction or plane_friction.
        field: the :class:`~warpcloth.solver.Material` field it drives.
        unit: its unit, for reports.
        log: optimised as ``log(value)`` (positive parameters spanning decades) rather than as the value.
    """

    name: str
    key: str
    field: str
    unit: str
    log: bool

    def value(self, scene: Scene) -> float:
        c = scene.cloth
        if self.key in ("ks", "damping", "density"):
            return float(getattr(c, self.key))
        return float(_collider(scene, self.key).friction)

    def to_material(self, scene: Scene, value: float) -> tuple[float, float]:
        """The material field's value for ``value`` and its derivative d(field)/d(value)."""
        c, s = scene.cloth, scene.simulation
        if self.key == "ks":
            return value, 1.0
        if self.key == "density":
            area_per_point = c.mass_per_point / c.density  # grid or mesh
            return value * area_per_point, area_per_point
        if self.key == "damping":
            step = s.step_damping(value)
            if s.damping_mode == "per_step":
                return step, 0.01
            r = s.dt / REFERENCE_DT  # step = 1 - (1 - p / 100) ** r
            return step, r * (1.0 - value / 100.0) ** (r - 1.0) / 100.0
        return value, 1.0

    def bounds(self, scene: Scene) -> tuple[float, float]:
        """Default search interval: physical limits, and for ks and density the explicit stability limit."""
        c, dt = scene.cloth, scene.simulation.dt
        # stable_timestep(scene) >= dt  <=>  omega^2 = stiffness * ks / m <= 4 / dt^2; see warpcloth.stability
        stiffness = stiffness_factor(scene)
        if self.key == "ks":
            upper = 4.0 * c.mass_per_point / (stiffness * dt * dt) if stiffness > 0 else 1e9
            return 1e-2, upper
        if self.key == "density":
            area_per_point = c.mass_per_point / c.density  # grid or mesh
            lower = stiffness * c.ks * dt * dt / (4.0 * area_per_point)
            return max(lower, 1e-6), 1e6
        if self.key == "damping":
            return 1e-4, 50.0
        return 0.0, 1.0


def _collider(scene: Scene, key: str):
    collider = scene.sphere if key == "sphere_friction" else scene.plane
    if collider is None:
        raise ValueError(f"{scene.source}: the scene has no {key.split('_')[0]}, so {key!r} has no meaning")
    return collider


def resolve_parameters(scene: Scene, names: Iterable[str] | str) -> list[Parameter]:
    """The parameters named (a list, or a comma-separated string), checked against the scene.

    Raises:
        ValueError: an unknown or repeated name, ``friction`` on a scene with no collider or with both, or a
            friction of a collider the scene lacks.
    """
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    names = list(names)
    if not names:
        raise ValueError("no parameters given")
    out, keys = [], set()
    for name in names:
        if name not in PARAMETER_NAMES:
            raise ValueError(f"unknown parameter {name!r} (expected some of: {', '.join(PARAMETER_NAMES)})")
        key = name
        if name == "friction":
            have = [k for k, c in (("sphere_friction", scene.sphere), ("plane_friction", scene.plane)) if c]
            if len(have) != 1:
                raise ValueError(
                    f"{scene.source}: 'friction' names the friction of the scene's only collider, but the scene has "
                    f"{'none' if not have else 'a sphere and a plane'}; use sphere_friction or plane_friction")
            key = have[0]
        if key in keys:
            raise ValueError(f"parameter {name!r} is given twice")
        keys.add(key)
        if key in ("sphere_friction", "plane_friction"):
            _collider(scene, key)
        field = {"density": "mass"}.get(key, key)
        unit = {"ks": "N/m", "damping": "%", "density": "kg/m^2"}.get(key, "")
        out.append(Parameter(name=name, key=key, field=field, unit=unit, log=key in ("ks", "damping", "density")))
    return out


def material_values(scene: Scene) -> dict[str, float]:
    """The scene's material, as the solver's per-step fields (damping as a fraction per substep, mass per point)."""
    c = scene.cloth
    return {
        "ks": c.ks,
        "damping": scene.simulation.step_damping(c.damping),
        "mass": c.mass_per_point,
        "sphere_friction": scene.sphere.friction if scene.sphere else 0.0,
        "plane_friction": scene.plane.friction if scene.plane else 0.0,
    }


def scene_with(scene: Scene, values: dict[str, float]) -> Scene:
    """A copy of ``scene`` with parameters (keyed by parameter name or key) replaced, validated as a loaded scene."""
    data = scene.to_dict()
    for name, value in values.items():
        key = resolve_parameters(scene, [name])[0].key
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
        if key in ("ks", "damping", "density"):
            data["cloth"][key] = value
        else:
            data["sphere" if key == "sphere_friction" else "plane"]["friction"] = value
    return parse_scene(data, source=scene.source)
