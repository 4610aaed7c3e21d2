"""Headless OpenGL rendering of cloth frames with the CS184 materials (moderngl is imported only when drawing)."""

from .camera import Camera, default_camera, parse_camera
from .renderer import SHADERS, TERMS, RenderOptions, render_frame, save_png

__all__ = ["SHADERS", "TERMS", "Camera", "RenderOptions", "default_camera", "parse_camera", "render_frame", "save_png"]
