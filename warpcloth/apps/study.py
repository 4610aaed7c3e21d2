"""``warpcloth study``: the comparison images of the CS184 writeup, each a labelled contact sheet PNG.

Every sheet is simulated from the shipped scenes (``pinned2``, ``sphere``, ``selfCollision``) with one parameter
changed at a time, then rendered headlessly. Simulations shared by several sheets run once. The panels of a row are
seen through one camera, so that sizes compare along it: either a deliberate view of the row's subject or one fitted
to the union of everything the row shows.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from importlib.resources import files
from typing import Any

import numpy as np

from ..scene import Scene, load_scene
from .render.camera import Camera, fit_camera

__all__ = [
    "SHEETS",
    "Panel",
    "Row",
    "Sheet",
    "StudySettings",
    "lay_out_study",
    "render_sheet",
    "row_camera",
    "run_study",
]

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


@dataclass(frozen=True)
class Panel:
    """One image of a sheet, drawn through its row's camera.

    Attributes:
        scene: the scene drawn (its cloth grid and colliders).
        positions: (N, 3) cloth positions, scene units.
        shader: one of :data:`~warpcloth.apps.render.SHADERS`.
        options: fields of :class:`~warpcloth.apps.render.RenderOptions`.
    """

    scene: Scene
    positions: np.ndarray
    shader: str = "phong"
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Row:
    """Panels side by side, all seen through one camera.

    Attributes:
        label: the text left of the row ("" for none).
        camera: the view of every panel of the row.
        panels: the panels, left to right.
    """

    label: str
    camera: Camera
    panels: tuple[Panel, ...]


@dataclass(frozen=True)
class Sheet:
    """A contact sheet laid out but not rendered.

    Attributes:
        title: the heading.
        note: a smaller line under it.
        column_labels: one header per column.
        rows: the rows, top to bottom.
    """

    title: str
    note: str
    column_labels: tuple[str, ...]
    rows: tuple[Row, ...]


def row_camera(panels: Sequence[Panel], aspect: float) -> Camera:
    """One camera for a row: :func:`~warpcloth.apps.render.camera.fit_camera` of the union of what its panels show.

    That is every panel's cloth (unless it is not drawn) and sphere (unless colliders are off); the plane is unbounded
    and is not fitted.

    Args:
        panels: the row's panels.
        aspect: width / height of a panel.
    """
    points = [p.positions for p in panels if p.options.get("draw_cloth", True)]
    spheres = {
        (tuple(p.scene.sphere.origin), p.scene.sphere.radius)
        for p in panels
        if p.scene.sphere is not None and p.options.get("colliders", True)
    }
    return fit_camera(np.concatenate(points) if points else np.zeros((0, 3)), tuple(sorted(spheres)), aspect=aspect)


def lay_out_study(
    sheets: Sequence[str] | None = None,
    settings: StudySettings | None = None,
    progress: ProgressFactory | None = None,
    **changes: Any,
) -> dict[str, Sheet]:
    """Simulates what the sheets show and lays them out, with each row's camera, without rendering.

    Args:
        sheets: names from :data:`SHEETS`; all by default.
        settings: what to simulate and render; :class:`StudySettings` defaults (CS184's) otherwise.
        progress: factory of per-simulation progress callbacks (see :data:`ProgressFactory`).
        **changes: fields of :class:`StudySettings` replacing those of ``settings``.

    Returns:
        The sheets by name, in the order of ``sheets``.

    Raises:
        ValueError: an unknown sheet name.
    """
    settings = replace(settings or StudySettings(), **changes)
    sheets = list(SHEETS if sheets is None else sheets)
    unknown = [s for s in sheets if s not in SHEETS]
    if unknown:
        raise ValueError(f"unknown study sheets {unknown} (expected some of: {', '.join(SHEETS)})")
    study = _Study(settings, progress)
    # Ask every sheet for its simulations first, so the progress labels can count them.
    for name in sheets:
        _SHEET_BUILDERS[name](study, plan=True)
    return {name: _SHEET_BUILDERS[name](study, plan=False) for name in sheets}


def render_sheet(sheet: Sheet, size: tuple[int, int]) -> np.ndarray:
    """Renders every panel of ``sheet`` through its row's camera, ``size`` (width, height) pixels each.

    Returns:
        (H, W, 3) uint8 image of the labelled contact sheet.
    """
    from .render import render_frame
    from .render.sheet import contact_sheet

    images = [
        [render_frame(p.scene, p.positions, p.shader, size=size, camera=row.camera, **p.options) for p in row.panels]
        for row in sheet.rows
    ]
    labels = [row.label for row in sheet.rows]
    return contact_sheet(sheet.title, images, sheet.column_labels, labels if any(labels) else (), note=sheet.note)


def run_study(
    out_dir: str | os.PathLike,
    sheets: Sequence[str] | None = None,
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

    settings = replace(settings or StudySettings(), **changes)
    laid_out = lay_out_study(sheets, settings, progress)
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for name, sheet in laid_out.items():
        path = os.path.join(os.fspath(out_dir), f"{name}.png")
        save_png(path, render_sheet(sheet, settings.size))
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
            self._done[key] = _rollout(sim, self._planned[key], callback)
        return self._done[key][: frames + 1]

    def fitted_camera(self, panels: Sequence[Panel]) -> Camera:
        """The camera fitted to everything ``panels`` show, at the study's panel size."""
        width, height = self.settings.size
        return row_camera(panels, width / height)

    def row(self, label: str, panels: Sequence[Panel], camera: Camera | None = None) -> Row:
        """A row seen through ``camera``, or by default through one fitted to all its panels."""
        return Row(label, camera if camera is not None else self.fitted_camera(panels), tuple(panels))

    def _key(self, name: str, cloth: dict) -> tuple:
        # A value equal to the scene's own is no change: ks = 5000 on pinned2 is the shipped run.
        base = self.scene(name).cloth
        return (name, tuple(sorted((k, v) for k, v in cloth.items() if getattr(base, k) != v)))


def _rollout(sim, frames: int, progress: Callable[[int, int], None] | None) -> np.ndarray:
    """``sim.rollout(frames)``, frame by frame as ``warpcloth simulate`` goes: a far-beyond-usual run (a study of
    very many frames) says on stderr what it will cost before it goes on."""
    from .cli import simulate_rest

    progress = progress or (lambda done, total: None)
    first = sim.rollout(min(frames, 1))
    if frames < 1:
        return first
    progress(1, frames)
    return np.concatenate([first, simulate_rest(sim, frames, progress)])


def _close_camera(scene: Scene) -> Camera:
    """A nearer view than CS184's of the sphere and the cloth draped on it, slightly from above."""
    ox, oy, oz = scene.sphere.origin
    r = scene.sphere.radius
    return Camera(eye=(ox, oy + 2.0 * r, oz + 6.5 * r), target=(ox, oy - 0.4 * r, oz))


def _sphere_camera(scene: Scene) -> Camera:
    """Close on the bare sphere, so its silhouette shows the tessellation."""
    ox, oy, oz = scene.sphere.origin
    r = scene.sphere.radius
    return Camera(eye=(ox, oy + 1.2 * r, oz + 4.2 * r), target=(ox, oy, oz))


def _parameter_sheet(study: _Study, plan: bool, parameter: str, values: tuple, unit: str) -> Sheet | None:
    s = study.settings
    scenes = ("pinned2", "sphere")
    if plan:
        for name in scenes:
            for value in values:
                study.plan(name, s.frames, **{parameter: value})
        return None
    rows = []
    for name in scenes:
        panels = [
            Panel(study.scene(name, **{parameter: v}), study.trajectory(name, s.frames, **{parameter: v})[-1])
            for v in values
        ]
        rows.append(study.row(name, panels))
    return Sheet(
        title=f"{parameter}: " + " / ".join(f"{v:g}" for v in values) + f" {unit}",
        note=f"rest state at frame {s.frames}; all other parameters as in the CS184 scenes; one camera a row",
        column_labels=tuple(f"{parameter} = {v:g}" for v in values),
        rows=tuple(rows),
    )


def _ks_sheet(study: _Study, plan: bool) -> Sheet | None:
    return _parameter_sheet(study, plan, "ks", study.settings.ks_values, "N/m")


def _density_sheet(study: _Study, plan: bool) -> Sheet | None:
    return _parameter_sheet(study, plan, "density", study.settings.density_values, "kg/m^2")


def _damping_sheet(study: _Study, plan: bool) -> Sheet | None:
    s = study.settings
    shown = s.damping_frames or (s.frames // 16, s.frames // 8, s.frames // 4, s.frames)
    frames = max(shown)
    scenes = ("pinned2", "sphere")
    if plan:
        for name in scenes:
            for d in s.damping_values:
                study.plan(name, frames, damping=d)
        return None
    rows = []
    for name in scenes:
        by_damping = {}
        for d in s.damping_values:
            scene, trajectory = study.scene(name, damping=d), study.trajectory(name, frames, damping=d)
            by_damping[d] = [Panel(scene, trajectory[k]) for k in shown]
        # One camera for a scene's rows: the fall is framed whole and the dampings compare down a column too.
        camera = study.fitted_camera([p for panels in by_damping.values() for p in panels])
        rows += [study.row(f"{name}, damping {d:g}", panels, camera) for d, panels in by_damping.items()]
    return Sheet(
        title="damping: " + " / ".join(f"{d:g}" for d in s.damping_values) + " % per substep",
        note="the same fall seen at several frames (90 per second): heavy damping slows the motion itself",
        column_labels=tuple(f"frame {k}" for k in shown),
        rows=tuple(rows),
    )


def _springs_sheet(study: _Study, plan: bool) -> Sheet | None:
    from ..model import grid_positions

    if plan:
        return None  # the initial grid needs no simulation
    scene = study.scene("pinned2")
    rest = grid_positions(scene)
    # Close on the pinned corner of the flat cloth (at y = 1), at an angle, so springs are a few pixels apart.
    w, h = scene.cloth.width, scene.cloth.height
    camera = Camera(eye=(0.42 * w, 1.0 + 0.32 * max(w, h), 0.52 * h), target=(0.16 * w, 1.0, 0.14 * h))
    kinds = (("structural",), ("shearing",), ("bending",), ("structural", "shearing", "bending"))
    return Sheet(
        title="springs by type (CS184 Part 1)",
        note="the initial pinned2 grid near the corner (0, 0): structural white, shearing orange, bending blue "
        "(drawn wider, under the structural springs it lies on)",
        column_labels=("structural", "shearing", "bending", "all"),
        rows=(study.row("", [Panel(scene, rest, "wireframe", {"springs": k}) for k in kinds], camera),),
    )


def _phong_terms_sheet(study: _Study, plan: bool) -> Sheet | None:
    s = study.settings
    if plan:
        study.plan("sphere", s.frames)
        return None
    scene = study.scene("sphere")
    final = study.trajectory("sphere", s.frames)[-1]
    terms = ("ambient", "diffuse", "specular", "ambient,diffuse,specular")
    return Sheet(
        title="Blinn-Phong terms (CS184 Part 5)",
        note="ka = 1, kd = 1, ks = 0.95, p = 128, ambient 0.1, light (3, 3, 3) at (0.5, 2, 2) with 1 / r^2",
        column_labels=("ambient", "diffuse", "specular", "all three"),
        rows=(study.row("", [Panel(scene, final, "phong", {"terms": t}) for t in terms], _close_camera(scene)),),
    )


def _bump_displacement_sheet(study: _Study, plan: bool) -> Sheet | None:
    s = study.settings
    if plan:
        study.plan("sphere", s.frames)
        return None
    scene = study.scene("sphere")
    final = study.trajectory("sphere", s.frames)[-1]
    rows = []
    # Bump and displacement side by side through one camera, so the silhouettes compare.
    for lat, lon in s.sphere_resolutions:
        for draw_cloth, camera, what in ((False, _sphere_camera(scene), ""), (True, _close_camera(scene), ", cloth")):
            options = {"sphere_resolution": (lat, lon), "draw_cloth": draw_cloth, "height_scale": s.height_scale}
            panels = [Panel(scene, final, shader, options) for shader in ("bump", "displacement")]
            rows.append(study.row(f"sphere {lat} x {lon}{what}", panels, camera))
    return Sheet(
        title="bump vs displacement mapping",
        note=f"height scale {s.height_scale:g}; bump keeps the silhouette, displacement moves the vertices",
        column_labels=("bump", "displacement"),
        rows=tuple(rows),
    )


def _mirror_toon_sheet(study: _Study, plan: bool) -> Sheet | None:
    s = study.settings
    if plan:
        study.plan("pinned2", s.frames)
        study.plan("sphere", s.frames)
        return None
    pinned = study.scene("pinned2")
    pinned_final = study.trajectory("pinned2", s.frames)[-1]
    sphere = study.scene("sphere")
    sphere_final = study.trajectory("sphere", s.frames)[-1]
    shaders = ("mirror", "toon")
    return Sheet(
        title="mirror and toon",
        note="mirror: the reflected view ray samples a procedural sky cubemap; toon: 3 bands, hard highlight, rim",
        column_labels=shaders,
        rows=(
            study.row("pinned2", [Panel(pinned, pinned_final, shader) for shader in shaders]),
            study.row("cloth on sphere", [Panel(sphere, sphere_final, sh) for sh in shaders], _close_camera(sphere)),
            study.row(
                "sphere",
                [Panel(sphere, sphere_final, shader, {"draw_cloth": False}) for shader in shaders],
                _sphere_camera(sphere),
            ),
        ),
    )


def _self_collision_sheet(study: _Study, plan: bool) -> Sheet | None:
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
    return Sheet(
        title="self-collision (selfCollision.json)",
        note=f"frames {', '.join(str(k) for k in s.self_collision_frames)} at 90 per second",
        column_labels=tuple(f"{label}, frame {k}" for label, k in zip(labels, s.self_collision_frames, strict=True)),
        rows=(study.row("", [Panel(scene, trajectory[k]) for k in s.self_collision_frames], camera),),
    )


_SHEET_BUILDERS: dict[str, Callable[..., Sheet | None]] = {
    "ks": _ks_sheet,
    "density": _density_sheet,
    "damping": _damping_sheet,
    "springs": _springs_sheet,
    "phong_terms": _phong_terms_sheet,
    "bump_displacement": _bump_displacement_sheet,
    "mirror_toon": _mirror_toon_sheet,
    "self_collision": _self_collision_sheet,
}
