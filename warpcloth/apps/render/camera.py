"""A pinhole camera and CS184's default framing of a scene."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ...scene import MeshCloth, Scene
from .errors import RenderInputError, finite_points

__all__ = ["Camera", "default_camera", "fit_camera", "framing_camera", "parse_camera"]

FOV_Y_DEGREES = 35.0  # CS184's vertical field of view


@dataclass(frozen=True)
class Camera:
    """A perspective camera looking from ``eye`` at ``target``.

    Attributes:
        eye: world position, scene units.
        target: world point at the centre of the image, scene units.
        up: world direction that appears upwards.
        fov_y: vertical field of view, degrees, in (0, 180).
        near, far: clipping distances, scene units, ``0 < near < far``.

    Raises:
        RenderInputError: (option ``"camera"``) a value is not finite, the eye is at the target, ``up`` is zero or
            along the view direction, or the field of view or the clipping distances are out of range. Each would
            give a NaN or degenerate view or projection, and so a blank image rather than an error.
    """

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y: float = FOV_Y_DEGREES
    near: float = 0.01
    far: float = 100.0

    def __post_init__(self) -> None:
        eye, target, up = _vector(self.eye, "eye"), _vector(self.target, "target"), _vector(self.up, "up")
        _check_direction(eye, target, up)
        fov = _number(self.fov_y, "field of view fov_y")
        if not 0.0 < fov < 180.0:
            raise RenderInputError(
                "camera", f"field of view fov_y is {fov:g} degrees; accepted: between 0 and 180 degrees, exclusive"
            )
        near, far = _number(self.near, "near distance"), _number(self.far, "far distance")
        if not 0.0 < near < far:
            raise RenderInputError(
                "camera", f"clipping distances near {near:g}, far {far:g}; accepted: 0 < near < far (scene units)"
            )

    def view_matrix(self) -> np.ndarray:
        """(4, 4) world-to-camera matrix (camera looks along -z), for column vectors."""
        eye = np.asarray(self.eye, dtype=np.float64)
        forward = np.asarray(self.target, dtype=np.float64) - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, self.up)  # not zero: __post_init__ refuses an up along the view
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        view = np.eye(4)
        view[0, :3], view[1, :3], view[2, :3] = right, up, -forward
        view[:3, 3] = -view[:3, :3] @ eye
        return view

    def projection_matrix(self, aspect: float) -> np.ndarray:
        """(4, 4) OpenGL perspective matrix for a width / height ``aspect``."""
        f = 1.0 / math.tan(math.radians(self.fov_y) / 2.0)
        n, far = self.near, self.far
        proj = np.zeros((4, 4))
        proj[0, 0], proj[1, 1] = f / aspect, f
        proj[2, 2], proj[2, 3] = (far + n) / (n - far), 2.0 * far * n / (n - far)
        proj[3, 2] = -1.0
        return proj

    def view_projection(self, aspect: float) -> np.ndarray:
        return self.projection_matrix(aspect) @ self.view_matrix()

    def project(self, points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Pixel coordinates ``(column, row)`` of world ``points`` (..., 3), row 0 at the top of the image."""
        width, height = size
        p = np.asarray(points, dtype=np.float64)
        clip = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], -1) @ self.view_projection(width / height).T
        ndc = clip[..., :2] / clip[..., 3:4]
        return np.stack([(ndc[..., 0] + 1.0) * 0.5 * width, (1.0 - ndc[..., 1]) * 0.5 * height], -1)


# Below this sine of the angle between up and the view direction, the image's roll is decided by rounding.
_MIN_UP_SINE = 1e-6


