"""Checks of the NumPy oracle itself, against hand-computed numbers and physical invariants.

If the oracle is wrong, every Warp-vs-oracle test is meaningless, so these tests use no Warp at all.
"""

from pathlib import Path

import numpy as np
import pytest

import oracle
from warpcloth.scene import load_scene, parse_scene

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def make_scene(sphere=None, plane=None, simulation=None, **cloth):
    """A small scene; defaults give a 3 x 1 line of unit-mass points spaced 1 apart, all extras off."""
    base = dict(
        width=2.0, height=1.0, num_width_points=3, num_height_points=1, thickness=0.0, orientation=0,
        enable_structural=True, enable_shearing=True, enable_bending=True, damping=0.0, density=1.5,
        ks=100.0, pinned=[],
    )  # mass = width * height * density / N = 2 * 1 * 1.5 / 3 = 1 kg
    base.update(cloth)
    data = {"cloth": base, "simulation": {"self_collision": False, **(simulation or {})}}
    if sphere is not None:
        data["sphere"] = sphere
    if plane is not None:
        data["plane"] = plane
    return parse_scene(data)


def test_grid_positions():
    s = make_scene(num_width_points=3, num_height_points=2, width=2.0, height=1.0)
    x = oracle.grid_positions(s)
    np.testing.assert_allclose(x[4], [1.0, 1.0, 1.0])  # (x=1, y=1) -> index 4, horizontal: y = 1, z = row
    v = oracle.grid_positions(make_scene(orientation=1, num_height_points=2))
    np.testing.assert_allclose(v[4, :2], [1.0, 1.0])
    assert np.all(np.abs(v[:, 2]) <= 0.001) and len(np.unique(v[:, 2])) == 6


def test_spring_order_and_counts():
    s = make_scene(num_width_points=3, num_height_points=3, width=2.0, height=2.0)
    a, b, kind, _ = springs = oracle.build_springs(s, oracle.grid_positions(s))
    S, SH, B = oracle.STRUCTURAL, oracle.SHEARING, oracle.BENDING
    mine = lambda i: [(int(bb), int(k)) for aa, bb, k in zip(a, b, kind) if aa == i]  # noqa: E731
    assert mine(4) == [(3, S), (1, S), (0, SH), (2, SH)]  # centre: no room for bending springs
    assert mine(8) == [(7, S), (5, S), (4, SH), (6, B), (2, B)]  # (x+1, y-1) does not exist
    np.testing.assert_allclose(springs[3][kind == SH], np.sqrt(2.0))
    nw, nh = 5, 4
    s = make_scene(num_width_points=nw, num_height_points=nh)
    kind = oracle.build_springs(s, oracle.grid_positions(s))[2]
    assert np.sum(kind == S) == (nw - 1) * nh + nw * (nh - 1)
    assert np.sum(kind == SH) == 2 * (nw - 1) * (nh - 1)
    assert np.sum(kind == B) == (nw - 2) * nh + nw * (nh - 2)


def test_spring_forces_by_hand():
    # Points at x = 0, 1, 2; move the last to 2.5. Structural 2-1: stretch 0.5 * ks 100 = 50 N.
    # Bending 2-0: rest 2, length 2.5, stretch 0.5 * 0.2 * 100 = 10 N. Structural 1-0 unstretched.
    s = make_scene()
    x0 = oracle.grid_positions(s)
    springs = oracle.build_springs(s, x0)
    x = x0.copy()
    x[2, 0] = 2.5
    f = oracle.spring_forces(s, x, springs)
    np.testing.assert_allclose(f, [[10.0, -9.8, 0], [50.0, -9.8, 0], [-60.0, -9.8, 0]], atol=1e-12)
    f = oracle.spring_forces(s.with_cloth(enable_bending=False), x, springs)
    np.testing.assert_allclose(f[:, 0], [0.0, 50.0, -50.0], atol=1e-12)


