"""``warpcloth study``: the comparison images of the CS184 writeup, each a labelled contact sheet PNG.

Every sheet is simulated from the shipped scenes (``pinned2``, ``sphere``, ``selfCollision``) with one parameter
changed at a time, then rendered headlessly. Simulations shared by several sheets run once.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from importlib.resources import files
from typing import Any

import numpy as np

from ..scene import Scene, load_scene

__all__ = ["SHEETS", "StudySettings", "run_study"]

SHEETS = ("ks", "density", "damping", "springs", "phong_terms", "bump_displacement", "mirror_toon", "self_collision")

# A factory of per-simulation progress callbacks: given a label, a ``(done, total)`` callback or None.
ProgressFactory = Callable[[str], Callable[[int, int], None] | None]


@dataclass(frozen=True)
class StudySettings:
    """What the study simulates and how it renders.

    Attributes:
        frames: frames simulated for the rest state of pinned2 and sphere (90 per second).
        size: (width, height) of one panel in pixels.
        device: Warp device of the simulations.
        ks_values: spring constants compared, N per unit length.
        density_values: densities compared, kg per square unit.
        damping_values: dampings compared, percent per substep (low, high).
        damping_frames: frames shown for each damping, in motion and at rest; default ``frames`` / 16, / 8, / 4
            and ``frames``.
        self_collision_frames: early, mid and rest frames of the selfCollision scene.
        sphere_resolutions: (latitudes, longitudes) of the sphere in the bump / displacement comparison.
        height_scale: displacement per unit of height, scene units.
        scenes: scenes used instead of the shipped ``pinned2``, ``sphere`` and ``selfCollision``, by name.
    """

    frames: int = 240
    size: tuple[int, int] = (400, 300)
    device: str = "cpu"
    ks_values: tuple[float, ...] = (500.0, 5000.0, 50000.0)
    density_values: tuple[float, ...] = (15.0, 150.0, 1500.0)
    damping_values: tuple[float, ...] = (0.02, 1.0)
    damping_frames: tuple[int, ...] | None = None
    self_collision_frames: tuple[int, int, int] = (35, 70, 300)
    sphere_resolutions: tuple[tuple[int, int], ...] = ((12, 12), (128, 128))
    height_scale: float = 0.03  # a little more than render's default, so the silhouettes differ at a glance
    scenes: dict[str, Scene] = field(default_factory=dict)


def run_study(
    out_dir: str | os.PathLike,
    sheets: tuple[str, ...] | list[str] | None = None,
    settings: StudySettings | None = None,
    progress: ProgressFactory | None = None,
    **changes: Any,
) -> list[str]:
    """Simulates, renders and writes the contact sheets.

    Args:
        out_dir: folder of the PNG files (created if needed), one per sheet: ``<sheet>.png``.
        sheets: names from :data:`SHEETS`; all by default.
        settings: what to simulate and render; :class:`StudySettings` defaults (CS184's) otherwise.
        progress: factory of per-simulation progress callbacks (see :data:`ProgressFactory`).
        **changes: fields of :class:`StudySettings` replacing those of ``settings``.

    Returns:
        The paths written, in the order of ``sheets``.

    Raises:
        ValueError: an unknown sheet name.
    """
    from .render import save_png
    from .render.sheet import contact_sheet

    settings = replace(settings or StudySettings(), **changes)
    sheets = list(SHEETS if sheets is None else sheets)
    unknown = [s for s in sheets if s not in SHEETS]
    if unknown:
        raise ValueError(f"unknown study sheets {unknown} (expected some of: {', '.join(SHEETS)})")
    study = _Study(settings, progress)
    # Ask every sheet for its simulations first, so the progress labels can count them.
    for name in sheets:
        _SHEET_BUILDERS[name](study, plan=True)
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for name in sheets:
        layout = _SHEET_BUILDERS[name](study, plan=False)
        path = os.path.join(os.fspath(out_dir), f"{name}.png")
        save_png(path, contact_sheet(**layout))
        written.append(path)
    return written


class _Study:
    """Runs each distinct simulation once, as long as the longest use of it, and renders panels from it."""

    def __init__(self, settings: StudySettings, progress: ProgressFactory | None):
        self.settings = settings
        self.progress = progress
        self._planned: dict[tuple, int] = {}  # simulation -> frames needed
        self._done: dict[tuple, np.ndarray] = {}
        self._scenes: dict[str, Scene] = dict(settings.scenes)

    def scene(self, name: str, **cloth: Any) -> Scene:
        if name not in self._scenes:
            self._scenes[name] = load_scene(files("warpcloth.scenes").joinpath(f"{name}.json"))
        base = self._scenes[name]
        return base.with_cloth(**cloth) if cloth else base

    def plan(self, name: str, frames: int, **cloth: Any) -> None:
        key = self._key(name, cloth)
        self._planned[key] = max(frames, self._planned.get(key, 0))

    def trajectory(self, name: str, frames: int, **cloth: Any) -> np.ndarray:
        """(frames + 1, N, 3) positions of scene ``name`` with the cloth parameters ``cloth`` changed."""
        from ..simulator import Simulator

        key = self._key(name, cloth)
        if key not in self._done or len(self._done[key]) <= frames:
            self.plan(name, frames, **cloth)
            changed = dict(key[1])
            what = ", ".join(f"{k} {v:g}" for k, v in changed.items()) or "as shipped"
            label = f"simulation {len(self._done) + 1}/{len(self._planned)}: {name} ({what})"
            callback = self.progress(label) if self.progress is not None else None
            sim = Simulator(self.scene(name, **changed), device=self.settings.device)
            self._done[key] = sim.rollout(self._planned[key], progress=callback)
        return self._done[key][: frames + 1]

    def render(self, scene: Scene, positions: np.ndarray, shader: str = "phong", **options: Any) -> np.ndarray:
        from .render import render_frame

        return render_frame(scene, positions, shader, size=self.settings.size, **options)

    def _key(self, name: str, cloth: dict) -> tuple:
        # A value equal to the scene's own is no change: ks = 5000 on pinned2 is the shipped run.
        base = self.scene(name).cloth
        return (name, tuple(sorted((k, v) for k, v in cloth.items() if getattr(base, k) != v)))


def _close_camera(scene: Scene) -> Any:
    """A nearer view than CS184's of the sphere and the cloth draped on it, slightly from above."""
    from .render import Camera

    ox, oy, oz = scene.sphere.origin
    r = scene.sphere.radius
    return Camera(eye=(ox, oy + 2.0 * r, oz + 6.5 * r), target=(ox, oy - 0.4 * r, oz))


def _sphere_camera(scene: Scene) -> Any:
    """Close on the bare sphere, so its silhouette shows the tessellation."""
    from .render import Camera

    ox, oy, oz = scene.sphere.origin
    r = scene.sphere.radius
    return Camera(eye=(ox, oy + 1.2 * r, oz + 4.2 * r), target=(ox, oy, oz))


def _parameter_sheet(study: _Study, plan: bool, parameter: str, values: tuple, unit: str) -> dict | None:
    s = study.settings
    scenes = ("pinned2", "sphere")
    if plan:
        for name in scenes:
            for value in values:
                study.plan(name, s.frames, **{parameter: value})
        return None
    rows = []
    for name in scenes:
        row = []
        for value in values:
            scene = study.scene(name, **{parameter: value})
            final = study.trajectory(name, s.frames, **{parameter: value})[-1]
            camera = _close_camera(scene) if scene.sphere is not None else None
            row.append(study.render(scene, final, camera=camera))
        rows.append(row)
    return {
        "title": f"{parameter}: " + " / ".join(f"{v:g}" for v in values) + f" {unit}",
        "note": f"rest state at frame {s.frames}; all other parameters as in the CS184 scenes",
        "panels": rows,
        "column_labels": [f"{parameter} = {v:g}" for v in values],
        "row_labels": list(scenes),
    }


def _ks_sheet(study: _Study, plan: bool) -> dict | None:
    return _parameter_sheet(study, plan, "ks", study.settings.ks_values, "N/m")


def _density_sheet(study: _Study, plan: bool) -> dict | None:
    return _parameter_sheet(study, plan, "density", study.settings.density_values, "kg/m^2")


def _damping_sheet(study: _Study, plan: bool) -> dict | None:
    s = study.settings
    shown = s.damping_frames or (s.frames // 16, s.frames // 8, s.frames // 4, s.frames)
    frames = max(shown)
    cases = [(name, d) for name in ("pinned2", "sphere") for d in s.damping_values]
    if plan:
        for name, d in cases:
            study.plan(name, frames, damping=d)
        return None
    rows = []
    for name, d in cases:
        scene = study.scene(name, damping=d)
        trajectory = study.trajectory(name, frames, damping=d)
        # CS184's own view: the whole fall from y = 1 stays in the frame.
        rows.append([study.render(scene, trajectory[k]) for k in shown])
    return {
        "title": "damping: " + " / ".join(f"{d:g}" for d in s.damping_values) + " % per substep",
        "note": "the same fall seen at several frames (90 per second): heavy damping slows the motion itself",
        "panels": rows,
        "column_labels": [f"frame {k}" for k in shown],
        "row_labels": [f"{name}, damping {d:g}" for name, d in cases],
    }


def _springs_sheet(study: _Study, plan: bool) -> dict | None:
    from ..model import grid_positions
    from .render import Camera

    if plan:
        return None  # the initial grid needs no simulation
    scene = study.scene("pinned2")
    rest = grid_positions(scene)
    # Close on the pinned corner of the flat cloth (at y = 1), at an angle, so springs are a few pixels apart.
    w, h = scene.cloth.width, scene.cloth.height
    camera = Camera(eye=(0.42 * w, 1.0 + 0.32 * max(w, h), 0.52 * h), target=(0.16 * w, 1.0, 0.14 * h))
    kinds = (("structural",), ("shearing",), ("bending",), ("structural", "shearing", "bending"))
    panels = [[study.render(scene, rest, "wireframe", camera=camera, springs=k) for k in kinds]]
    return {
        "title": "springs by type (CS184 Part 1)",
        "note": "the initial pinned2 grid near the corner (0, 0): structural white, shearing orange, bending blue",
        "panels": panels,
        "column_labels": ["structural", "shearing", "bending", "all"],
    }


def _phong_terms_sheet(study: _Study, plan: bool) -> dict | None:
    s = study.settings
    if plan:
        study.plan("sphere", s.frames)
        return None
    scene = study.scene("sphere")
    final = study.trajectory("sphere", s.frames)[-1]
    camera = _close_camera(scene)
    terms = ("ambient", "diffuse", "specular", "ambient,diffuse,specular")
    return {
        "title": "Blinn-Phong terms (CS184 Part 5)",
        "note": "ka = 1, kd = 1, ks = 0.95, p = 128, ambient 0.1, light (3, 3, 3) at (0.5, 2, 2) with 1 / r^2",
        "panels": [[study.render(scene, final, "phong", camera=camera, terms=t) for t in terms]],
        "column_labels": ["ambient", "diffuse", "specular", "all three"],
    }


def _bump_displacement_sheet(study: _Study, plan: bool) -> dict | None:
    s = study.settings
    if plan:
        study.plan("sphere", s.frames)
        return None
    scene = study.scene("sphere")
    final = study.trajectory("sphere", s.frames)[-1]
    camera = _close_camera(scene)
    rows = []
    for resolution in s.sphere_resolutions:
        row = []
        for draw_cloth in (False, True):
            for shader in ("bump", "displacement"):
                row.append(
                    study.render(
                        scene,
                        final,
                        shader,
                        camera=camera if draw_cloth else _sphere_camera(scene),
                        sphere_resolution=resolution,
                        draw_cloth=draw_cloth,
                        height_scale=s.height_scale,
                    )
                )
        rows.append(row)
    return {
        "title": "bump vs displacement mapping",
        "note": f"height scale {s.height_scale:g}; bump keeps the silhouette, displacement moves the vertices",
        "panels": rows,
        "column_labels": ["bump, sphere", "displacement, sphere", "bump, with cloth", "displacement, with cloth"],
        "row_labels": [f"sphere {lat} x {lon}" for lat, lon in s.sphere_resolutions],
    }


def _mirror_toon_sheet(study: _Study, plan: bool) -> dict | None:
    s = study.settings
    if plan:
        study.plan("pinned2", s.frames)
        study.plan("sphere", s.frames)
        return None
    pinned = study.scene("pinned2")
    pinned_final = study.trajectory("pinned2", s.frames)[-1]
    sphere = study.scene("sphere")
    sphere_final = study.trajectory("sphere", s.frames)[-1]
    close = _close_camera(sphere)
    rows = []
    for shader in ("mirror", "toon"):
        rows.append(
            [
                study.render(pinned, pinned_final, shader),
                study.render(sphere, sphere_final, shader, camera=close),
                study.render(sphere, sphere_final, shader, camera=_sphere_camera(sphere), draw_cloth=False),
            ]
        )
    return {
        "title": "mirror and toon",
        "note": "mirror: the reflected view ray samples a procedural sky cubemap; toon: 3 bands, hard highlight, rim",
        "panels": rows,
        "column_labels": ["pinned2", "cloth on sphere", "sphere"],
        "row_labels": ["mirror", "toon"],
    }


def _self_collision_sheet(study: _Study, plan: bool) -> dict | None:
    from .render import Camera

    s = study.settings
    frames = max(s.self_collision_frames)
    if plan:
        study.plan("selfCollision", frames)
        return None
    scene = study.scene("selfCollision")
    trajectory = study.trajectory("selfCollision", frames)
    # From above and in front: the folds lie on the ground, edge-on in CS184's level view.
    camera = Camera(eye=(0.5, 1.4, 1.9), target=(0.5, 0.15, 0.1))
    labels = ("early", "mid", "rest")
    return {
        "title": "self-collision (selfCollision.json)",
        "note": f"frames {', '.join(str(k) for k in s.self_collision_frames)} at 90 per second",
        "panels": [[study.render(scene, trajectory[k], camera=camera) for k in s.self_collision_frames]],
        "column_labels": [f"{label}, frame {k}" for label, k in zip(labels, s.self_collision_frames, strict=True)],
    }


_SHEET_BUILDERS: dict[str, Callable[..., dict | None]] = {
    "ks": _ks_sheet,
    "density": _density_sheet,
    "damping": _damping_sheet,
    "springs": _springs_sheet,
    "phong_terms": _phong_terms_sheet,
    "bump_displacement": _bump_displacement_sheet,
    "mirror_toon": _mirror_toon_sheet,
    "self_collision": _self_collision_sheet,
}
