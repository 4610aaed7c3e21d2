"""Inputs the renderer cannot draw are refused with a RenderInputError that names them and says what is accepted.

Each case asserts the error's type, its ``option`` and the words of its message, so a bare moderngl, Pillow or NumPy
error, or an image silently drawn black, fails the test. Files are made in ``tmp_path``; renders are tiny.
"""

from __future__ import annotations

import dataclasses
import io
import pickle
import struct
import zlib

import numpy as np
import pytest
from cases import flat_positions, render_scene
from PIL import Image

from warpcloth.apps.render import Camera, RenderInputError, parse_camera, render_frame
from warpcloth.apps.render import context as render_context
from warpcloth.apps.render.meshes import check_drawable, uv_sphere

N = 6  # cloth points along each side
SIZE = (32, 24)
GOOD_CAMERA = Camera(eye=(0.5, 0.5, 2.0), target=(0.5, 0.5, 0.0))


@pytest.fixture(scope="module")
def scene():
    return render_scene(N)


@pytest.fixture(scope="module")
def positions():
    return flat_positions(N, vertical=True)


@pytest.fixture(scope="module")
def limits():
    return render_context.gl_limits(render_context.get_context())


def render(scene, positions, shader="phong", size=SIZE, camera=GOOD_CAMERA, **options):
    options.setdefault("samples", 0)
    options.setdefault("background", (0.0, 0.0, 0.0))
    return render_frame(scene, positions, shader, size=size, camera=camera, **options)


def refused(call, option: str, *phrases: str) -> RenderInputError:
    """Runs ``call``, which must raise RenderInputError for ``option`` with every phrase in its message."""
    with pytest.raises(RenderInputError) as info:
        call()
    error = info.value
    assert isinstance(error, ValueError)  # what callers that catch bad values already catch
    assert error.option == option, str(error)
    message = str(error)
    assert message.startswith(f"{option}: "), message
    for phrase in phrases:
        assert phrase in message, (phrase, message)
    return error


def png_declaring(path, width: int, height: int) -> None:
    """A PNG a few dozen bytes long whose header declares ``width`` x ``height`` pixels."""
    buffer = io.BytesIO()
    Image.new("L", (1, 1)).save(buffer, format="PNG")
    data = bytearray(buffer.getvalue())
    # Signature (8 bytes), then the IHDR chunk: length (4), type (4), width and height (4 each), ..., CRC (4).
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))  # Pillow checks it before the size
    path.write_bytes(bytes(data))


def noise_png(path, size: int = 64) -> None:
    pixels = np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(path, format="PNG")


# Texture and height map files.


@pytest.mark.parametrize("option", ["texture", "height_map"])
@pytest.mark.parametrize("side", [30000, 10000], ids=["error", "warning"])
def test_decompression_bomb_is_refused_before_decoding(tmp_path, scene, positions, option, side):
    # 30000^2 pixels passes Pillow's error limit; 10000^2 only its warning limit, which must refuse all the same.
    path = tmp_path / "bomb.png"
    png_declaring(path, side, side)
    assert path.stat().st_size < 100
    refused(
        lambda: render(scene, positions, **{option: str(path)}),
        option,
        str(path),
        "too large to decode",
        "decompression bomb",
        f"accepted: images of at most {Image.MAX_IMAGE_PIXELS} pixels",
    )


def test_image_beyond_the_gl_texture_limit_is_refused(tmp_path, scene, positions, limits):
    # Few pixels, so Pillow would decode it, but wider than any texture of this context.
    path = tmp_path / "wide.png"
    width = limits.max_texture_size + 1
    png_declaring(path, width, 1)
    refused(
        lambda: render(scene, positions, texture=path),
        "texture",
        str(path),
        f"{width}x1 pixels",
        f"accepted: 1 to {limits.max_texture_size} pixels a side",
        "GL_MAX_TEXTURE_SIZE",
    )


