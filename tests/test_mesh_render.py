"""Rendering mesh cloths and mesh colliders: the images checked against the grid renderer and geometry in NumPy.

A CS184 grid given as a quad mesh is the same surface, so every shader must draw it as it draws the grid; the
other tests check what only a mesh has: UVs per face corner, the planar fallback of a mesh without UVs, collider
normals kept sharp across creases, colliders posed at their frame, and framing that takes colliders in.
Small single-sampled images, offscreen through EGL (Mesa's llvmpipe without a GPU), as tests/test_render.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from cases import flat_positions, render_scene
from test_render import SIZE, _render_cli, mask
from test_render import render as render_small

from warpcloth import parse_scene
from warpcloth.apps.render import Camera, render_frame
from warpcloth.apps.render.camera import default_camera, framing_camera
from warpcloth.apps.render.meshes import (
    collider_surface,
    mesh_cloth_surface,
    planar_uvs,
    surface_mesh,
)
from warpcloth.apps.render.renderer import SHADERS, SPRING_COLORS
from warpcloth.apps.render.textures import checker
from warpcloth.mesh_colliders import collider_geometry
from warpcloth.mesh_io import polygon_mesh, write_obj
from warpcloth.mesh_model import grid_quad_mesh
from warpcloth.model import build_grid

N = 12
FRONT = Camera(eye=(0.5, 0.5, 2.0), target=(0.5, 0.5, 0.0))


def render(scene, positions, shader="phong", camera=FRONT, **options) -> np.ndarray:
    """tests/test_render.py's small single-sampled image on black, from the front by default."""
    return render_small(scene, positions, shader, camera, **options)


def mesh_scene(folder, mesh, name: str = "cloth.obj", **extra):
    """The render tests' grid scene with its cloth replaced by ``mesh`` (a PolygonMesh written as OBJ)."""
    write_obj(folder / name, mesh)
    data = render_scene(N).to_dict()
    c = data["cloth"]
    cloth = {k: c[k] for k in ("ks", "density", "damping", "thickness")}
    data["cloth"] = {"mesh": name, **cloth, "mass": "uniform"}
    data.update(extra)
    return parse_scene(data, source=str(folder / "scene.json"), base_dir=folder)


def grid_as_mesh(folder, uvs: bool = True):
    grid = build_grid(render_scene(N))
    quads = grid_quad_mesh(grid)
    mesh = quads if uvs else polygon_mesh(quads.points, quads.face_counts, quads.face_indices)
    return mesh_scene(folder, mesh)


def bent(n: int = N) -> np.ndarray:
    """The vertical test cloth bent into a wave along x, so that shading varies across it."""
    p = flat_positions(n, True)
    p[:, 2] = 0.12 * np.sin(2.0 * np.pi * p[:, 0])
    return p


# -- the grid as a mesh draws as the grid -------------------------------------------------------------------------


@pytest.mark.parametrize("shader", SHADERS)
def test_the_grid_as_a_quad_mesh_renders_as_the_grid(tmp_path, shader):
    grid_scene, meshed = render_scene(N), grid_as_mesh(tmp_path)
    positions = bent()
    options = {"height_scale": 0.01} if shader == "displacement" else {}
    grid_image = render(grid_scene, positions, shader, **options).astype(int)
    mesh_image = render(meshed, positions, shader, **options).astype(int)
    assert mask(grid_image).mean() > 0.2
    # The same triangles, normals and UVs, each triangle's corners in another order (the rasteriser may decide a
    # pixel on a shared edge the other way). The grid's dP/du comes from finite differences along its rows and the
    # mesh's from each triangle's edges: where bump mapping reads them they differ slightly on the bent cloth.
    bumped = shader in ("bump", "displacement")
    differs = np.abs(grid_image - mesh_image).max(axis=2) > (2 if bumped else 0)
    assert differs.mean() < (0.02 if bumped else 0.001), differs.mean()


def test_a_mesh_without_uvs_gets_the_planar_projection(tmp_path):
    # Flat in the xy-plane: projected along z, u = x and v = y, which are the grid's own UVs on the unit square.
    squares, colors = 4, ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    texture = checker(256, squares, colors)
    plain = grid_as_mesh(tmp_path, uvs=False)
    assert plain.cloth.geometry.uvs is None and plain.cloth.geometry.corner_uvs is None
    image = render(plain, flat_positions(N, True), "texture", texture=texture)
    np.testing.assert_array_equal(image, render(render_scene(N), flat_positions(N, True), "texture", texture=texture))
    for i in range(squares):
        for j in range(squares):
            col, row = FRONT.project(np.array([(j + 0.5) / squares, (i + 0.5) / squares, 0.0]), SIZE).astype(int)
            np.testing.assert_array_equal(image[row, col], np.array(colors[(i + j) % 2]) * 255)


