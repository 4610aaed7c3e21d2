"""Procedural textures: the shipped default image, height map and environment cubemap.

They are generated at run time from a few lines of NumPy, so warpcloth ships no third-party image assets. Arrays
follow the OpenGL upload order: row 0 is v = 0 (and, for cubemap faces, t = 0).
"""

from __future__ import annotations

import contextlib
import os
import struct
import warnings
import zlib
from collections.abc import Iterator
from typing import Any

import numpy as np

from .errors import RenderInputError

# Sky colours of the default environment (linear RGB in [0, 1]).
_ZENITH = np.array([0.22, 0.42, 0.82])
_HORIZON = np.array([0.85, 0.9, 0.95])
_GROUND_LIGHT = np.array([0.62, 0.58, 0.52])
_GROUND_DARK = np.array([0.3, 0.27, 0.24])
_SUN_COLOR = np.array([1.0, 0.92, 0.75])

# Direction from a face texel's (sc, tc) in [-1, 1] to the world direction it shows, in the cubemap face order
# +X, -X, +Y, -Y, +Z, -Z (the inverse of the OpenGL specification's face selection table).
_FACE_DIRECTIONS = (
    lambda sc, tc: (np.ones_like(sc), -tc, -sc),
    lambda sc, tc: (-np.ones_like(sc), -tc, sc),
    lambda sc, tc: (sc, np.ones_like(sc), tc),
    lambda sc, tc: (sc, -np.ones_like(sc), -tc),
    lambda sc, tc: (sc, -tc, np.ones_like(sc)),
    lambda sc, tc: (-sc, -tc, -np.ones_like(sc)),
)


def checker(size: int = 512, squares: int = 8, colors: tuple = ((0.92, 0.9, 0.85), (0.16, 0.3, 0.55))) -> np.ndarray:
    """A checkerboard, the default image of the texture shader.

    Args:
        size: width and height in texels.
        squares: squares along each side.
        colors: the two colours, linear RGB in [0, 1]; the square at uv (0, 0) has the first.

    Returns:
        ``(size, size, 3)`` uint8 image.
    """
    cell = (np.arange(size) * squares) // size
    parity = (cell[:, None] + cell[None, :]) % 2
    palette = np.asarray(colors, dtype=np.float64)
    return _to_uint8(palette[parity])


def noise_height(size: int = 256, cells: int = 8, octaves: int = 4, seed: int = 0) -> np.ndarray:
    """A tileable fractal value-noise height map, the default of the bump and displacement shaders.

    It tiles so that the seam of the UV sphere and the cloth's repeated borders do not show.

    Args:
        size: width and height in texels.
        cells: lattice cells along each side at the coarsest octave.
        octaves: octaves added, each at twice the frequency and half the amplitude of the previous.
        seed: seed of the lattice values.

    Returns:
        ``(size, size)`` float32 heights in [0, 1].
    """
    rng = np.random.default_rng(seed)
    height = np.zeros((size, size))
    amplitude, total = 1.0, 0.0
    for octave in range(octaves):
        n = cells * 2**octave
        height += amplitude * _value_noise(rng.random((n, n)), size)
        total += amplitude
        amplitude *= 0.5
    height /= total
    height -= height.min()
    return (height / max(height.max(), 1e-12)).astype(np.float32)


def _value_noise(lattice: np.ndarray, size: int) -> np.ndarray:
    n = lattice.shape[0]
    coord = np.arange(size) * n / size
    i0 = np.floor(coord).astype(int)
    f = coord - i0
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: no creases along the lattice lines
    i0 %= n
    i1 = (i0 + 1) % n
    rows0 = lattice[i0][:, i0] * (1 - f)[None, :] + lattice[i0][:, i1] * f[None, :]
    rows1 = lattice[i1][:, i0] * (1 - f)[None, :] + lattice[i1][:, i1] * f[None, :]
    return rows0 * (1 - f)[:, None] + rows1 * f[:, None]