def test_spring_forces_conserve_momentum():
    # Newton's third law: spring forces cancel in the sum, leaving only total gravity.
    s = make_scene(num_width_points=6, num_height_points=5)
    x0 = oracle.grid_positions(s)
    springs = oracle.build_springs(s, x0)
    x = x0 + np.random.default_rng(1).normal(scale=0.05, size=x0.shape)
    total = oracle.spring_forces(s, x, springs).sum(axis=0)
    np.testing.assert_allclose(total, len(x) * s.cloth.mass_per_point * np.array([0, -9.8, 0]), atol=1e-9)


@pytest.mark.parametrize("damping", [0.0, 0.2, 5.0])
def test_free_fall_matches_closed_form(damping):
    # x_{n+1} = x_n + c (x_n - x_{n-1}) + a, with x_{-1} = x_0 and a = g dt^2: the displacement
    # d_k = x_k - x_{k-1} = a (1 - c^k) / (1 - c), so x_n - x_0 = a / (1 - c) * (n - c (1 - c^n) / (1 - c)).
    s = make_scene(damping=damping, enable_structural=False, enable_shearing=False, enable_bending=False)
    n = 200
    a = -9.8 * s.simulation.dt**2
    c = 1.0 - damping / 100.0
    drop = a * n * (n + 1) / 2 if c == 1.0 else a / (1 - c) * (n - c * (1 - c**n) / (1 - c))
    x = oracle.rollout(s, n)
    np.testing.assert_allclose(x[:, 1] - 1.0, drop, rtol=1e-9)
    np.testing.assert_allclose(x[:, [0, 2]], oracle.grid_positions(s)[:, [0, 2]])


def test_pins_never_move():
    s = load_scene(SCENES / "pinned2.json")
    x0 = oracle.grid_positions(s)
    x = oracle.rollout(s, 20)
    pins = list(s.cloth.pinned_indices)
    np.testing.assert_array_equal(x[pins], x0[pins])
    assert np.all(np.isfinite(x)) and x[:, 1].min() < 1.0  # the rest of the cloth did fall


def test_sphere_projects_to_surface_without_friction():
    sphere = dict(origin=[0.0, 0.0, 0.0], radius=1.0, friction=0.0)
    s = make_scene(sphere=sphere, pinned=[[2, 0]])
    rough = make_scene(sphere={**sphere, "friction": 0.5}, pinned=[[2, 0]])
    last = np.array([[0.0, 2.0, 0.0], [0.0, 0.0, 3.0], [0.0, 0.1, 0.0]])
    x = np.array([[0.3, 0.4, 0.0], [0.0, 0.0, 2.0], [0.0, 0.0, 0.0]])  # inside, outside, pinned inside
    out = oracle.collide_sphere(s, x, last)
    np.testing.assert_allclose(out[0], [0.6, 0.8, 0.0])  # radially out to the surface
    np.testing.assert_array_equal(out[1:], x[1:])
    # With friction 0.5 the mass only goes half way from its last position to that surface point.
    out = oracle.collide_sphere(rough, x, last)
    np.testing.assert_allclose(out[0], [0.3, 1.4, 0.0])


def test_plane_crossing_lands_just_on_previous_side():
    plane = dict(point=[0.0, 0.0, 0.0], normal=[0.0, 2.0, 0.0], friction=0.0)  # normal normalised on load
    s = make_scene(plane=plane, pinned=[[2, 0]])
    last = np.array([[0.0, 0.1, 0.0], [1.0, -0.1, 0.0], [2.0, 0.1, 0.0]])
    x = np.array([[0.5, -0.05, 0.2], [1.0, 0.3, 0.0], [2.0, -0.1, 0.0]])
    out = oracle.collide_plane(s, x, last)
    np.testing.assert_allclose(out[0], [0.5, 1e-4, 0.2])  # from above: tangential motion kept
    np.testing.assert_allclose(out[1], [1.0, -1e-4, 0.0])  # from below: stays below
    np.testing.assert_array_equal(out[2], x[2])  # pinned
    same_side = np.array([[0.0, 0.05, 0.0], [1.0, -0.5, 0.0], [2.0, 0.1, 0.0]])
    np.testing.assert_array_equal(oracle.collide_plane(s, same_side, last), same_side)


