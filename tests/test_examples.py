"""The shipped mesh examples (scenes/examples/): their files are what their generator writes, they load as scenes,
start clear of their colliders, and step; the slow test runs each to its gallery frame and checks the drape.

Inside a closed collider is decided here independently of the solver, by ray parity in NumPy float64 along three
skew rays (majority vote), against the collider's triangles.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from warpcloth import Simulator, load_scene
from warpcloth.mesh_colliders import collider_geometry
from warpcloth.scene import MeshCloth
from warpcloth.stability import scene_warnings

EXAMPLES = Path(__file__).resolve().parent.parent / "scenes" / "examples"
SCENES = ("tablecloth", "torus_drape", "skirt")
RAYS = np.array([[0.13, 1.0, 0.29], [-0.31, 0.17, 1.0], [1.0, -0.23, 0.11]])


def generator():
    spec = importlib.util.spec_from_file_location("make_meshes", EXAMPLES / "make_meshes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def inside(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(P,) bool: whether each point is inside the closed triangle mesh, by the parity of ray crossings.

    Each ray's candidate triangles are those whose shadow along the ray covers the point's: triangles and points
    are projected onto the plane across the ray and binned in a grid of cells about a triangle's size."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    votes = np.zeros(len(points), dtype=int)
    for ray in RAYS / np.linalg.norm(RAYS, axis=1, keepdims=True):
        across = np.linalg.svd(ray[None])[2][1:]  # two unit vectors across the ray
        corners = np.stack([a, b, c], axis=1) @ across.T  # (T, 3, 2)
        lo, hi = corners.min(axis=1), corners.max(axis=1)
        cell = float(np.median(hi - lo)) + 1e-12
        origin = lo.min(axis=0)
        first, last = np.floor((lo - origin) / cell).astype(int), np.floor((hi - origin) / cell).astype(int)
        cells = last.max(axis=0) + 1  # along each of the two directions
        pairs = [(i * cells[1] + j, t) for t in range(len(triangles))
                 for i in range(first[t, 0], last[t, 0] + 1) for j in range(first[t, 1], last[t, 1] + 1)]
        keys, tris = np.array(pairs).T
        order = np.argsort(keys, kind="stable")
        keys, tris = keys[order], tris[order]
        q = np.floor((points @ across.T - origin) / cell).astype(int)
        valid = ((q >= 0) & (q < cells)).all(axis=1)
        point_key = np.where(valid, q[:, 0] * cells[1] + q[:, 1], -1)
        start, stop = np.searchsorted(keys, point_key), np.searchsorted(keys, point_key, side="right")
        count = np.where(valid, stop - start, 0)
        which = np.repeat(np.arange(len(points)), count)
        tri = tris[np.repeat(start, count) + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)]
        h = np.cross(ray, e2[tri])
        det = np.einsum("ij,ij->i", e1[tri], h)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s_ = points[which] - a[tri]
        u = np.einsum("ij,ij->i", s_, h) * inv
        qv = np.cross(s_, e1[tri])
        v = (qv @ ray) * inv
        t = np.einsum("ij,ij->i", qv, e2[tri]) * inv
        hit = ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 0.0)
        votes += np.bincount(which[hit], minlength=len(points)) % 2
    return votes >= 2


def test_the_example_files_are_what_the_generator_writes():
    files = generator().scene_files()
    shipped = sorted(p.name for p in EXAMPLES.iterdir() if p.suffix in (".obj", ".json"))
    assert sorted(files) == shipped
    for name, text in files.items():
        assert (EXAMPLES / name).read_text(encoding="utf-8") == text, name


def test_the_inside_test_finds_the_inside_of_a_capsule():
    points, faces = generator().capsule((0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.2, segments=16)
    tris = np.array([t for f in faces for t in [[f[0], f[k], f[k + 1]] for k in range(1, len(f) - 1)]])
    probes = np.array([[0.0, 0.5, 0.0], [0.15, 1.1, 0.0], [0.25, 0.5, 0.0], [0.0, 1.25, 0.0], [0.0, -0.15, 0.05]])
    np.testing.assert_array_equal(inside(probes, points, tris), [True, True, False, False, True])


@pytest.mark.parametrize("name", SCENES)
def test_each_example_loads_clear_of_its_colliders(name):
    scene = load_scene(EXAMPLES / f"{name}.json")
    assert isinstance(scene.cloth, MeshCloth) and 1000 <= scene.cloth.num_points <= 5000
    assert scene.cloth.mass == "area" and scene.plane is not None and len(scene.meshes) == 1
    cloth = scene.cloth.geometry.points
    geometry = collider_geometry(scene.meshes[0])
    assert geometry.closed and not geometry.moving
    assert not inside(cloth, geometry.points_at(0), geometry.triangles.astype(np.int64)).any()
    assert cloth[:, 1].min() > scene.plane.point[1]


@pytest.mark.parametrize("name", SCENES)
def test_each_example_steps(name):
    # Two frames: falling freely at first, every mass still outside the collider.
    scene = load_scene(EXAMPLES / f"{name}.json")
    traj = Simulator(scene).rollout(2)
    assert np.isfinite(traj).all()
    drop = scene.cloth.geometry.points[:, 1] - traj[-1][:, 1]
    g, t = 9.8, 2.0 / scene.simulation.frames_per_sec
    assert 0.5 * 0.5 * g * t**2 < np.median(drop) < 0.5 * g * t**2 * 1.01  # about gravity's, damped a little
    geometry = collider_geometry(scene.meshes[0])
    assert not inside(traj[-1], geometry.points_at(2), geometry.triangles.astype(np.int64)).any()


@pytest.mark.parametrize("name", SCENES)
def test_each_example_runs_without_warnings(name):
    assert scene_warnings(load_scene(EXAMPLES / f"{name}.json")) == []


# The gallery frame of each example and what its drape must show there.
GALLERY_FRAMES = {"tablecloth": 150, "torus_drape": 150, "skirt": 240}


@pytest.mark.slow
@pytest.mark.parametrize("name", SCENES)
def test_each_example_drapes_on_its_collider(name):
    scene = load_scene(EXAMPLES / f"{name}.json")
    traj = Simulator(scene).rollout(GALLERY_FRAMES[name])
    geometry = collider_geometry(scene.meshes[0])
    for frame in range(0, len(traj), 10):
        assert not inside(traj[frame], geometry.points_at(frame), geometry.triangles.astype(np.int64)).any(), frame
    p = traj[-1]
    radius = np.hypot(p[:, 0], p[:, 2])
    speed = np.linalg.norm(traj[-1] - traj[-2], axis=1) * scene.simulation.frames_per_sec
    if name == "tablecloth":
        # Lying on the top (y 0.75) within its radius, hanging down its side outside it, above the floor.
        on_top = radius < 0.35
        assert np.abs(p[on_top, 1] - 0.75).max() < 0.01
        assert p[radius > 0.45, 1].max() < 0.75 and p[:, 1].min() > 0.3
    elif name == "torus_drape":
        # Over the ring (its top at y 0.24), sagging into the hole, its corners reaching the floor.
        assert 0.24 < p[:, 1].max() < 0.26
        assert p[radius < 0.1, 1].max() < 0.2
        assert p[:, 1].min() < 0.01
    else:
        # The waist (the last ring of 48 vertices) caught on the hips (their widest at y 0.95), the hem hanging below.
        waist = p[-48:]
        assert 1.0 < waist[:, 1].mean() < 1.15 and p[:48, 1].max() < 0.75
    assert np.median(speed) < 0.05  # come to rest
