"""The headless OpenGL context, the sizes it can allocate, and the GLSL sources it compiles.

Rendering needs no window or display: moderngl's EGL backend gives an offscreen context from Mesa's llvmpipe on a
machine without a GPU (Debian packages ``libegl1`` and ``libgl1-mesa-dri``) and from the NVIDIA driver's EGL on a
GPU machine.
"""

from __future__ import annotations

import operator
import os
import threading
from dataclasses import dataclass
from importlib.resources import files
from typing import Any

import numpy as np

from .errors import RenderInputError

# Core profile 3.3 is all the shaders need; llvmpipe offers 4.5.
GL_VERSION = 330


# A GL context is current in the thread that made it, and nowhere else: each thread gets its own (the command line
# runs each command in a worker thread, a test or a notebook in the main one).
_THREAD = threading.local()


def get_context() -> Any:
    """The calling thread's headless moderngl context, created on its first use there.

    Returns:
        A ``moderngl.Context`` with its ``includes`` filled with the shared GLSL files of ``warpcloth.shaders``.

    Raises:
        RuntimeError: no EGL context could be created; the message says which packages provide one.
    """
    ctx = getattr(_THREAD, "context", None)
    if ctx is None:
        ctx = _THREAD.context = _new_context()
    return ctx


def _new_context() -> Any:
    import moderngl

    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=GL_VERSION)
    except Exception as e:  # moderngl raises plain Exceptions from its EGL loader
        raise RuntimeError(
            "cannot create a headless OpenGL context through EGL "
            f"({e}); on Debian/Ubuntu install libegl1 and libgl1-mesa-dri"
        ) from e
    for name, source in shader_includes().items():
        ctx.includes[name] = source
    return ctx


@dataclass(frozen=True)
class GlLimits:
    """What one OpenGL context can allocate, from ``ctx.info``.

    Attributes:
        max_renderbuffer_size: largest side of a renderbuffer, pixels (``GL_MAX_RENDERBUFFER_SIZE``).
        max_viewport: largest (width, height) of the viewport, pixels (``GL_MAX_VIEWPORT_DIMS``).
        max_framebuffer: largest (width, height) of a framebuffer, pixels (``GL_MAX_FRAMEBUFFER_WIDTH/HEIGHT``;
            the renderbuffer size where the driver does not report it).
        max_texture_size: largest side of a 2D texture, texels (``GL_MAX_TEXTURE_SIZE``).
        max_cube_map_size: largest side of a cubemap face, texels (``GL_MAX_CUBE_MAP_TEXTURE_SIZE``).
        max_samples: most multisampling samples per pixel (``GL_MAX_SAMPLES``).
    """

    max_renderbuffer_size: int
    max_viewport: tuple[int, int]
    max_framebuffer: tuple[int, int]
    max_texture_size: int
    max_cube_map_size: int
    max_samples: int

    @property
    def max_image_size(self) -> tuple[int, int]:
        """Largest (width, height) of an image drawn into a renderbuffer and read back, pixels."""
        side = self.max_renderbuffer_size
        return (
            min(side, self.max_viewport[0], self.max_framebuffer[0]),
            min(side, self.max_viewport[1], self.max_framebuffer[1]),
        )


def gl_limits(ctx: Any) -> GlLimits:
    """The allocation limits of a moderngl context (such as :func:`get_context`'s)."""
    info = ctx.info
    renderbuffer = _reported(info, "GL_MAX_RENDERBUFFER_SIZE", None)
    viewport = info.get("GL_MAX_VIEWPORT_DIMS") or (renderbuffer, renderbuffer)
    texture = _reported(info, "GL_MAX_TEXTURE_SIZE", renderbuffer)
    return GlLimits(
        max_renderbuffer_size=renderbuffer,
        max_viewport=(int(viewport[0]) or renderbuffer, int(viewport[1]) or renderbuffer),
        # GL 4.3 and later report these; before, a framebuffer is bounded by its attachments only.
        max_framebuffer=(
            _reported(info, "GL_MAX_FRAMEBUFFER_WIDTH", renderbuffer),
            _reported(info, "GL_MAX_FRAMEBUFFER_HEIGHT", renderbuffer),
        ),
        max_texture_size=texture,
        max_cube_map_size=_reported(info, "GL_MAX_CUBE_MAP_TEXTURE_SIZE", texture),
        max_samples=int(ctx.max_samples),
    )


