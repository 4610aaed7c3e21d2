"""One GLSL program class per material; each knows its shader files and the uniforms and textures it takes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .context import shader_source

__all__ = ["MATERIALS", "FrameUniforms", "Material", "WireframeProgram"]

# Texture units, fixed so that every program binds the same image to the same unit.
TEXTURE_UNIT = 0
HEIGHT_MAP_UNIT = 1
ENVIRONMENT_UNIT = 2

MESH_FORMAT = ("3f 3f 2f 3f 3f", "in_position", "in_normal", "in_uv", "in_tangent", "in_bitangent")


@dataclass(frozen=True)
class FrameUniforms:
    """What every material may read in one frame: camera, light, Blinn-Phong constants and textures.

    Attributes:
        view_projection: (4, 4) world-to-clip matrix.
        viewport: (width, height) of the framebuffer, pixels.
        cam_pos: eye position, scene units.
        light_position: point light position, scene units.
        light_intensity: RGB intensity; irradiance is intensity / r^2.
        ambient: RGB ambient light.
        ka, kd, ks: Blinn-Phong coefficients.
        p: Blinn-Phong exponent.
        terms: 1 or 0 per term (ambient, diffuse, specular).
        height_scale: scene units of displacement per unit of height.
        normal_scale: multiplier on the bump slopes.
        texture, height_map, environment: moderngl textures (2D RGB, 2D single channel, cube RGB).
    """

    view_projection: np.ndarray
    viewport: tuple[int, int]
    cam_pos: tuple
    light_position: tuple
    light_intensity: tuple
    ambient: tuple
    ka: float
    kd: float
    ks: float
    p: float
    terms: tuple
    height_scale: float
    normal_scale: float
    texture: Any
    height_map: Any
    environment: Any


def _set(program: Any, name: str, value: Any) -> None:
    # The GLSL compiler drops uniforms a program does not use; setting those is not an error.
    if name not in program:
        return
    if isinstance(value, np.ndarray):
        program[name].write(value.astype(np.float32).T.tobytes())  # OpenGL matrices are column-major
    else:
        program[name].value = value


class Material:
    """A compiled surface material: ``mesh.vert`` (unless overridden) and a fragment shader.

    Subclasses name their shader files and bind the textures they sample in :meth:`bind_textures`.
    """

    name: ClassVar[str]
    vertex_shader: ClassVar[str] = "mesh.vert"
    fragment_shader: ClassVar[str]

    def __init__(self, ctx: Any):
        self.ctx = ctx
        self.program = ctx.program(
            vertex_shader=shader_source(self.vertex_shader), fragment_shader=shader_source(self.fragment_shader)
        )

    def use(self, frame: FrameUniforms) -> None:
        """Sets the frame's uniforms and binds this material's textures."""
        _set(self.program, "u_view_projection", frame.view_projection)
        _set(self.program, "u_cam_pos", tuple(frame.cam_pos))
        _set(self.program, "u_light_pos", tuple(frame.light_position))
        _set(self.program, "u_light_intensity", tuple(frame.light_intensity))
        _set(self.program, "u_ambient", tuple(frame.ambient))
        _set(self.program, "u_ka", frame.ka)
        _set(self.program, "u_kd", frame.kd)
        _set(self.program, "u_ks", frame.ks)
        _set(self.program, "u_p", frame.p)
        _set(self.program, "u_terms", tuple(frame.terms))
        self.bind_textures(frame)

    def bind_textures(self, frame: FrameUniforms) -> None:
        """Binds the textures this material samples; none by default."""

    def vertex_array(self, vbo: Any, ibo: Any) -> Any:
        """A vertex array of a :meth:`Mesh.interleaved` buffer and its triangle index buffer for this program."""
        fmt, *names = MESH_FORMAT
        # skip_errors: attributes a shader does not read are compiled out of it.
        return self.ctx.vertex_array(self.program, [(vbo, fmt, *names)], ibo, skip_errors=True)

    def draw(self, vao: Any, color: tuple, curved: bool = True) -> None:
        """Draws one object's triangles with albedo ``color``; ``curved`` is False for the plane (no outline)."""
        _set(self.program, "u_color", tuple(color))
        _set(self.program, "u_outline", 1.0 if curved else 0.0)
        vao.render()