def test_provot_one_pinned_end_moves_free_end_fully():
    s = make_scene(num_width_points=2, width=1.0, density=2.0, pinned=[[0, 0]])
    x0 = oracle.grid_positions(s)
    springs = oracle.build_springs(s, x0)
    x = x0.copy()
    x[1] = x0[0] + [1.2, 1.6, 0.0]  # length 2 = 2 * rest, direction (0.6, 0.8)
    out = oracle.provot(s, x, springs)
    np.testing.assert_array_equal(out[0], x0[0])
    np.testing.assert_allclose(out[1], x0[0] + 1.1 * np.array([0.6, 0.8, 0.0]))


def test_provot_both_free_split_evenly():
    s = make_scene(num_width_points=2, width=1.0, density=2.0)
    x0 = oracle.grid_positions(s)
    x = x0.copy()
    x[1, 0] = 3.0  # length 3, rest 1: excess 1.9, 0.95 each
    out = oracle.provot(s, x, oracle.build_springs(s, x0))
    np.testing.assert_allclose(out[:, 0], [0.95, 2.05])


def test_provot_averages_corrections():
    # Ends pinned, the middle lifted by h: both structural springs are over-stretched by the same excess e
    # and pull it back along y by e * h / L each. The mean gives e * h / L (the sum would give twice that).
    s = make_scene(pinned=[[0, 0], [2, 0]])
    x0 = oracle.grid_positions(s)
    x = x0.copy()
    h = 1.0
    x[1, 1] += h
    L = np.sqrt(1 + h * h)
    e = L - 1.1
    out = oracle.provot(s, x, oracle.build_springs(s, x0))
    np.testing.assert_allclose(out[1], x[1] - [0.0, e * h / L, 0.0])
    np.testing.assert_array_equal(out[[0, 2]], x0[[0, 2]])


def test_self_collision_pushes_apart_symmetrically():
    # Two masses 0.01 apart with thickness 0.01 (reach 0.02): each moves by 0.01 / simulation_steps outward.
    s = make_scene(num_width_points=2, width=0.01, density=200.0, thickness=0.01, simulation=dict(self_collision=True))
    x = oracle.grid_positions(s)
    out = oracle.self_collision(s, x)
    steps = s.simulation.simulation_steps
    np.testing.assert_allclose(out[:, 0], [-0.01 / steps, 0.01 + 0.01 / steps])
    np.testing.assert_array_equal(oracle.self_collision(s.with_simulation(self_collision=False), x), x)
    pinned = s.with_cloth(pinned=[[0, 0]])
    np.testing.assert_allclose(oracle.self_collision(pinned, x)[:, 0], [0.0, 0.01 + 0.01 / steps])


def test_step_returns_pre_step_positions_as_last():
    s = load_scene(SCENES / "sphere.json").with_cloth(num_width_points=8, num_height_points=8)
    x = oracle.grid_positions(s)
    springs = oracle.build_springs(s, x)
    x1, last = oracle.step(s, x, x, springs)
    np.testing.assert_array_equal(last, x)
    assert not np.array_equal(x1, x)


def test_self_collision_matches_naive_loop():
    s = make_scene(num_width_points=10, num_height_points=10, width=0.05, height=0.05, thickness=0.01,
                   pinned=[[0, 0]], simulation=dict(self_collision=True))
    x = oracle.grid_positions(s) + np.random.default_rng(2).normal(scale=0.01, size=(100, 3))
    want = x.copy()
    for p in range(1, 100):  # point 0 is pinned
        pushes = [(0.02 - np.linalg.norm(x[p] - q)) * (x[p] - q) / np.linalg.norm(x[p] - q)
                  for q in x if 0 < np.linalg.norm(x[p] - q) < 0.02]
        if pushes:
            want[p] += np.mean(pushes, axis=0) / s.simulation.simulation_steps
    np.testing.assert_allclose(oracle.self_collision(s, x, chunk=7), want, rtol=0, atol=1e-15)
