"""The headless OpenGL context and the GLSL sources it compiles.

Rendering needs no window or display: moderngl's EGL backend gives an offscreen context from Mesa's llvmpipe on a
machine without a GPU (Debian packages ``libegl1`` and ``libgl1-mesa-dri``) and from the NVIDIA driver's EGL on a
GPU machine.
"""

from __future__ import annotations

import functools
from importlib.resources import files
from typing import Any

# Core profile 3.3 is all the shaders need; llvmpipe offers 4.5.
GL_VERSION = 330


@functools.cache
def get_context() -> Any:
    """The process's headless moderngl context, created on first use.

    Returns:
        A ``moderngl.Context`` with its ``includes`` filled with the shared GLSL files of ``warpcloth.shaders``.

    Raises:
        RuntimeError: no EGL context could be created; the message says which packages provide one.
    """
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