def _check_direction(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> None:
    """Refuses an eye at its target, a zero up and an up along the view: none of them orients the image."""
    view = target - eye
    distance = float(np.linalg.norm(view))
    # Relative to the coordinates' size: points closer than their float64 rounding are one point.
    if distance <= 1e-9 * max(1.0, float(np.abs(eye).max())):
        raise RenderInputError(
            "camera", f"eye {_text(eye)} is at its target {_text(target)}; accepted: an eye away from the target"
        )
    up_length = float(np.linalg.norm(up))
    if up_length == 0.0:
        raise RenderInputError("camera", "up is (0, 0, 0); accepted: a non-zero direction")
    if np.linalg.norm(np.cross(view / distance, up / up_length)) < _MIN_UP_SINE:
        raise RenderInputError(
            "camera",
            f"up {_text(up)} is parallel to the view direction {_text(view / distance)} from the eye to the target; "
            "accepted: an up direction not along the view",
        )


def _number(value: float, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError) as e:
        raise RenderInputError("camera", f"{name} must be a number, got {value!r}") from e
    if not math.isfinite(number):
        raise RenderInputError("camera", f"{name} is {number}; accepted: a finite number")
    return number


def _vector(value: tuple[float, float, float], name: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise RenderInputError("camera", f"{name} must be three numbers, got {value!r}") from e
    if v.shape != (3,):
        raise RenderInputError("camera", f"{name} must be three numbers, got {value!r}")
    if not np.isfinite(v).all():
        raise RenderInputError("camera", f"{name} {_text(v)} is not finite; accepted: three finite numbers")
    return v


def _text(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ")"


def default_camera(scene: Scene | None = None, positions: np.ndarray | None = None) -> Camera:
    """CS184's initial view: from +z towards the cloth, at twice 0.9 times its larger side.

    As ``ClothSimulator::init``, the target is the mean of the cloth's points with its height halved, so a hanging
    cloth and the colliders under it are in view. The cloth's initial layout is used when a scene is given (the
    view stays put along a sequence; a mesh cloth's larger side is the largest side of its rest shape's bounding
    box); otherwise the given positions.

    Args:
        scene: the scene, or None when only positions are known (then ``positions`` is required).
        positions: (N, 3) positions used without a scene.
    """
    if scene is not None and isinstance(scene.cloth, MeshCloth):
        reference = np.asarray(scene.cloth.geometry.points, dtype=np.float64)
        size = float(np.ptp(reference, axis=0).max()) or 1.0  # the mesh's larger side, as the grid's below
    elif scene is not None:
        from ...model import grid_positions

        reference = grid_positions(scene)
        size = max(scene.cloth.width, scene.cloth.height)
    elif positions is not None:
        reference = finite_points(positions).reshape(-1, 3)
        size = float(np.ptp(reference, axis=0).max()) or 1.0
    else:
        raise ValueError("default_camera needs a scene or positions")
    mean = reference.mean(axis=0)
    target = (float(mean[0]), float(mean[1]) / 2.0, float(mean[2]))
    distance = 2.0 * 0.9 * size
    return Camera(eye=(target[0], target[1], target[2] + distance), target=target)


def framing_camera(scene: Scene, positions: np.ndarray, elevation_deg: float = 20.0, margin: float = 1.1) -> Camera:
    """A view from CS184's side (+z), raised by ``elevation_deg``, that fits the cloth and the colliders in the frame.

    CS184's initial view (:func:`default_camera`) aims at the cloth's initial layout, so a cloth draped below
    it leaves the frame; this one aims at the bounding sphere of what is there now and backs off until that
    sphere fits the vertical field of view with ``margin`` to spare.

    Args:
        scene: the scene (its sphere and mesh colliders, if any, are framed too, a moving collider over all its
            frames so that a sequence keeps one view; the plane is unbounded and is not).
        positions: (N, 3) cloth positions, or (F, N, 3) to frame a whole sequence with one view.
    """
    points = finite_points(positions).reshape(-1, 3)
    lo, hi = points.min(axis=0), points.max(axis=0)
    if scene.sphere is not None:
        o, r = np.asarray(scene.sphere.origin), scene.sphere.radius
        lo, hi = np.minimum(lo, o - r), np.maximum(hi, o + r)
    if scene.meshes:
        from ...mesh_colliders import collider_geometry

        for collider in scene.meshes:
            frames = collider_geometry(collider).frames
            lo, hi = np.minimum(lo, frames.min(axis=(0, 1))), np.maximum(hi, frames.max(axis=(0, 1)))
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
    fov = FOV_Y_DEGREES
    distance = margin * radius / np.sin(np.radians(fov) / 2.0)
    up = np.radians(elevation_deg)
    eye = centre + distance * np.array([0.0, np.sin(up), np.cos(up)])
    return Camera(eye=tuple(float(v) for v in eye), target=tuple(float(v) for v in centre))


def fit_camera(
    points: np.ndarray,
    spheres: tuple[tuple[tuple[float, float, float], float], ...] = (),
    aspect: float = 4.0 / 3.0,
    elevation_deg: float = 20.0,
    margin: float = 1.08,
) -> Camera:
    """The nearest view from CS184's side (+z), raised by ``elevation_deg``, with all points and spheres in the frame.

    Unlike :func:`framing_camera`, which fits a bounding sphere to any landscape image, this knows the image's
    aspect and fits what is there exactly: it aims at the centre of their bounding box and backs off along the view
    direction until every point, and every sphere whole, lies inside the view frustum narrowed by ``margin``. So
    panels that must compare in scale share one camera fitted to all of them.

    Args:
        points: (..., 3) positions, scene units.
        spheres: ``(origin, radius)`` of each sphere, scene units.
        aspect: width / height of the image.
        elevation_deg: angle of the view above the horizontal, degrees.
        margin: how many times the fitted extent the frame spans (1 touches the border).
    """
    points = finite_points(points, "points").reshape(-1, 3)
    origins = np.asarray([origin for origin, _ in spheres], dtype=np.float64).reshape(-1, 3)
    centres = np.concatenate([points, origins])
    radii = np.concatenate([np.zeros(len(points)), [float(r) for _, r in spheres]])
    if len(centres) == 0:
        raise ValueError("fit_camera needs at least one point or sphere")
    target = 0.5 * ((centres - radii[:, None]).min(axis=0) + (centres + radii[:, None]).max(axis=0))
    up = np.radians(elevation_deg)
    back = np.array([0.0, np.sin(up), np.cos(up)])  # from the target towards the eye
    # The camera's own axes, as Camera.view_matrix builds them for this view.
    right, camera_up = np.array([1.0, 0.0, 0.0]), np.array([0.0, np.cos(up), -np.sin(up)])
    q = centres - target
    x, y, z = np.abs(q @ right), np.abs(q @ camera_up), q @ back
    ty = np.tan(np.radians(FOV_Y_DEGREES) / 2.0) / margin
    tx = ty * aspect
    # A sphere is inside the frustum when its centre lies at least its radius inside each side plane through the
    # eye; a point is a sphere of radius 0. Each bounds the distance from the target to the eye from below.
    across = (x + radii * np.sqrt(1.0 + tx * tx)) / tx + z
    upwards = (y + radii * np.sqrt(1.0 + ty * ty)) / ty + z
    in_front = z + radii + 2.0 * Camera.near
    distance = float(np.max([across, upwards, in_front]))
    eye = target + distance * back
    return Camera(eye=tuple(float(v) for v in eye), target=tuple(float(v) for v in target))


def parse_camera(text: str, base: Camera) -> Camera:
    """A camera from ``"EX,EY,EZ"``, ``"EX,EY,EZ,TX,TY,TZ"`` or ``"EX,EY,EZ,TX,TY,TZ,FOV"``.

    Missing parts keep ``base``'s values (its target, its field of view).

    Raises:
        RenderInputError: (option ``"--camera"``) the text is not 3, 6 or 7 comma-separated numbers, or they make
            no camera (see :class:`Camera`); the message quotes the text.
    """
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (3, 6, 7):
        raise RenderInputError("--camera", f"{text!r} is not EX,EY,EZ[,TX,TY,TZ[,FOV_DEGREES]] (3, 6 or 7 numbers)")
    changes: dict = {"eye": tuple(values[:3])}
    if len(values) >= 6:
        changes["target"] = tuple(values[3:6])
    if len(values) == 7:
        changes["fov_y"] = values[6]
    # One replace, so a valid camera is never refused half-built (a new eye checked against the old target).
    try:
        return replace(base, **changes)
    except RenderInputError as e:
        raise RenderInputError("--camera", f"{text!r}: {e.problem}") from e