def test_planar_uvs_drop_the_thinnest_axis_and_keep_squares_square():
    points = np.array([[0.0, 5.0, 0.0], [2.0, 5.0, 0.0], [0.0, 5.1, 1.0], [2.0, 5.0, 1.0]])
    np.testing.assert_allclose(planar_uvs(points), [[0.0, 0.0], [1.0, 0.0], [0.0, 0.5], [1.0, 0.5]])


def test_uv_seams_draw_each_side_with_its_own_coordinates(tmp_path):
    # The right half of the cloth's corners take u shifted by one checker square: its squares swap colours there,
    # while the vertices on the middle column, shared by both halves, keep the left half's u in the left cells.
    squares, colors = 4, ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    quads = grid_quad_mesh(build_grid(render_scene(N)))
    corners = np.asarray(quads.face_indices)
    corner_uvs = np.asarray(quads.uvs)[corners].copy()
    right_cell = np.repeat(quads.points[corners].reshape(-1, 4, 3)[:, :, 0].mean(axis=1) > 0.5, 4)
    corner_uvs[right_cell, 0] += 1.0 / squares
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in quads.points.tolist()] + [f"vt {u!r} {v!r}" for u, v in
                                                                            corner_uvs.tolist()]
    lines += ["f " + " ".join(f"{corners[4 * f + k] + 1}/{4 * f + k + 1}" for k in range(4))
              for f in range(len(corners) // 4)]
    (tmp_path / "seam.obj").write_text("\n".join(lines) + "\n")
    data = {"cloth": {"mesh": "seam.obj", "ks": 5000.0, "density": 150.0, "damping": 0.2, "thickness": 0.0095}}
    scene = parse_scene(data, source=str(tmp_path / "scene.json"), base_dir=tmp_path)
    assert scene.cloth.geometry.uvs is None and scene.cloth.geometry.corner_uvs is not None
    image = render(scene, scene.cloth.geometry.points, "texture", texture=checker(256, squares, colors))
    # Grid point (x, y) sits at (x / 11, y / 11, 0) on the unit square: squares of a quarter are 2.75 cells wide.
    for i in range(squares):
        for j in range(squares):
            x, y = (j + 0.5) / squares, (i + 0.5) / squares
            if abs(x - 0.5) < 0.15:
                continue  # the cells at the seam mix both
            col, row = FRONT.project(np.array([x, y, 0.0]), SIZE).astype(int)
            np.testing.assert_array_equal(image[row, col], np.array(colors[(i + j + (x > 0.5)) % 2]) * 255)


def test_surface_mesh_splits_vertices_only_at_seams_and_creases():
    square = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = square[:, :2][tris]
    assert len(surface_mesh(square, tris, uvs).positions) == 4
    seamed = uvs.copy()
    seamed[1] += 0.5  # the second triangle's corners elsewhere in the texture: its vertices drawn twice
    mesh = surface_mesh(square, tris, seamed)
    assert len(mesh.positions) == 6
    np.testing.assert_allclose(mesh.dp_du, np.tile([1.0, 0.0, 0.0], (6, 1)), atol=1e-6)
    np.testing.assert_allclose(mesh.dp_dv, np.tile([0.0, 1.0, 0.0], (6, 1)), atol=1e-6)
    # Folded at a right angle: one normal each side with a crease below 90 degrees, their mean without one.
    folded = square.copy()
    folded[3] = [0.0, 0.0, -1.0]
    sharp = surface_mesh(folded, tris, uvs, crease_degrees=60.0)
    smooth = surface_mesh(folded, tris, uvs)
    assert len(sharp.positions) == 6 and len(smooth.positions) == 4
    # The second triangle, (0, 0, 0), (1, 1, 0), (0, 0, -1), faces (-1, 1, 0) / sqrt(2): 90 degrees from the first.
    half = np.float32(np.sqrt(0.5))
    assert {tuple(np.round(n, 6)) for n in sharp.normals} == {(0.0, 0.0, 1.0), (np.round(-half, 6), np.round(half, 6),
                                                                                0.0)}
    # Smooth: the area-weighted mean at the two shared vertices, (0, 0, 1) * 1/2 + (-1, 1, 0) / sqrt(2) * sqrt(2)/2.
    np.testing.assert_allclose(smooth.normals[0], np.array([-1.0, 1.0, 1.0]) / np.sqrt(3.0), atol=1e-6)


def test_mesh_cloth_surface_refuses_positions_of_another_mesh(tmp_path):
    scene = grid_as_mesh(tmp_path)
    with pytest.raises(ValueError, match=r"positions: must have shape \(144, 3\) for the mesh cloth's 144 vertices"):
        mesh_cloth_surface(flat_positions(N - 1, True), scene.cloth.geometry)
    with pytest.raises(ValueError, match="mesh cloth of 144 vertices"):
        render(scene, flat_positions(N - 1, True))


def test_wireframe_of_a_triangle_mesh_draws_its_bending_springs(tmp_path):
    # Each quad split in two: the triangle rule's bending springs join the vertices opposite each shared edge.
    quads = grid_quad_mesh(build_grid(render_scene(N)))
    corners = np.asarray(quads.face_indices).reshape(-1, 4)
    tris = np.concatenate([corners[:, [0, 1, 2]], corners[:, [0, 2, 3]]])
    scene = mesh_scene(tmp_path, polygon_mesh(quads.points, np.full(len(tris), 3), tris.ravel(), uvs=quads.uvs))
    rgb = {kind: tuple(np.round(np.array(c) * 255).astype(int)) for kind, c in SPRING_COLORS.items()}
    for kind in ("structural", "bending"):
        image = render(scene, flat_positions(N, True), "wireframe", springs=(kind,))
        assert {tuple(c) for c in np.unique(image[mask(image)], axis=0)} == {rgb[kind]}
        assert mask(image).mean() > 0.05
    assert not mask(render(scene, flat_positions(N, True), "wireframe", springs=("shearing",))).any()


# -- mesh colliders ---------------------------------------------------------------------------------------------

CUBE_QUADS = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]


def cube_scene(folder, **collider):
    corners = np.array([(x, y, z) for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)]) * 0.4 + 0.3
    write_obj(folder / "cube.obj", polygon_mesh(corners, [4] * 6, np.ravel(CUBE_QUADS)))
    data = render_scene(N).to_dict()
    data["meshes"] = [{"mesh": "cube.obj", "friction": 0.3, **collider}]
    return parse_scene(data, source=str(folder / "scene.json"), base_dir=folder)


