"""A scene whose cloth is a mesh file runs through the same front doors as a grid: Simulator, loss_and_grad."""

import numpy as np
import pytest

import warpcloth
from warpcloth.diff import Objective
from warpcloth.diff.check import finite_difference_check
from warpcloth.mesh_io import polygon_mesh, write_obj
from warpcloth.mesh_model import build_cloth_mesh, mesh_scene_from_grid
from warpcloth.model import build_grid, grid_triangles
from warpcloth.stability import mesh_stiffness_factor, stiffness_factor

from cases import shipped


def small_pinned2(n: int = 8):
    return shipped("pinned2").with_cloth(num_width_points=n, num_height_points=n, width=(n - 1) / 49,
                                         height=(n - 1) / 49, pinned=[[0, 0], [n - 1, 0]])


def triangle_scene(tmp_path, n: int = 8):
    """The small pinned2 grid as a triangle mesh (CS184's two triangles a cell): other springs than the grid's."""
    grid_scene = small_pinned2(n)
    mesh_scene = mesh_scene_from_grid(grid_scene, tmp_path / "quads.obj")
    grid = build_grid(grid_scene)
    tris = grid_triangles(n, n)
    path = tmp_path / "triangles.obj"
    write_obj(path, polygon_mesh(grid.rest_positions, np.full(len(tris), 3), tris.ravel()))
    data = mesh_scene.to_dict()
    data["cloth"] = {**data["cloth"], "mesh": str(path), "mass": "area"}
    return warpcloth.parse_scene(data, source="triangles")


def test_a_mesh_scene_steps_its_mesh_without_being_told(tmp_path):
    grid_scene = small_pinned2(10)
    mesh_scene = mesh_scene_from_grid(grid_scene, tmp_path / "grid.obj")
    grid = warpcloth.Simulator(grid_scene, precision="float64").rollout(4)
    mesh = warpcloth.Simulator(mesh_scene, precision="float64").rollout(4)
    assert np.abs(grid - grid[0]).max() > 1e-3  # it moved
    assert np.abs(mesh - grid).max() < 1e-12


def test_the_stability_bound_of_a_mesh_holds_the_grid_s_exact_limit(tmp_path):
    # Gershgorin's bound on a CS184 grid as a mesh: never below the exact plane-wave factor (8 for all springs).
    grid_scene = small_pinned2(10)
    mesh_scene = mesh_scene_from_grid(grid_scene, tmp_path / "grid.obj")
    assert stiffness_factor(grid_scene) == pytest.approx(8.0, rel=1e-3)
    assert stiffness_factor(mesh_scene) == pytest.approx(2 * (8 + 4 * 0.2), rel=1e-9)  # an interior vertex
    assert mesh_scene.cloth.mass_per_point == pytest.approx(grid_scene.cloth.mass_per_point, rel=1e-12)
    without_bending = mesh_stiffness_factor(build_cloth_mesh(mesh_scene), bending=False)
    assert without_bending == pytest.approx(16.0)


def test_loss_and_grad_of_a_triangle_mesh_cloth_match_finite_differences(tmp_path):
    scene = triangle_scene(tmp_path)
    frames = 8
    c = scene.cloth
    truth = scene.with_cloth(ks=0.8 * c.ks, damping=1.5 * c.damping, density=1.2 * c.density)
    target = warpcloth.Simulator(truth, precision="float64").rollout(frames)
    objective = Objective(scene, target, ["ks", "damping", "density"], frames=frames, precision="float64")
    for check in finite_difference_check(objective, rel_steps=(1e-5,)):
        assert check.tape != 0.0
        assert check.rel_error < 1e-4, check