def sky_direction_colors(directions: np.ndarray, sun_direction: np.ndarray) -> np.ndarray:
    """Colours of the default environment seen along unit ``directions`` (..., 3), linear RGB in [0, 1].

    A blue gradient sky over a checkered ground that fades into the horizon, with a sun towards the light so
    mirrors show a highlight where Blinn-Phong would.
    """
    y = directions[..., 1:2]
    sky = _HORIZON + (_ZENITH - _HORIZON) * np.sqrt(np.clip(y, 0.0, 1.0))
    # Ground: a checker on the plane one unit below the eye, blended into the horizon with distance.
    below = np.clip(-y, 1e-3, 1.0)
    gx, gz = directions[..., 0:1] / below, directions[..., 2:3] / below
    tile = (np.floor(gx) + np.floor(gz)) % 2
    ground = np.where(tile > 0.5, _GROUND_LIGHT, _GROUND_DARK)
    # Distant tiles are finer than a texel; fading them out early keeps curved mirrors free of moire.
    fade = np.clip(-y * 2.0, 0.0, 1.0) ** 1.5
    ground = _HORIZON + (ground - _HORIZON) * fade
    color = np.where(y >= 0.0, sky, ground)
    sun = np.clip(directions @ sun_direction, 0.0, 1.0)[..., None]
    color = color + _SUN_COLOR * (sun**400 * 2.0 + sun**16 * 0.25)
    return np.clip(color, 0.0, 1.0)