def test_a_box_collider_shows_three_flat_faces(tmp_path):
    # Seen from a corner: three faces, each one colour (its normal, as the normal shader writes it), because the
    # normals break across the box's edges instead of bending round its corners.
    scene = cube_scene(tmp_path)
    camera = Camera(eye=(1.8, 1.7, 1.9), target=(0.5, 0.5, 0.5))
    image = render(scene, flat_positions(N, True), "normal", camera, draw_cloth=False)
    pixels = image[mask(image)].astype(float)
    expected = (np.eye(3) * 0.5 + 0.5) * 255  # the +x, +y and +z faces
    distance = np.abs(pixels[:, None, :] - expected[None]).max(axis=2)  # (pixels, faces)
    assert (distance.min(axis=1) <= 2.0).all()  # every pixel is one face's normal, to interpolation's rounding
    share = np.bincount(distance.argmin(axis=1), minlength=3) / len(pixels)
    assert (share > 0.2).all(), share


def test_moving_colliders_are_drawn_where_they_are_at_the_frame(tmp_path):
    scene = cube_scene(tmp_path, keyframes=[{"frame": 0}, {"frame": 10, "translate": [0.0, 1.0, 0.0]}])
    camera = Camera(eye=(0.5, 1.0, 3.5), target=(0.5, 1.0, 0.5))
    below, above = (camera.project(np.array([0.5, y, 0.5]), SIZE).astype(int) for y in (0.5, 1.5))
    for frame, (on, off) in ((0, (below, above)), (10, (above, below)), (40, (above, below))):
        image = render(scene, flat_positions(N, True), camera=camera, draw_cloth=False, frame=frame)
        assert mask(image)[on[1], on[0]] and not mask(image)[off[1], off[0]], frame


@pytest.mark.parametrize("shader", SHADERS)
def test_every_shader_draws_mesh_colliders(tmp_path, shader):
    scene = cube_scene(tmp_path)
    camera = Camera(eye=(1.8, 1.7, 1.9), target=(0.5, 0.5, 0.5))
    image = render(scene, flat_positions(N, True, -5.0), shader, camera)
    centre = camera.project(np.array([0.5, 0.5, 0.5]), SIZE).astype(int)
    assert mask(image)[centre[1], centre[0]]
    assert 0.05 < mask(image).mean() < 0.6