@pytest.mark.parametrize("option", ["texture", "height_map"])
def test_file_that_is_not_an_image_is_refused(tmp_path, scene, positions, option):
    path = tmp_path / "notes.png"
    path.write_text("this is a text file with an image's name\n")
    refused(
        lambda: render(scene, positions, **{option: path}),
        option,
        str(path),
        "not an image file",
        "accepted: an image file",
    )


@pytest.mark.parametrize("option", ["texture", "height_map"])
def test_truncated_png_is_refused(tmp_path, scene, positions, option):
    whole, cut = tmp_path / "whole.png", tmp_path / "cut.png"
    noise_png(whole)
    data = whole.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # the header is whole, the pixel data stops halfway
    refused(
        lambda: render(scene, positions, **{option: cut}),
        option,
        str(cut),
        "damaged or incomplete",
        "accepted: a whole image file",
    )


def test_missing_and_unreadable_files_are_refused(tmp_path, scene, positions):
    missing = tmp_path / "missing.png"
    refused(lambda: render(scene, positions, texture=missing), "texture", str(missing), "no such file")
    refused(lambda: render(scene, positions, height_map=tmp_path), "height_map", str(tmp_path), "cannot read")
    refused(lambda: render(scene, positions, texture=42), "texture", "file path or a NumPy array", "int")


def test_unusable_texture_arrays_are_refused(scene, positions):
    nan_image = np.full((8, 8, 3), np.nan, dtype=np.float32)
    refused(lambda: render(scene, positions, texture=nan_image), "texture", "NaN", "accepted: finite values")
    refused(lambda: render(scene, positions, height_map=np.zeros((0, 4))), "height_map", "4x0", "accepted: 1 to")
    refused(
        lambda: render(scene, positions, environment=np.zeros((6, 4, 4, 2), np.uint8)), "environment", "(6, S, S, 3)"
    )


def test_good_files_still_render(tmp_path, scene, positions):
    texture, heights = tmp_path / "texture.png", tmp_path / "heights.png"
    noise_png(texture, 16)
    Image.fromarray(np.arange(256, dtype=np.uint16).reshape(16, 16) * 257).save(heights)  # 16-bit grey
    image = render(scene, positions, "texture", texture=texture, height_map=heights)
    assert image.shape == (SIZE[1], SIZE[0], 3)
    assert image.max(axis=2).astype(bool).mean() > 0.2  # the cloth is drawn, not a black frame


# Image size.


def test_image_size_beyond_the_context_is_refused(scene, positions, limits):
    max_width, max_height = limits.max_image_size
    for size in ((max_width + 1, 16), (16, max_height + 1)):
        refused(
            lambda size=size: render(scene, positions, size=size),
            "size",
            f"{size[0]}x{size[1]} pixels",
            "larger than this OpenGL context can draw",
            f"accepted: up to {max_width}x{max_height}",
            "GL_MAX_RENDERBUFFER_SIZE",
        )


@pytest.mark.parametrize("size", [(0, 24), (32, -1), (32.5, 24), ("32", "24"), (32,)])
def test_image_size_that_is_not_two_positive_whole_numbers_is_refused(scene, positions, size):
    refused(lambda: render(scene, positions, size=size), "size", "accepted:", "pixels")


def test_image_size_beyond_the_memory_available_is_refused(scene, positions, monkeypatch):
    monkeypatch.setattr(render_context, "available_memory", lambda: 2**20)
    refused(
        lambda: render(scene, positions, size=(800, 600), samples=4),
        "size",
        "800x600 pixels",
        "more than the 1.0 MiB of memory available",
        "accepted: a smaller size or fewer samples",
    )


# Cameras.