def sky_cubemap(size: int = 256, sun_direction: tuple = (0.0, 0.7, 0.7)) -> np.ndarray:
    """The default environment of the mirror shader as six cubemap faces.

    Args:
        size: texels along each side of a face.
        sun_direction: world direction of the sun; the default points from the cloth towards CS184's light.

    Returns:
        ``(6, size, size, 3)`` uint8 faces in the order +X, -X, +Y, -Y, +Z, -Z.
    """
    sun = np.asarray(sun_direction, dtype=np.float64)
    sun = sun / np.linalg.norm(sun)
    coord = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    sc, tc = np.meshgrid(coord, coord)  # sc varies along a row, tc down the rows
    faces = []
    for face in _FACE_DIRECTIONS:
        d = np.stack(face(sc, tc), axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        faces.append(sky_direction_colors(d, sun))
    return _to_uint8(np.stack(faces))


def solid_cubemap(colors: tuple, size: int = 4) -> np.ndarray:
    """A cubemap whose six faces each have one colour (+X, -X, +Y, -Y, +Z, -Z), for checking reflections.

    Returns:
        ``(6, size, size, 3)`` uint8 faces.
    """
    faces = np.asarray(colors, dtype=np.float64).reshape(6, 1, 1, 3)
    return _to_uint8(np.broadcast_to(faces, (6, size, size, 3)))


# Modes whose 8-bit conversion to RGB keeps the picture. Deeper integer and floating-point modes hold values past 255
# that the conversion would clip, so an image in one of them is refused rather than drawn white.
_EIGHT_BIT_MODES = ("1", "L", "LA", "La", "P", "PA", "RGB", "RGBA", "RGBa", "RGBX", "CMYK", "YCbCr")
_SIXTEEN_BIT_GREY = ("I;16", "I;16L", "I;16B", "I;16N")
# What a failing decoder raises: truncated or corrupt data, a chunk too large, a broken header (SyntaxError).
_DECODE_ERRORS = (OSError, ValueError, SyntaxError, EOFError, struct.error, zlib.error)


def load_image(path: str | os.PathLike, option: str = "texture", max_size: int | None = None) -> np.ndarray:
    """Reads an image file for the texture shader as ``(H, W, 3)`` uint8; its top row lands at v = 0.

    Args:
        path: the image file (any format Pillow reads, in an 8-bit mode).
        option: the option that named the file, for the messages.
        max_size: the most texels along a side (the context's ``GL_MAX_TEXTURE_SIZE``), checked before decoding.

    Raises:
        RenderInputError: the file is missing or unreadable, not an image, damaged, too large to decode or to
            upload, or not in an 8-bit mode.
    """
    with _open_image(path, option, max_size) as image:
        if image.mode not in _EIGHT_BIT_MODES:
            raise RenderInputError(
                option,
                f"{os.fspath(path)}: image mode {image.mode!r} is not supported; accepted: an 8-bit grey, palette, "
                "RGB or RGBA image",
            )
        return np.asarray(_decoded(image, path, option).convert("RGB"), dtype=np.uint8).copy()


def load_height_map(path: str | os.PathLike, option: str = "height_map", max_size: int | None = None) -> np.ndarray:
    """Reads a height map file as ``(H, W)`` float32 heights in [0, 1]: its grey level (the mean of R, G and B).

    16-bit grey images keep their 16 bits; other modes are read as for :func:`load_image`.

    Raises:
        RenderInputError: as :func:`load_image`.
    """
    with _open_image(path, option, max_size) as image:
        if image.mode in _SIXTEEN_BIT_GREY:
            return (np.asarray(_decoded(image, path, option), dtype=np.float64) / 65535.0).astype(np.float32)
        if image.mode not in _EIGHT_BIT_MODES:
            raise RenderInputError(
                option,
                f"{os.fspath(path)}: image mode {image.mode!r} is not supported; accepted: an 8-bit or 16-bit grey "
                "image, or an 8-bit palette, RGB or RGBA one",
            )
        rgb = np.asarray(_decoded(image, path, option).convert("RGB"), dtype=np.float64)
        return (rgb.mean(axis=2) / 255.0).astype(np.float32)


@contextlib.contextmanager
def _open_image(path: str | os.PathLike, option: str, max_size: int | None) -> Iterator[Any]:
    """The opened image, its header read and its size checked, its pixels not yet decoded.

    Every way the file can fail to open becomes a :class:`RenderInputError` naming ``option`` and the file.
    """
    image = _open_header(path, option)
    try:
        check_texture_size(image.size, f"{os.fspath(path)}: the image", option, max_size)
        yield image
    finally:
        image.close()


def _open_header(path: str | os.PathLike, option: str) -> Any:
    from PIL import Image, UnidentifiedImageError

    name = os.fspath(path)
    try:
        with warnings.catch_warnings():
            # Pillow only warns between MAX_IMAGE_PIXELS and twice that, yet decoding such a file takes gigabytes.
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            return Image.open(path)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        limit = Image.MAX_IMAGE_PIXELS
        raise RenderInputError(
            option,
            f"{name}: the image is too large to decode safely, a possible decompression bomb ({e}); accepted: "
            f"images of at most {limit} pixels",
        ) from e
    except FileNotFoundError as e:
        raise RenderInputError(option, f"{name}: no such file; accepted: the path of an image file") from e
    except UnidentifiedImageError as e:  # an OSError, so before the next clause
        raise RenderInputError(
            option, f"{name}: not an image file Pillow can read; accepted: an image file such as PNG or JPEG"
        ) from e
    except OSError as e:
        raise RenderInputError(
            option, f"{name}: cannot read the file ({e.strerror or e}); accepted: a readable image file"
        ) from e
    except _DECODE_ERRORS as e:  # what Pillow's plugins raise on a damaged header
        raise RenderInputError(option, f"{name}: the image file is damaged ({e}); accepted: a whole image file") from e


def check_texture_size(
    size: tuple[int, int], what: str, option: str, max_size: int | None, limit_name: str = "GL_MAX_TEXTURE_SIZE"
) -> None:
    """Refuses a texture of ``size`` (width, height) texels that is empty or beyond ``max_size`` along a side.

    Past the context's limit the upload fails inside moderngl, or leaves a texture that samples as black.

    Args:
        size: (width, height) texels.
        what: the texture in the message, e.g. ``"photo.png: the image"``.
        option: the option that gave it.
        max_size: the context's limit, or None where it is not known yet.
        limit_name: the OpenGL name of that limit, for the message.

    Raises:
        RenderInputError: the size is out of range.
    """
    width, height = size
    if width >= 1 and height >= 1 and (max_size is None or max(width, height) <= max_size):
        return
    accepted = f"1 to {max_size}" if max_size is not None else "at least 1"
    limit = f" ({limit_name} of this OpenGL context)" if max_size is not None else ""
    raise RenderInputError(option, f"{what} is {width}x{height} pixels; accepted: {accepted} pixels a side{limit}")


def _decoded(image: Any, path: str | os.PathLike, option: str) -> Any:
    """``image`` with its pixels decoded, or an error naming the file when the data is truncated or corrupt."""
    try:
        image.load()
    except _DECODE_ERRORS as e:
        raise RenderInputError(
            option, f"{os.fspath(path)}: the image data is damaged or incomplete ({e}); accepted: a whole image file"
        ) from e
    return image


def _to_uint8(values: np.ndarray) -> np.ndarray:
    return np.round(np.clip(values, 0.0, 1.0) * 255.0).astype(np.uint8)
