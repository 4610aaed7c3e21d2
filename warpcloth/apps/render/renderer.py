"""Rendering one frame of a cloth scene to an RGB image, headlessly."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...scene import MeshCloth, Scene
from . import textures
from .camera import Camera, framing_camera
from .context import check_image_size, gl_limits
from .errors import RenderInputError, finite_points
from .meshes import (
    SPHERE_DRAW_SCALE,
    Mesh,
    check_drawable,
    cloth_mesh,
    collider_surface,
    mesh_cloth_surface,
    mesh_spring_pairs,
    plane_quad,
    spring_pairs,
    uv_sphere,
)
from .programs import MATERIALS, FrameUniforms, Material, WireframeProgram

__all__ = ["SHADERS", "SPRING_COLORS", "SPRING_STYLES", "TERMS", "RenderOptions", "render_frame", "save_png"]

SHADERS = (*MATERIALS, "wireframe")
TERMS = ("ambient", "diffuse", "specular")
SPRING_COLORS = {"structural": (0.95, 0.95, 0.95), "shearing": (1.0, 0.55, 0.15), "bending": (0.3, 0.65, 1.0)}
# Each bending spring lies exactly on two collinear structural ones, so at one width and depth the two would z-fight.
# The bending springs are drawn as a band three pixels wide and the others one pixel wide slightly in front of it: a
# grid line shows a structural core with a bending border on either side, the same on any driver. Each type is
# (width in pixels, offset of the normalised device depth). The offset, 2^-18, is 32 steps of a 24-bit depth buffer:
# far above the rounding that tells two collinear springs apart, and under a millimetre at two units from the eye,
# so a spring still hides behind the sphere or the plane.
SPRING_STYLES = {"bending": (3.0, 0.0), "shearing": (1.0, -(2.0**-18)), "structural": (1.0, -(2.0**-18))}
# A mesh collider is drawn this fraction of the cloth's median rest edge length inside itself, so that the cloth's
# flat triangles resting on it do not show it through (warpcloth/apps/render/meshes.py collider_surface), and at
# most this fraction of its own bounding box's diagonal, so that a coarse cloth does not shrink a small collider.
MESH_DRAW_INSET = 0.3
MESH_DRAW_INSET_CAP = 0.01


@dataclass(frozen=True)
class RenderOptions:
    """Everything about a rendering besides the scene, the positions, the shader, the size and the camera.

    Attributes:
        terms: Blinn-Phong terms drawn (``"ambient"``, ``"diffuse"``, ``"specular"``), a name or several.
        texture: image of the texture shader: a file path or an (H, W, 3) uint8 array; default a checker.
        height_map: heights of bump and displacement: a file path (grey levels), or an (H, W) array in [0, 1] or
            uint8; default tileable noise.
        environment: cubemap of the mirror shader, (6, S, S, 3) uint8 faces +X, -X, +Y, -Y, +Z, -Z; default a
            gradient sky.
        sphere_resolution: (latitudes, longitudes) of the drawn sphere; displacement needs many to show.
        height_scale: scene units of displacement per unit of height.
        normal_scale: multiplier on the bump slopes (1 shades bumps as the displaced surface would be).
        light_position, light_intensity, ambient, ka, kd, ks, p: Blinn-Phong lighting (CS184's by default).
        background: RGB clear colour in [0, 1].
        samples: multisampling samples per pixel (0 for none).
        springs: spring types of the wireframe; None shows those the scene enables.
        colliders: draw the sphere, the plane and the mesh colliders.
        draw_cloth: draw the cloth (off to study a material on the sphere alone).
        cloth_color, sphere_color, plane_color, mesh_color: albedos (``mesh_color``: the mesh colliders').
    """

    terms: str | tuple[str, ...] = TERMS
    texture: str | os.PathLike | np.ndarray | None = None
    height_map: str | os.PathLike | np.ndarray | None = None
    environment: np.ndarray | None = None
    sphere_resolution: tuple[int, int] = (40, 40)
    height_scale: float = 0.02
    normal_scale: float = 1.0
    light_position: tuple[float, float, float] = (0.5, 2.0, 2.0)
    light_intensity: tuple[float, float, float] = (3.0, 3.0, 3.0)
    ambient: tuple[float, float, float] = (0.1, 0.1, 0.1)
    ka: float = 1.0
    kd: float = 1.0
    ks: float = 0.95
    p: float = 128.0
    background: tuple[float, float, float] = (0.25, 0.25, 0.25)
    samples: int = 4
    springs: tuple[str, ...] | None = None
    colliders: bool = True
    draw_cloth: bool = True
    cloth_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sphere_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    plane_color: tuple[float, float, float] = (0.7, 0.7, 0.7)
    mesh_color: tuple[float, float, float] = (0.85, 0.85, 0.85)


def render_frame(
    scene: Scene,
    positions: np.ndarray,
    shader: str = "phong",
    size: tuple[int, int] = (800, 600),
    camera: Camera | None = None,
    frame: int = 0,
    **options: Any,
) -> np.ndarray:
    """Renders the cloth at ``positions`` with the scene's sphere, plane and mesh colliders.

    Args:
        scene: the scene (its cloth, a CS184 grid or a mesh, and its colliders).
        positions: (N, 3) cloth point positions, scene units: a grid's in index ``y * nw + x``, a mesh cloth's in
            its vertex order.
        shader: one of :data:`SHADERS`.
        size: (width, height) in pixels.
        camera: the view; default :func:`~warpcloth.apps.render.camera.framing_camera`, which fits the cloth and
            the colliders in the frame.
        frame: the frame ``positions`` are of, which poses the moving mesh colliders.
        **options: fields of :class:`RenderOptions`.

    Returns:
        (height, width, 3) uint8 image, row 0 at the top.

    Raises:
        RenderInputError: an input that cannot be drawn; its ``option`` and message name it and say what is
            accepted: ``positions`` not finite or not fitting the cloth grid; ``size`` not positive, beyond the
            OpenGL context's limits or the memory available; ``camera`` degenerate (see :class:`Camera`);
            ``texture``, ``height_map`` or ``environment`` missing, unreadable, not an image, damaged or too large.
        ValueError: unknown shader or term.
        TypeError: an unknown option.
    """
    if shader not in SHADERS:
        raise ValueError(f"unknown shader {shader!r} (expected one of: {', '.join(SHADERS)})")
    opts = RenderOptions(**options)
    positions = _cloth_positions(scene, positions)
    if camera is not None and not isinstance(camera, Camera):
        raise RenderInputError("camera", f"must be a Camera, got {type(camera).__name__}")
    camera = camera if camera is not None else framing_camera(scene, positions)
    gpu = _gpu()
    ctx = gpu.ctx
    samples = min(max(int(opts.samples), 0), gpu.limits.max_samples)
    width, height = check_image_size(size, gpu.limits, samples)
    owned: list[Any] = []  # GPU objects made for this frame, released at the end
    try:
        uniforms = FrameUniforms(
            view_projection=camera.view_projection(width / height),
            viewport=(width, height),
            cam_pos=camera.eye,
            light_position=opts.light_position,
            light_intensity=opts.light_intensity,
            ambient=opts.ambient,
            ka=opts.ka,
            kd=opts.kd,
            ks=opts.ks,
            p=opts.p,
            terms=_terms_mask(opts.terms),
            height_scale=opts.height_scale,
            normal_scale=opts.normal_scale,
            texture=gpu.texture(opts.texture, owned),
            height_map=gpu.height_map(opts.height_map, owned),
            environment=gpu.environment(opts.environment, owned),
        )
        target, resolved = _framebuffers(ctx, (width, height), samples, owned)
        target.use()
        target.clear(*opts.background, 1.0)
        _draw(gpu, scene, positions, shader, uniforms, opts, owned, frame)
        if resolved is not target:
            ctx.copy_framebuffer(resolved, target)
        pixels = np.frombuffer(resolved.read(components=3, alignment=1), dtype=np.uint8)
        # OpenGL's row 0 is the bottom of the image.
        return pixels.reshape(height, width, 3)[::-1].copy()
    finally:
        for obj in reversed(owned):
            obj.release()


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Writes an (H, W, 3) uint8 image as PNG, creating the folder if needed."""
    from PIL import Image

    from ...atomic import atomic_output

    folder = os.path.dirname(os.fspath(path))
    if folder:
        os.makedirs(folder, exist_ok=True)
    with atomic_output(path) as tmp:
        Image.fromarray(np.asarray(image, dtype=np.uint8)).save(tmp, format="PNG")


def _cloth_positions(scene: Scene, positions: np.ndarray) -> np.ndarray:
    """The cloth's points as float64 (N, 3), checked before a camera is framed on them or a mesh built."""
    c = scene.cloth
    p = finite_points(positions)
    if isinstance(c, MeshCloth):
        count, what = c.num_points, f"mesh cloth of {c.num_points} vertices"
    else:
        count, what = c.num_width_points * c.num_height_points, f"{c.num_width_points} x {c.num_height_points} cloth"
    if p.shape != (count, 3):
        raise RenderInputError("positions", f"must have shape ({count}, 3) for the scene's {what}, got shape {p.shape}")
    return p


def _draw(
    gpu: _Gpu,
    scene: Scene,
    positions: np.ndarray,
    shader: str,
    uniforms: FrameUniforms,
    opts: RenderOptions,
    owned: list,
    frame: int,
) -> None:
    import moderngl

    ctx = gpu.ctx
    ctx.enable(moderngl.DEPTH_TEST)
    ctx.disable(moderngl.CULL_FACE)  # the cloth is seen from both sides
    c = scene.cloth
    if isinstance(c, MeshCloth):
        cloth = mesh_cloth_surface(positions, c.geometry)
    else:
        cloth = cloth_mesh(positions, c.num_width_points, c.num_height_points)
    # The wireframe's colliders are solid Blinn-Phong, so the springs stand out in front of them.
    surface = gpu.material("phong" if shader == "wireframe" else shader)
    surface.use(uniforms)
    if opts.draw_cloth and shader == "wireframe":
        for kind, ends in _spring_ends(scene, positions, opts.springs).items():
            width, depth_offset = SPRING_STYLES[kind]
            gpu.wireframe().draw_springs(uniforms, ends, SPRING_COLORS[kind], width, depth_offset)
    elif opts.draw_cloth:
        _draw_mesh(surface, cloth, "positions", opts.cloth_color, owned)
    if not opts.colliders:
        return
    if scene.sphere is not None:
        s = scene.sphere
        sphere = uv_sphere(s.origin, s.radius * SPHERE_DRAW_SCALE, *opts.sphere_resolution)
        _draw_mesh(surface, sphere, "sphere", opts.sphere_color, owned)
    if scene.plane is not None:
        # Cloth resting on the plane sits a hair above it; push the plane back in depth so the cloth wins.
        ctx.polygon_offset = (1.0, 4.0)
        plane = plane_quad(scene.plane.point, scene.plane.normal)
        _draw_mesh(surface, plane, "plane", opts.plane_color, owned, curved=False)
        ctx.polygon_offset = (0.0, 0.0)
    if scene.meshes:
        from ...mesh_colliders import collider_geometry

        edge = _rest_edge_length(scene)
        for k, collider in enumerate(scene.meshes):
            geometry = collider_geometry(collider)
            size = float(np.linalg.norm(np.ptp(geometry.points_at(0), axis=0)))
            mesh = collider_surface(geometry, frame, min(MESH_DRAW_INSET * edge, MESH_DRAW_INSET_CAP * size))
            _draw_mesh(surface, mesh, f"meshes[{k}]", opts.mesh_color, owned)


def _rest_edge_length(scene: Scene) -> float:
    """The median length of the cloth's edges at rest (a grid's: its spacing), scene units."""
    c = scene.cloth
    if isinstance(c, MeshCloth):
        from ...mesh_io import edge_faces

        a, b = np.divmod(edge_faces(c.geometry)[0], c.num_points)
        return float(np.median(np.linalg.norm(c.geometry.points[a] - c.geometry.points[b], axis=1)))
    return min(c.width / max(c.num_width_points - 1, 1), c.height / max(c.num_height_points - 1, 1))


def _draw_mesh(material: Material, mesh: Mesh, option: str, color: tuple, owned: list, curved: bool = True) -> None:
    """Draws ``mesh``, refused (as ``option``) when it would draw nothing or garbage."""
    check_drawable(mesh, option)
    ctx = material.ctx
    vbo = ctx.buffer(mesh.interleaved().tobytes())
    ibo = ctx.buffer(np.ascontiguousarray(mesh.triangles, dtype=np.int32).tobytes())
    owned += [vbo, ibo]
    vao = material.vertex_array(vbo, ibo)
    owned.append(vao)
    material.draw(vao, color, curved)


def _spring_ends(scene: Scene, positions: np.ndarray, springs: Iterable[str] | None) -> dict[str, np.ndarray]:
    """(M, 2, 3) end points of each spring type drawn, in the order of :data:`SPRING_STYLES`."""
    c = scene.cloth
    if springs is None:
        enabled = {"structural": c.enable_structural, "shearing": c.enable_shearing, "bending": c.enable_bending}
        springs = [kind for kind, on in enabled.items() if on]
    springs = [springs] if isinstance(springs, str) else list(springs)
    unknown = set(springs) - set(SPRING_COLORS)
    if unknown:
        raise ValueError(f"unknown spring types {sorted(unknown)} (expected: {', '.join(SPRING_COLORS)})")
    if isinstance(c, MeshCloth):
        pairs = mesh_spring_pairs(c.geometry)
    else:
        pairs = spring_pairs(c.num_width_points, c.num_height_points)
    points = np.asarray(positions, dtype=np.float32)
    return {kind: points[pairs[kind]] for kind in SPRING_STYLES if kind in springs}


def _terms_mask(terms: str | Iterable[str]) -> tuple[float, float, float]:
    names = [t.strip() for t in terms.split(",")] if isinstance(terms, str) else list(terms)
    if names == ["all"]:
        names = list(TERMS)
    unknown = set(names) - set(TERMS)
    if unknown:
        raise ValueError(f"unknown Blinn-Phong terms {sorted(unknown)} (expected: {', '.join(TERMS)} or all)")
    return tuple(1.0 if t in names else 0.0 for t in TERMS)


def _framebuffers(ctx: Any, size: tuple[int, int], samples: int, owned: list) -> tuple[Any, Any]:
    """The framebuffer drawn into and the single-sample one read back (the same one without multisampling).

    ``samples`` is within the context's ``max_samples`` and ``size`` within its limits
    (:func:`~warpcloth.apps.render.context.check_image_size`), yet the driver may still run out of memory.
    """
    import moderngl

    def made(obj: Any) -> Any:  # owned at once, so what was made before a failure is still released
        owned.append(obj)
        return obj

    try:
        color = made(ctx.renderbuffer(size, components=4, samples=samples))
        depth = made(ctx.depth_renderbuffer(size, samples=samples))
        target = made(ctx.framebuffer(color_attachments=[color], depth_attachment=depth))
        if samples == 0:
            return target, target
        resolved_color = made(ctx.renderbuffer(size, components=4))
        return target, made(ctx.framebuffer(color_attachments=[resolved_color]))
    except (moderngl.Error, MemoryError) as e:
        raise RenderInputError(
            "size",
            f"{size[0]}x{size[1]} pixels with {samples} samples: the OpenGL context could not allocate the frame "
            f"({e}); accepted: a smaller size or fewer samples",
        ) from e


class _Gpu:
    """A thread's context, its compiled programs and the default textures, kept for the life of the thread."""

    def __init__(self) -> None:
        from .context import get_context

        self.ctx = get_context()
        self.limits = gl_limits(self.ctx)
        self._materials: dict[str, Material] = {}
        self._wireframe: WireframeProgram | None = None
        self._defaults: dict[str, Any] = {}

    def material(self, name: str) -> Material:
        if name not in self._materials:
            self._materials[name] = MATERIALS[name](self.ctx)
        return self._materials[name]

    def wireframe(self) -> WireframeProgram:
        if self._wireframe is None:
            self._wireframe = WireframeProgram(self.ctx)
        return self._wireframe

    def texture(self, image: Any, owned: list) -> Any:
        max_size = self.limits.max_texture_size
        if image is None:
            return self._default("texture", lambda: _upload_image(self.ctx, textures.checker(), max_size))
        if not isinstance(image, np.ndarray):
            image = textures.load_image(_path(image, "texture"), "texture", max_size)
        tex = _upload_image(self.ctx, image, max_size)
        owned.append(tex)
        return tex

    def height_map(self, heights: Any, owned: list) -> Any:
        max_size = self.limits.max_texture_size
        if heights is None:
            return self._default("height_map", lambda: _upload_height(self.ctx, textures.noise_height(), max_size))
        if not isinstance(heights, np.ndarray):
            heights = textures.load_height_map(_path(heights, "height_map"), "height_map", max_size)
        tex = _upload_height(self.ctx, heights, max_size)
        owned.append(tex)
        return tex

    def environment(self, faces: np.ndarray | None, owned: list) -> Any:
        max_size = self.limits.max_cube_map_size
        if faces is None:
            return self._default("environment", lambda: _upload_cubemap(self.ctx, textures.sky_cubemap(), max_size))
        tex = _upload_cubemap(self.ctx, faces, max_size)
        owned.append(tex)
        return tex

    def _default(self, key: str, make: Any) -> Any:
        if key not in self._defaults:
            self._defaults[key] = make()
        return self._defaults[key]


_THREAD = threading.local()  # a thread's _Gpu: its programs and textures live in that thread's context


def _gpu() -> _Gpu:
    gpu = getattr(_THREAD, "gpu", None)
    if gpu is None:
        gpu = _THREAD.gpu = _Gpu()
    return gpu


def _path(value: Any, option: str) -> str | os.PathLike:
    if not isinstance(value, (str, os.PathLike)):
        raise RenderInputError(option, f"must be a file path or a NumPy array, got {type(value).__name__}")
    return value


def _check_array(values: np.ndarray, option: str, what: str, max_size: int) -> None:
    """Refuses an array texture too large to upload, or with NaN or infinite texels (they sample as black)."""
    textures.check_texture_size((values.shape[1], values.shape[0]), what, option, max_size)
    if values.dtype.kind not in "uif":
        raise RenderInputError(option, f"{what} has dtype {values.dtype}; accepted: uint8 or floating-point values")
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        raise RenderInputError(option, f"{what} has NaN or infinite values; accepted: finite values in [0, 1]")


def _upload_image(ctx: Any, image: np.ndarray, max_size: int) -> Any:
    import moderngl

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise RenderInputError("texture", f"an image must be (H, W, 3) or (H, W, 4), got shape {image.shape}")
    _check_array(image, "texture", "the image", max_size)
    if image.dtype != np.uint8:
        image = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    rgb = np.ascontiguousarray(image[..., :3])
    tex = ctx.texture((rgb.shape[1], rgb.shape[0]), 3, rgb.tobytes(), alignment=1)
    tex.build_mipmaps()
    tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
    tex.anisotropy = 8.0  # the cloth is often seen at a grazing angle
    return tex


def _upload_height(ctx: Any, heights: np.ndarray, max_size: int) -> Any:
    import moderngl

    h = np.asarray(heights)
    if h.ndim != 2:
        raise RenderInputError("height_map", f"heights must be (H, W), got shape {h.shape}")
    _check_array(h, "height_map", "the height map", max_size)
    h = h / 255.0 if h.dtype == np.uint8 else h
    data = np.ascontiguousarray(h, dtype=np.float32)
    tex = ctx.texture((data.shape[1], data.shape[0]), 1, data.tobytes(), dtype="f4")
    tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
    return tex


def _upload_cubemap(ctx: Any, faces: np.ndarray, max_size: int) -> Any:
    import moderngl

    faces = np.asarray(faces)
    if faces.ndim != 4 or faces.shape[0] != 6 or faces.shape[1] != faces.shape[2] or faces.shape[3] != 3:
        raise RenderInputError("environment", f"a cubemap must be (6, S, S, 3) uint8 faces, got shape {faces.shape}")
    face = "each cubemap face"
    textures.check_texture_size(faces.shape[1:3], face, "environment", max_size, "GL_MAX_CUBE_MAP_TEXTURE_SIZE")
    faces = faces.astype(np.uint8, copy=False)
    size = faces.shape[1]
    tex = ctx.texture_cube((size, size), 3, np.ascontiguousarray(faces).tobytes(), alignment=1)
    tex.build_mipmaps()
    tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
    return tex