class PhongProgram(Material):
    """Blinn-Phong, each term on or off."""

    name = "phong"
    fragment_shader = "phong.frag"


class TextureProgram(Material):
    """The texture image at the surface's UVs, unlit as in CS184."""

    name = "texture"
    fragment_shader = "texture.frag"

    def bind_textures(self, frame: FrameUniforms) -> None:
        frame.texture.use(TEXTURE_UNIT)
        _set(self.program, "u_texture", TEXTURE_UNIT)


class BumpProgram(Material):
    """Blinn-Phong with the normal perturbed by the height map; the geometry is unchanged."""

    name = "bump"
    fragment_shader = "bump.frag"

    def bind_textures(self, frame: FrameUniforms) -> None:
        frame.height_map.use(HEIGHT_MAP_UNIT)
        _set(self.program, "u_height_map", HEIGHT_MAP_UNIT)
        _set(self.program, "u_height_scale", frame.height_scale)
        _set(self.program, "u_normal_scale", frame.normal_scale)


class DisplacementProgram(BumpProgram):
    """Bump shading on vertices moved along their normals by the height map."""

    name = "displacement"
    vertex_shader = "displacement.vert"


class MirrorProgram(Material):
    """The environment cubemap seen in the direction of the reflected view ray."""

    name = "mirror"
    fragment_shader = "mirror.frag"

    def bind_textures(self, frame: FrameUniforms) -> None:
        frame.environment.use(ENVIRONMENT_UNIT)
        _set(self.program, "u_environment", ENVIRONMENT_UNIT)


class ToonProgram(Material):
    """Three diffuse bands with a cool shadow tint, a hard specular dot and a dark rim."""

    name = "toon"
    fragment_shader = "toon.frag"


class NormalProgram(Material):
    """The shading normal as a colour, ``n / 2 + 0.5``."""

    name = "normal"
    fragment_shader = "normal.frag"


class WireframeProgram:
    """Springs as screen-space quads of a given width in pixels, one colour per draw (a spring type)."""

    name = "wireframe"

    # The quad's corners as a triangle strip: (fraction along the spring, side across it).
    CORNERS = np.array([[0.0, -1.0], [0.0, 1.0], [1.0, -1.0], [1.0, 1.0]], dtype=np.float32)

    def __init__(self, ctx: Any):
        self.ctx = ctx
        self.program = ctx.program(
            vertex_shader=shader_source("wireframe.vert"), fragment_shader=shader_source("wireframe.frag")
        )
        self.corners = ctx.buffer(self.CORNERS.tobytes())

    def draw_springs(
        self,
        frame: FrameUniforms,
        ends: np.ndarray,
        color: tuple,
        width: float,
        depth_offset: float = 0.0,
    ) -> None:
        """Draws springs of one type.

        Args:
            frame: the frame's uniforms (only the view-projection matrix and the viewport are read).
            ends: (M, 2, 3) end points, scene units.
            color: RGB in [0, 1].
            width: width of every spring on screen, pixels.
            depth_offset: added to the normalised device depth (-1 to 1); negative wins over equal depths.
        """
        import moderngl

        if len(ends) == 0:
            return
        _set(self.program, "u_view_projection", frame.view_projection)
        _set(self.program, "u_viewport", tuple(float(v) for v in frame.viewport))
        _set(self.program, "u_width", float(width))
        _set(self.program, "u_depth_offset", float(depth_offset))
        _set(self.program, "u_color", tuple(color))
        springs = self.ctx.buffer(np.ascontiguousarray(ends, dtype=np.float32).tobytes())
        vao = self.ctx.vertex_array(
            self.program, [(self.corners, "2f", "in_corner"), (springs, "3f 3f/i", "in_start", "in_end")]
        )
        vao.render(moderngl.TRIANGLE_STRIP, instances=len(ends))
        vao.release()
        springs.release()


MATERIALS: dict[str, type[Material]] = {
    cls.name: cls
    for cls in (
        PhongProgram,
        TextureProgram,
        BumpProgram,
        DisplacementProgram,
        MirrorProgram,
        ToonProgram,
        NormalProgram,
    )
}
