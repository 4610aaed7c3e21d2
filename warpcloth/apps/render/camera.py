"""A pinhole camera and CS184's default framing of a scene."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ...scene import Scene

__all__ = ["Camera", "default_camera", "fit_camera", "framing_camera", "parse_camera"]

FOV_Y_DEGREES = 35.0  # CS184's vertical field of view


@dataclass(frozen=True)
class Camera:
    """A perspective camera looking from ``eye`` at ``target``.

    Attributes:
        eye: world position, scene units.
        target: world point at the centre of the image, scene units.
        up: world direction that appears upwards.
        fov_y: vertical field of view, degrees.
        near, far: clipping distances, scene units.
    """

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y: float = FOV_Y_DEGREES
    near: float = 0.01
    far: float = 100.0

    def view_matrix(self) -> np.ndarray:
        """(4, 4) world-to-camera matrix (camera looks along -z), for column vectors."""
        eye = np.asarray(self.eye, dtype=np.float64)
        forward = np.asarray(self.target, dtype=np.float64) - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        if np.linalg.norm(right) < 1e-9:  # looking along up: any perpendicular will do
            right = np.cross(forward, [0.0, 0.0, 1.0])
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


def default_camera(scene: Scene | None = None, positions: np.ndarray | None = None) -> Camera:
    """CS184's initial view: from +z towards the cloth, at twice 0.9 times its larger side.

    As ``ClothSimulator::init``, the target is the mean of the cloth's points with its height halved, so a hanging
    cloth and the colliders under it are in view. The cloth's initial layout is used when a scene is given (the
    view stays put along a sequence); otherwise the given positions.

    Args:
        scene: the scene, or None when only positions are known (then ``positions`` is required).
        positions: (N, 3) positions used without a scene.
    """
    if scene is not None:
        from ...model import grid_positions

        reference = grid_positions(scene)
        size = max(scene.cloth.width, scene.cloth.height)
    elif positions is not None:
        reference = np.asarray(positions, dtype=np.float64)
        size = float(np.ptp(reference, axis=0).max()) or 1.0
    else:
        raise ValueError("default_camera needs a scene or positions")
    mean = reference.mean(axis=0)
    target = (float(mean[0]), float(mean[1]) / 2.0, float(mean[2]))
    distance = 2.0 * 0.9 * size
    return Camera(eye=(target[0], target[1], target[2] + distance), target=target)


def framing_camera(scene: Scene, positions: np.ndarray, elevation_deg: float = 20.0, margin: float = 1.1) -> Camera:
    """A view from CS184's side (+z), raised by ``elevation_deg``, that fits the cloth and the sphere in the frame.

    CS184's initial view (:func:`default_camera`) aims at the cloth's initial layout, so a cloth draped below
    it leaves the frame; this one aims at the bounding sphere of what is there now and backs off until that
    sphere fits the vertical field of view with ``margin`` to spare.

    Args:
        scene: the scene (its sphere, if any, is framed too; the plane is unbounded and is not).
        positions: (N, 3) cloth positions, or (F, N, 3) to frame a whole sequence with one view.
    """
    points = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    lo, hi = points.min(axis=0), points.max(axis=0)
    if scene.sphere is not None:
        o, r = np.asarray(scene.sphere.origin), scene.sphere.radius
        lo, hi = np.minimum(lo, o - r), np.maximum(hi, o + r)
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
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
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
        ValueError: the text is not 3, 6 or 7 comma-separated numbers.
    """
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (3, 6, 7):
        raise ValueError(f"camera must be EX,EY,EZ[,TX,TY,TZ[,FOV_DEGREES]], got {text!r}")
    camera = replace(base, eye=tuple(values[:3]))
    if len(values) >= 6:
        camera = replace(camera, target=tuple(values[3:6]))
    if len(values) == 7:
        camera = replace(camera, fov_y=values[6])
    return camera
