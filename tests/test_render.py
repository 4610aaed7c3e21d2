"""Headless rendering: the images themselves are checked against geometry and lighting computed here in NumPy.

Runs on Mesa's llvmpipe through EGL on a machine without a GPU. Images are small and single-sampled, so masks are
exact and pixels deterministic.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from cases import flat_positions, render_scene

from warpcloth.apps.render import Camera, default_camera, render_frame
from warpcloth.apps.render.meshes import cloth_mesh, grid_triangles, spring_pairs, uv_sphere, vertex_normals
from warpcloth.apps.render.textures import checker, solid_cubemap

SIZE = (160, 120)
BLACK = (0.0, 0.0, 0.0)
LIGHT = np.array([0.5, 2.0, 2.0])
SPHERE_CAMERA = Camera(eye=(0.5, 0.45, 1.6), target=(0.5, 0.2, 0.5))


def render(scene, positions, shader="phong", camera=None, **options) -> np.ndarray:
    options.setdefault("background", BLACK)
    options.setdefault("samples", 0)
    return render_frame(scene, positions, shader, size=SIZE, camera=camera, **options)


def mask(image: np.ndarray) -> np.ndarray:
    return image.max(axis=2) > 0


def sphere_only(shader: str, **options) -> np.ndarray:
    scene = render_scene(sphere=True)
    return render(scene, flat_positions(12, True), shader, SPHERE_CAMERA, draw_cloth=False, **options)


# Geometry and camera.


def test_default_camera_is_cs184s():
    scene = render_scene(orientation=0)
    camera = default_camera(scene)
    # ClothSimulator::init: target = mean position with y halved; eye 2 * 0.9 * max(width, height) along +z.
    np.testing.assert_allclose(camera.target, (0.5, 0.5, 0.5))
    np.testing.assert_allclose(camera.eye, (0.5, 0.5, 2.3))
    assert camera.fov_y == 35.0


def test_cloth_coverage_matches_projected_quad():
    scene = render_scene()
    camera = Camera(eye=(0.5, 0.5, 2.2), target=(0.5, 0.5, 0.0))
    image = render(scene, flat_positions(12, True), camera=camera)
    corners = camera.project(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float), SIZE)
    x, y = corners[:, 0], corners[:, 1]
    expected = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))) / (SIZE[0] * SIZE[1])
    assert 0.2 < expected < 0.8
    assert mask(image).mean() == pytest.approx(expected, abs=0.01)
    centre = camera.project(np.array([0.5, 0.5, 0.0]), SIZE).astype(int)
    assert mask(image)[centre[1], centre[0]]
    assert not mask(image)[0, 0] and not mask(image)[-1, -1]


def test_grid_normals_face_up_and_are_area_weighted():
    n = 5
    tri = grid_triangles(n, n)
    normals = vertex_normals(flat_positions(n, vertical=False, level=1.0), tri)
    np.testing.assert_allclose(normals, np.tile([0.0, 1.0, 0.0], (n * n, 1)), atol=1e-12)
    # A vertex shared by a large and a small triangle leans towards the large one's normal.
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0.1]], dtype=float)
    normal = vertex_normals(p, np.array([[0, 1, 2], [0, 3, 1]]))[0]
    big, small = np.array([0, 0, 1.0]), np.array([0, 1.0, 0])
    np.testing.assert_allclose(normal, (big * 0.5 + small * 0.05) / np.linalg.norm(big * 0.5 + small * 0.05))


def test_sphere_triangles_wind_outwards():
    mesh = uv_sphere((0.5, 0.2, 0.5), 0.2, 8, 12)
    p = mesh.positions[mesh.triangles].astype(np.float64)
    face = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    outward = p.mean(axis=1) - np.array([0.5, 0.2, 0.5])
    assert (np.einsum("ij,ij->i", face, outward) > 0).all()


def test_spring_pairs_follow_cs184_topology():
    nw, nh = 6, 4
    pairs = spring_pairs(nw, nh)
    assert len(pairs["structural"]) == nh * (nw - 1) + nw * (nh - 1)
    assert len(pairs["shearing"]) == 2 * (nw - 1) * (nh - 1)
    assert len(pairs["bending"]) == nh * (nw - 2) + nw * (nh - 2)
    grid = np.stack(np.meshgrid(np.arange(nw), np.arange(nh)), -1).reshape(-1, 2)
    step = {kind: {tuple(np.abs(grid[a] - grid[b])) for a, b in p} for kind, p in pairs.items()}
    assert step == {"structural": {(1, 0), (0, 1)}, "shearing": {(1, 1)}, "bending": {(2, 0), (0, 2)}}


# Materials.


def test_specular_highlight_where_the_light_reflects_to_the_eye():
    scene = render_scene()
    camera = Camera(eye=(0.5, 0.0, 1.5), target=(0.5, 0.5, 0.0))
    image = render(scene, flat_positions(12, True), camera=camera, terms="specular").astype(float).sum(axis=2)
    # Reference: Blinn-Phong's specular term on the plane z = 0 (normal +z towards the eye), at its maximum.
    g = np.linspace(0.0, 1.0, 801)
    p = np.stack([*np.meshgrid(g, g), np.zeros((801, 801))], -1)
    to_light, to_eye = LIGHT - p, np.asarray(camera.eye) - p
    h = (
        to_light / np.linalg.norm(to_light, axis=-1, keepdims=True)
        + to_eye / np.linalg.norm(to_eye, axis=-1)[..., None]
    )
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    spec = np.clip(h[..., 2], 0, None) ** 128 / np.sum(to_light**2, axis=-1)
    peak = p.reshape(-1, 3)[np.argmax(spec)]
    expected = camera.project(peak, SIZE)
    rows, cols = np.nonzero(image >= 0.9 * image.max())
    assert image.max() > 300  # a real highlight, not noise
    assert np.hypot(cols.mean() + 0.5 - expected[0], rows.mean() + 0.5 - expected[1]) < 2.5


def test_each_blinn_phong_term_alone_is_darker_than_the_sum():
    full = sphere_only("phong").astype(int)
    terms = {t: sphere_only("phong", terms=t).astype(int) for t in ("ambient", "diffuse", "specular")}
    for name, image in terms.items():
        assert image.mean() < full.mean(), name
        assert (image <= full + 1).all(), name
    total = np.minimum(sum(terms.values()), 255)
    assert np.abs(total - full).max() <= 2  # the terms add up (rounding of three 8-bit images aside)
    assert terms["specular"].max() > 100
    assert abs(terms["ambient"].max() - 0.1 * 255) <= 1  # ka * ambient * albedo = 0.1


def test_bump_keeps_the_silhouette_and_displacement_changes_it():
    options = {"sphere_resolution": (64, 64), "height_scale": 0.03}
    phong, bump, displaced = (sphere_only(s, **options) for s in ("phong", "bump", "displacement"))
    assert (mask(bump) == mask(phong)).all()
    assert np.abs(bump.astype(int) - phong).mean() > 2  # the bumps shade
    changed = (mask(displaced) != mask(phong)).sum()
    assert changed > 0.05 * mask(phong).sum()


def test_displacement_silhouette_follows_the_tessellation():
    coarse = sphere_only("displacement", sphere_resolution=(8, 8))
    fine = sphere_only("displacement", sphere_resolution=(96, 96))
    assert (mask(coarse) != mask(fine)).sum() > 50


def test_mirror_pixels_take_the_cubemap_colours():
    faces = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0, 1, 1), (1, 0, 1)]  # +X -X +Y -Y +Z -Z
    environment = solid_cubemap(faces)
    scene = render_scene()
    # A cloth facing the eye sends the view rays back towards +z; one seen from above sends them up, to +y.
    front = render(
        scene, flat_positions(12, True), "mirror", Camera((0.5, 0.5, 1.8), (0.5, 0.5, 0.0)), environment=environment
    )
    above = render(
        render_scene(orientation=0),
        flat_positions(12, False, 1.0),
        "mirror",
        Camera((0.5, 2.6, 0.7), (0.5, 1.0, 0.5)),
        environment=environment,
    )
    for image, face in ((front, 4), (above, 2)):
        pixels = image[mask(image)]
        assert len(pixels) > 0.2 * image.shape[0] * image.shape[1]
        np.testing.assert_array_equal(pixels, np.tile(np.array(faces[face]) * 255, (len(pixels), 1)))


def test_toon_has_few_distinct_intensities():
    toon, phong = sphere_only("toon"), sphere_only("phong")
    levels = np.unique(toon[mask(toon)], axis=0)
    assert 3 <= len(levels) <= 8  # three bands, the highlight, each darkened at the rim
    assert len(np.unique(phong[mask(phong)], axis=0)) > 50


def test_texture_shows_the_checker_pattern():
    squares, colors = 4, ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    scene = render_scene()
    camera = Camera(eye=(0.5, 0.5, 2.0), target=(0.5, 0.5, 0.0))
    image = render(scene, flat_positions(12, True), "texture", camera, texture=checker(256, squares, colors))
    # Vertical cloth: u runs along x, v along y, and texture row 0 is v = 0.
    for i in range(squares):
        for j in range(squares):
            col, row = camera.project(np.array([(j + 0.5) / squares, (i + 0.5) / squares, 0.0]), SIZE).astype(int)
            np.testing.assert_array_equal(image[row, col], np.array(colors[(i + j) % 2]) * 255)


def test_normal_shader_shows_the_facing_normal():
    image = render(
        render_scene(orientation=0), flat_positions(12, False, 1.0), "normal", Camera((0.5, 2.6, 0.7), (0.5, 1.0, 0.5))
    )
    np.testing.assert_allclose(image[mask(image)].mean(axis=0), (127.5, 255, 127.5), atol=1)


def test_wireframe_colours_springs_by_type():
    scene = render_scene()
    camera = Camera(eye=(0.5, 0.5, 1.6), target=(0.5, 0.5, 0.0))
    colours = {}
    for kind in ("structural", "shearing", "bending"):
        image = render(scene, flat_positions(12, True), "wireframe", camera, springs=(kind,))
        colours[kind] = {tuple(c) for c in np.unique(image[mask(image)], axis=0)}
        assert len(colours[kind]) == 1
    assert len(set.union(*colours.values())) == 3


def _near_segments(size: tuple[int, int], ends: np.ndarray, within: float, clear_of_ends: float) -> np.ndarray:
    """(H, W) mask of pixel centres within ``within`` pixels of a segment of ``ends`` (M, 2, 2), away from its ends."""
    width, height = size
    rows, cols = np.mgrid[0:height, 0:width]
    centre = np.stack([cols + 0.5, rows + 0.5], -1).reshape(-1, 1, 2)
    a, b = ends[None, :, 0], ends[None, :, 1]
    along = b - a
    length = np.linalg.norm(along, axis=-1)
    t = np.einsum("pmk,pmk->pm", centre - a, along) / length**2
    distance = np.linalg.norm(centre - (a + np.clip(t, 0.0, 1.0)[..., None] * along), axis=-1)
    inside = (t * length > clear_of_ends) & ((1.0 - t) * length > clear_of_ends)
    return ((distance <= within) & inside).any(axis=1).reshape(height, width)


def test_wireframe_shows_bending_springs_beside_the_collinear_structural_ones():
    from warpcloth.apps.render.renderer import SPRING_COLORS

    n = 12
    scene = render_scene(n)
    camera = Camera(eye=(0.5, 0.5, 1.8), target=(0.5, 0.5, 0.0))
    positions = flat_positions(n, True)
    image = render(scene, positions, "wireframe", camera)
    rgb = {kind: np.round(np.array(c) * 255).astype(np.uint8) for kind, c in SPRING_COLORS.items()}
    structural = spring_pairs(n, n)["structural"]
    ends = camera.project(positions[structural], SIZE)  # (M, 2, 2) pixels
    # Every structural spring lies on two bending ones. Between the points (where shearing springs end) the pixels
    # on and beside each grid line must show both colours: a clean structural line flanked by the bending one, not
    # one colour hiding the other or the two interleaved in z-fighting fragments.
    lines = _near_segments(SIZE, ends, within=2.0, clear_of_ends=2.5)
    line_pixels = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=-1).sum() - 2 * 2.5 * len(ends)
    count = {kind: (lines & (image == rgb[kind]).all(axis=2)).sum() for kind in ("structural", "bending")}
    assert count["structural"] > 0.9 * line_pixels  # one pixel wide along every line
    assert count["bending"] > 1.8 * line_pixels  # one pixel on either side of it
    # Spring by spring, so no stretch of grid line loses either colour (a pixel of slack for where it starts).
    for k, segment in enumerate(ends):
        near = _near_segments(SIZE, segment[None], within=2.0, clear_of_ends=2.5)
        length = np.linalg.norm(segment[1] - segment[0]) - 2 * 2.5
        for kind, pixels_across in (("structural", 1), ("bending", 2)):
            assert (near & (image == rgb[kind]).all(axis=2)).sum() >= pixels_across * (length - 1), (k, kind)


def test_colliders_are_drawn():
    scene = render_scene(sphere=True, plane=True)
    camera = Camera(eye=(0.5, 0.6, 1.6), target=(0.5, 0.1, 0.5))
    with_colliders = render(scene, flat_positions(12, True, -5.0), camera=camera)
    without = render(scene, flat_positions(12, True, -5.0), camera=camera, colliders=False)
    centre = camera.project(np.array([0.5, 0.2, 0.5]), SIZE).astype(int)
    assert mask(with_colliders)[centre[1], centre[0]] and mask(with_colliders).mean() > 0.4
    assert not mask(without).any()


def test_cloth_mesh_uvs_and_tangents():
    mesh = cloth_mesh(flat_positions(5, vertical=False, level=1.0), 5, 5)
    np.testing.assert_allclose(mesh.uvs[6], (0.25, 0.25))
    np.testing.assert_allclose(mesh.dp_du, np.tile([1.0, 0.0, 0.0], (25, 1)), atol=1e-6)
    np.testing.assert_allclose(mesh.dp_dv, np.tile([0.0, 0.0, 1.0], (25, 1)), atol=1e-6)


def test_bad_requests_are_refused():
    scene = render_scene()
    with pytest.raises(ValueError, match="unknown shader"):
        render(scene, flat_positions(12, True), "glossy")
    with pytest.raises(ValueError, match="terms"):
        render(scene, flat_positions(12, True), terms="glow")
    with pytest.raises(ValueError, match="shape"):
        render(scene, flat_positions(11, True))
    with pytest.raises(TypeError):
        render(scene, flat_positions(12, True), shininess=3)


# Command line, USD and the study.


def _render_cli(tmp_path, input_path, name: str, *extra: str) -> tuple[int, np.ndarray | None]:
    import argparse

    from PIL import Image

    from warpcloth.apps.render_cli import add_render_arguments, run_render

    parser = argparse.ArgumentParser()
    add_render_arguments(parser)
    out = tmp_path / f"{name}.png"
    args = parser.parse_args([str(input_path), "--out", str(out), "--size", "96x72", "--samples", "0", *extra])
    code = run_render(args)
    return code, np.asarray(Image.open(out)) if out.exists() else None


def test_usd_stage_renders_the_same_frame_as_its_scene(tmp_path):
    pytest.importorskip("pxr")
    import json

    from warpcloth import Simulator, load_scene, write_usd

    data = render_scene(n=8, orientation=0, sphere=True).to_dict()
    data["simulation"]["self_collision"] = False  # keeps the two simulations bit-identical and quick
    scene_path = tmp_path / "small.json"
    scene_path.write_text(json.dumps(data))
    scene = load_scene(scene_path)
    write_usd(tmp_path / "small.usda", scene, Simulator(scene).rollout(4))
    code, from_scene = _render_cli(tmp_path, scene_path, "scene", "--frame", "4")
    assert code == 0
    code, from_stage = _render_cli(tmp_path, tmp_path / "small.usda", "stage", "--frame", "4")
    assert code == 0
    background = round(0.25 * 255)
    assert (np.abs(from_scene.astype(int) - background).max(axis=2) > 0).mean() > 0.01
    np.testing.assert_array_equal(from_scene, from_stage)
    code, image = _render_cli(tmp_path, tmp_path / "small.usda", "missing", "--frame", "99")
    assert code == 2 and image is None


def test_cli_camera_cs184_is_the_fixed_initial_view_that_a_falling_cloth_leaves(tmp_path):
    import argparse
    import json

    from warpcloth.apps.render_cli import add_render_arguments

    parser = argparse.ArgumentParser()
    add_render_arguments(parser)
    (camera_option,) = [a for a in parser._actions if "--camera" in a.option_strings]
    for words in ("CS184's initial", "fixed", "leave the frame", "EX,EY,EZ[,TX,TY,TZ[,FOV]]", "sphere fit"):
        assert words in camera_option.help, words
    # Undamped and free, the cloth falls about 2 units in 60 frames: out of CS184's initial view, in the default one.
    scene_path = tmp_path / "falling.json"
    scene_path.write_text(json.dumps(render_scene(n=6, orientation=0).with_cloth(damping=0.0).to_dict()))
    background = round(0.25 * 255)
    drawn = {}
    for camera in ("cs184", None):
        extra = ("--frame", "60") + (("--camera", camera) if camera else ())
        code, image = _render_cli(tmp_path, scene_path, f"falling_{camera}", *extra)
        assert code == 0
        drawn[camera] = (np.abs(image.astype(int) - background).max(axis=2) > 0).mean()
    assert drawn["cs184"] == 0.0 and drawn[None] > 0.05
    code, first = _render_cli(tmp_path, scene_path, "first", "--frame", "0", "--camera", "cs184")
    assert code == 0 and (np.abs(first.astype(int) - background).max(axis=2) > 0).mean() > 0.05


def test_study_writes_every_sheet(tmp_path):
    from importlib.resources import files

    from PIL import Image

    from warpcloth import load_scene
    from warpcloth.apps.study import SHEETS, run_study

    # The shipped scenes on a 6 x 6 grid, a few frames each: every sheet is built, quickly.
    small = {}
    for name, pins in (("pinned2", [[0, 0], [5, 0]]), ("sphere", []), ("selfCollision", [])):
        scene = load_scene(files("warpcloth.scenes").joinpath(f"{name}.json"))
        small[name] = scene.with_cloth(num_width_points=6, num_height_points=6, pinned=pins)
    paths = run_study(
        tmp_path, frames=3, size=(48, 36), self_collision_frames=(1, 2, 3), scenes=small, damping_frames=(1, 3)
    )
    assert [os.path.basename(p) for p in paths] == [f"{s}.png" for s in SHEETS]
    for path in paths:
        image = np.asarray(Image.open(path))
        assert image.shape[0] > 36 and image.shape[1] > 48 and image.std() > 5


def _inside(camera: Camera, points: np.ndarray, size: tuple[int, int]) -> bool:
    pixels = camera.project(np.asarray(points, dtype=float).reshape(-1, 3), size)
    return bool(((pixels >= 0) & (pixels <= size)).all())


def test_row_camera_frames_the_union_of_two_different_cloths():
    from warpcloth.apps.study import Panel, row_camera

    scene = render_scene(sphere=True)
    flat = flat_positions(12, vertical=False, level=1.0)  # spread out above the sphere
    hanging = flat_positions(12, vertical=True, level=0.5) * [0.6, 1.0, 1.0] - [0.0, 0.9, 0.0]  # narrow and low
    panels = [Panel(scene, flat), Panel(scene, hanging)]
    size, aspect = (400, 300), 4.0 / 3.0
    camera = row_camera(panels, aspect)
    assert row_camera(panels[::-1], aspect) == camera
    sphere_box = np.array(scene.sphere.origin) + scene.sphere.radius * np.array([[-1, -1, -1], [1, 1, 1]])
    for points in (flat, hanging, sphere_box):
        assert _inside(camera, points, size)
    # Each cloth alone is framed nearer; the row's camera is the one that fits both.
    alone = [row_camera([p], aspect) for p in panels]
    distance = {c: np.linalg.norm(np.subtract(c.eye, c.target)) for c in (camera, *alone)}
    assert all(distance[c] < distance[camera] for c in alone) and alone[0] != alone[1]
    assert not _inside(alone[0], hanging, size) and not _inside(alone[1], flat, size)
    # As near as it can be: without a sphere the outermost point lies on the margin (1.08) of the frame.
    bare = render_scene()
    fitted = row_camera([Panel(bare, flat), Panel(bare, hanging)], aspect)
    ndc = np.abs(fitted.project(np.concatenate([flat, hanging]), size) / np.array(size) * 2.0 - 1.0)
    assert ndc.max() == pytest.approx(1.0 / 1.08, abs=1e-6)
    # A panel that does not draw its cloth does not widen the row.
    assert row_camera([Panel(scene, flat), Panel(scene, hanging, options={"draw_cloth": False})], aspect) == alone[0]


def test_study_panels_of_a_row_share_one_camera(tmp_path, monkeypatch):
    from importlib.resources import files

    from warpcloth import load_scene
    from warpcloth.apps import render
    from warpcloth.apps.render import sheet
    from warpcloth.apps.render.camera import framing_camera
    from warpcloth.apps.study import SHEETS, run_study

    # Every panel rendered is recorded; a sheet receives the record numbers in its layout instead of images.
    calls, sheets = [], []

    def fake_render(scene, positions, shader="phong", size=(800, 600), camera=None, **options):
        camera = camera if camera is not None else framing_camera(scene, positions)  # render_frame's default
        calls.append((camera, np.asarray(positions), options.get("draw_cloth", True), tuple(size)))
        return len(calls) - 1

    def fake_sheet(title, panels, *args, **kwargs):
        sheets.append([list(row) for row in panels])
        return np.zeros((4, 4, 3), dtype=np.uint8)

    monkeypatch.setattr(render, "render_frame", fake_render)
    monkeypatch.setattr(sheet, "contact_sheet", fake_sheet)
    small = {}
    for name, pins in (("pinned2", [[0, 0], [5, 0]]), ("sphere", []), ("selfCollision", [])):
        scene = load_scene(files("warpcloth.scenes").joinpath(f"{name}.json"))
        small[name] = scene.with_cloth(num_width_points=6, num_height_points=6, pinned=pins)
    run_study(tmp_path, frames=6, size=(48, 36), self_collision_frames=(1, 2, 3), scenes=small, damping_frames=(2, 6))
    assert len(sheets) == len(SHEETS)
    for name, rows in zip(SHEETS, sheets, strict=True):
        for row in rows:
            cameras = {calls[k][0] for k in row}
            assert len(cameras) == 1, (name, row)
            if name in ("ks", "density", "damping"):
                # Rows that compare parameters or frames: fitted to every cloth of the row, none cut off.
                (camera,) = cameras
                assert all(_inside(camera, calls[k][1], calls[k][3]) for k in row), (name, row)
                assert len({calls[k][1].tobytes() for k in row}) == len(row)  # the cloths do differ