def test_colliders_are_drawn_inside_themselves_and_framed(tmp_path):
    scene = cube_scene(tmp_path)
    geometry = collider_geometry(scene.meshes[0])
    drawn = collider_surface(geometry, inset=0.01).positions
    assert np.abs(np.abs(drawn - 0.5) - 0.2).max() < 0.01 and (np.abs(drawn - 0.5) < 0.2).all()
    far = render_scene(N).with_cloth(width=0.1, height=0.1)
    data = far.to_dict()
    data["meshes"] = [m.to_dict() for m in scene.meshes]
    with_cube = parse_scene(data)
    tiny = flat_positions(N, True) * 0.1
    camera = framing_camera(with_cube, tiny)
    for p in (tiny, geometry.points_at(0)):
        pixels = camera.project(p, SIZE)
        assert ((pixels >= 0) & (pixels <= SIZE)).all()
    assert framing_camera(far, tiny) != camera


def test_cs184_camera_of_a_mesh_cloth_is_the_grids(tmp_path):
    meshed = grid_as_mesh(tmp_path)
    grid_camera = default_camera(render_scene(N))
    np.testing.assert_allclose(default_camera(meshed).eye, grid_camera.eye, atol=1e-12)
    np.testing.assert_allclose(default_camera(meshed).target, grid_camera.target, atol=1e-12)


# -- the command line -------------------------------------------------------------------------------------------


def test_a_mesh_scene_stage_renders_as_its_frame(tmp_path):
    # A stage written from a mesh scene (points in the cloth's own frame under its transform) draws the frame it
    # holds, the collider included, as the scene would.
    from warpcloth import write_usd

    scene = cube_scene(tmp_path)
    data = scene.to_dict()
    quads = grid_quad_mesh(build_grid(render_scene(N)))
    write_obj(tmp_path / "cloth.obj", quads)
    data["cloth"] = {"mesh": "cloth.obj", "ks": 5000.0, "density": 150.0, "damping": 0.2, "thickness": 0.0,
                     "transform": {"translate": [0.0, 0.0, 0.8], "rotate": [0.0, 20.0, 0.0]}}
    (tmp_path / "scene.json").write_text(json.dumps(data))
    meshed = parse_scene(data, source=str(tmp_path / "scene.json"))
    rest = meshed.cloth.geometry.points
    traj = np.stack([rest, rest + [0.0, -0.1, 0.0], bent() @ np.diag([1.0, 1.0, 0.5]) + [0.0, -0.2, 0.8]])
    write_usd(tmp_path / "out.usda", meshed, traj)
    code, from_stage = _render_cli(tmp_path, tmp_path / "out.usda", "stage", "--frame", "2")
    assert code == 0
    from warpcloth.usd import read_trajectory

    back = read_trajectory(tmp_path / "out.usda")
    np.testing.assert_allclose(back.points, traj, atol=1e-6)
    direct = render_frame(meshed, back.points[2], "phong", size=(96, 72), samples=0, frame=2)
    np.testing.assert_array_equal(from_stage, direct)
    assert (np.abs(direct.astype(int) - round(0.25 * 255)).max(axis=2) > 0).mean() > 0.05


STAGE_SCENE = """#usda 1.0
(
    upAxis = "Y"
    metersPerUnit = 1
)
def Xform "World"
{{
    def Mesh "Cloth"
    {{
        point3f[] points = {points}
        int[] faceVertexCounts = {counts}
        int[] faceVertexIndices = {indices}
        custom bool warpcloth:cloth = true
        custom double warpcloth:ks = 5000
        custom double warpcloth:density = 150
        custom double warpcloth:damping = 0.2
        custom double warpcloth:thickness = 0
    }}
}}
"""


def test_a_stage_that_is_a_scene_is_simulated_and_rendered(tmp_path):
    # No simulation in it, only marked prims: render simulates it to the frame, as it does a scene file.
    from warpcloth import Simulator, load_scene

    quads = grid_quad_mesh(build_grid(render_scene(6, orientation=0)))
    text = STAGE_SCENE.format(points=[tuple(p) for p in quads.points.tolist()], counts=quads.face_counts.tolist(),
                              indices=quads.face_indices.tolist())
    (tmp_path / "stage.usda").write_text(text)
    code, image = _render_cli(tmp_path, tmp_path / "stage.usda", "stage", "--frame", "2")
    assert code == 0
    scene = load_scene(tmp_path / "stage.usda")
    positions = Simulator(scene).rollout(2)[-1]
    assert positions[:, 1].max() < 1.0  # it fell
    expected = render_frame(scene, positions, "phong", size=(96, 72), samples=0, camera=framing_camera(scene,
                                                                                                      positions))
    np.testing.assert_array_equal(image, expected)