@pytest.mark.parametrize(
    ("changes", "phrases"),
    [
        ({"eye": (float("nan"), 0.5, 2.0)}, ("eye", "nan", "not finite", "accepted: three finite numbers")),
        ({"target": (0.5, float("inf"), 0.0)}, ("target", "inf", "not finite")),
        ({"up": (0.0, float("nan"), 0.0)}, ("up", "not finite")),
        ({"eye": (0.5, 0.5, 0.0)}, ("eye (0.5, 0.5, 0) is at its target", "accepted: an eye away from the target")),
        ({"up": (0.0, 0.0, 0.0)}, ("up is (0, 0, 0)", "accepted: a non-zero direction")),
        ({"up": (0.0, 0.0, -3.0)}, ("parallel to the view direction", "accepted: an up direction not along")),
        ({"fov_y": 0.0}, ("field of view fov_y is 0 degrees", "accepted: between 0 and 180")),
        ({"fov_y": 180.0}, ("field of view fov_y is 180 degrees", "accepted: between 0 and 180")),
        ({"fov_y": -10.0}, ("fov_y is -10 degrees",)),
        ({"fov_y": float("nan")}, ("field of view fov_y is nan", "accepted: a finite number")),
        ({"near": 0.0}, ("near 0", "accepted: 0 < near < far")),
        ({"near": 5.0, "far": 1.0}, ("near 5, far 1", "accepted: 0 < near < far")),
        ({"far": float("inf")}, ("far distance is inf",)),
    ],
)
def test_degenerate_camera_is_refused(changes, phrases):
    refused(lambda: dataclasses.replace(GOOD_CAMERA, **changes), "camera", *phrases)


def test_camera_option_text_is_refused_with_its_text():
    refused(lambda: parse_camera("nan,0,1", GOOD_CAMERA), "--camera", "'nan,0,1'", "eye", "not finite")
    refused(lambda: parse_camera("1,2,3,1,2,3", GOOD_CAMERA), "--camera", "'1,2,3,1,2,3'", "at its target")
    refused(lambda: parse_camera("0,0,2,0,0,0,180", GOOD_CAMERA), "--camera", "field of view fov_y is 180")
    refused(lambda: parse_camera("0,0", GOOD_CAMERA), "--camera", "'0,0'", "EX,EY,EZ")
    # The eye moved onto the old target while the target moves too: one valid camera, not refused half-built.
    assert parse_camera("0.5,0.5,0,0.5,0.5,2", GOOD_CAMERA).target == (0.5, 0.5, 2.0)


def test_render_with_a_camera_that_is_not_one_is_refused(scene, positions):
    refused(lambda: render(scene, positions, camera=(0, 0, 1)), "camera", "must be a Camera", "tuple")


# Meshes and points.


def test_positions_with_nan_or_inf_are_refused(scene, positions):
    bad = positions.copy()
    bad[7, 1], bad[9, 2] = np.nan, np.inf
    for camera in (GOOD_CAMERA, None):  # None frames a camera on the points: they are checked before
        refused(
            lambda camera=camera: render(scene, bad, camera=camera),
            "positions",
            "2 of 36 points are NaN or infinite",
            "first is point 7",
            "only finite positions can be drawn",
        )
    refused(lambda: render(scene, positions[:-1]), "positions", "(36, 3)", "got shape (35, 3)")


def test_mesh_with_nan_points_or_no_triangles_is_refused():
    sphere = uv_sphere((0.0, 0.0, 0.0), 1.0, 4, 6)
    check_drawable(sphere, "sphere")  # the mesh as built is fine
    points = sphere.positions.copy()
    points[3] = np.nan
    refused(
        lambda: check_drawable(dataclasses.replace(sphere, positions=points), "sphere"),
        "sphere",
        "1 of",
        "NaN or infinite positions",
    )
    empty = dataclasses.replace(sphere, triangles=np.zeros((0, 3), np.int32))
    refused(lambda: check_drawable(empty, "sphere"), "sphere", "no triangles", "T >= 1")
    outside = dataclasses.replace(sphere, triangles=np.array([[0, 1, 999]], np.int32))
    refused(lambda: check_drawable(outside, "sphere"), "sphere", "999", "accepted: 0 to")


def test_error_survives_pickling():
    # A worker process's exception reaches its pool pickled; it must arrive whole.
    error = pickle.loads(pickle.dumps(RenderInputError("size", "too big")))
    assert (type(error), error.option, str(error)) == (RenderInputError, "size", "size: too big")
