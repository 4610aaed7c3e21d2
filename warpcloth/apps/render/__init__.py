"""Headless OpenGL rendering of cloth frames with the CS184 materials (moderngl is imported only when drawing).

Every input it cannot draw (an image size, a camera, a texture or height map, the cloth's points) raises
:class:`RenderInputError`, a ``ValueError`` whose message names the input, what is wrong and what is accepted.
"""

from .camera import Camera, default_camera, parse_camera
from .errors import RenderInputError
from .renderer import SHADERS, TERMS, RenderOptions, render_frame, save_png

__all__ = [
    "SHADERS",
    "TERMS",
    "Camera",
    "RenderInputError",
    "RenderOptions",
    "default_camera",
    "parse_camera",
    "render_frame",
    "save_png",
]