def _reported(info: dict, key: str, fallback: int | None) -> int:
    # A limit the context does not know reads as absent or as 0; 0 would refuse every size.
    value = int(info.get(key) or 0)
    if value > 0:
        return value
    if fallback is None:
        raise RuntimeError(f"the OpenGL context does not report {key}")
    return fallback


def check_image_size(size: Any, limits: GlLimits, samples: int) -> tuple[int, int]:
    """``size`` as ``(width, height)`` pixels, refused unless the context can draw it and memory can hold it.

    Args:
        size: (width, height) in pixels, as given to :func:`~warpcloth.apps.render.render_frame`.
        limits: the context's limits (:func:`gl_limits`).
        samples: multisampling samples per pixel the frame is drawn with (0 for none).

    Raises:
        RenderInputError: (option ``"size"``) not two positive whole numbers, larger than the context's
            renderbuffers, viewport or framebuffers, or needing more memory than is available. Past the GL limits a
            driver either fails deep in moderngl or draws nothing, and reads back a black image.
    """
    width, height = _pixels(size)
    max_width, max_height = limits.max_image_size
    if width > max_width or height > max_height:
        raise RenderInputError(
            "size",
            f"{width}x{height} pixels is larger than this OpenGL context can draw; accepted: up to "
            f"{max_width}x{max_height} (GL_MAX_RENDERBUFFER_SIZE {limits.max_renderbuffer_size}, "
            f"GL_MAX_VIEWPORT_DIMS {limits.max_viewport[0]}x{limits.max_viewport[1]})",
        )
    need, available = frame_bytes(width, height, samples), available_memory()
    if available is not None and need > available:
        raise RenderInputError(
            "size",
            f"{width}x{height} pixels with {samples} samples needs about {_amount(need)} for its colour (RGBA) and "
            f"depth buffers, more than the {_amount(available)} of memory available; accepted: a smaller size or "
            "fewer samples",
        )
    return width, height


def _pixels(size: Any) -> tuple[int, int]:
    try:
        width, height = (_whole(side) for side in size)
    except (TypeError, ValueError):
        width = height = None
    if width is None or height is None or width < 1 or height < 1:
        raise RenderInputError("size", f"got {size!r}; accepted: (width, height), two whole numbers of pixels >= 1")
    return width, height


def _whole(value: Any) -> int | None:
    """``value`` as an int when it is a whole number (800, NumPy's 800, 800.0); None otherwise (a string too)."""
    try:
        return operator.index(value)
    except TypeError:
        pass
    if isinstance(value, (float, np.floating)) and float(value).is_integer():
        return int(value)
    return None


def frame_bytes(width: int, height: int, samples: int) -> int:
    """Bytes one frame of ``width`` x ``height`` pixels takes to draw and read back, an estimate.

    Each sample has an RGBA8 colour and a 24-bit depth (stored in 32 bits); multisampling adds a single-sample
    colour buffer to resolve into; the read-back RGB pixels and their flipped copy are on the host. On llvmpipe
    all of it is host memory, so the sum bounds what the host must have free.
    """
    per_pixel = 8 * max(samples, 1) + (4 if samples > 0 else 0) + 2 * 3
    return width * height * per_pixel


def available_memory() -> int | None:
    """Bytes of memory this process can still allocate: the lesser of the system's and its cgroup's; None if unknown."""
    candidates = [_meminfo_available(), _cgroup_available()]
    known = [c for c in candidates if c is not None]
    return min(known) if known else None


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # reported in kiB
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None


def _cgroup_available() -> int | None:
    # A container's limit (cgroup v2) is often far below the host memory /proc/meminfo reports.
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as f:
            limit = f.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current", encoding="ascii") as f:
            return max(int(limit) - int(f.read().strip()), 0)
    except (OSError, ValueError):
        return None


def _amount(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def shader_source(name: str) -> str:
    """The text of one shader file of ``warpcloth.shaders`` (e.g. ``"phong.frag"``)."""
    return files("warpcloth.shaders").joinpath(name).read_text(encoding="utf-8")


def shader_includes() -> dict[str, str]:
    """Every ``*.glsl`` file of ``warpcloth.shaders`` by file name, for ``#include "lighting.glsl"``."""
    return {
        entry.name: entry.read_text(encoding="utf-8")
        for entry in files("warpcloth.shaders").iterdir()
        if entry.name.endswith(".glsl")
    }
