"""Hard cases: each states its expected outcome and what it checks.

An outcome is one of: *stable* (finite, and physically plausible by the named checks: no penetration, stretch
bounded, pins fixed, rest reached), *refused* up front with a clear message (``PrecisionError``), or *stopped* at
divergence with a clear message (``DivergenceError`` naming the frame and the cause). No case may return NaN.

Most cases use a 16 x 16 cloth with the mass per point of the 50 x 50 CS184 scenes (0.06 kg at density 150), so
that the stability limits are CS184's while a step costs a tenth; the 200 x 200 case is the CS184 selfCollision
scene refined, for a few frames.
"""

from pathlib import Path

import numpy as np
import pytest

from warpcloth import DivergenceError, PrecisionError, Simulator, load_scene, parse_scene, scene_warnings
from warpcloth.apps.accuracy.sweep import stable_substeps
from warpcloth.model import build_grid
from warpcloth.stability import stable_timestep

SCENES = Path(__file__).resolve().parent.parent / "scenes"
N = 16
CS184_POINTS = 50 * 50


def small(name, n=N, **cloth):
    """A shipped scene on an n x n grid with the 50 x 50 scene's mass per point and thickness-to-spacing ratio."""
    sc = load_scene(SCENES / f"{name}.json")
    c = sc.cloth
    changes = dict(num_width_points=n, num_height_points=n, density=c.density * n * n / CS184_POINTS,
                   thickness=c.thickness * (c.num_width_points - 1) / max(n - 1, 1),
                   pinned=[[x * (n - 1) // 49, y * (n - 1) // 49] for x, y in c.pinned])
    changes.update(cloth)
    return sc.with_cloth(**changes)


def edit(sc, **sections):
    """A copy of the scene with whole sections (cloth, sphere, plane, simulation) updated key by key."""
    data = sc.to_dict()
    for key, values in sections.items():
        data.setdefault(key, {}).update(values)
    return parse_scene(data, source=sc.source)


def max_stretch(sc, trajectory):
    a, b, _, rest = build_grid(sc).spring_list()
    if len(a) == 0:
        return 1.0
    return max(float((np.linalg.norm(f[a] - f[b], axis=1) / rest).max()) for f in trajectory)


def assert_stable(sc, trajectory, stretch=1.3):
    """Finite, pins fixed, and no spring beyond ``stretch`` times its rest length at any frame."""
    assert np.isfinite(trajectory).all()
    pins = list(sc.cloth.pinned_indices)
    assert np.array_equal(trajectory[:, pins], np.repeat(trajectory[:1, pins], len(trajectory), axis=0))
    assert max_stretch(sc, trajectory) < stretch


def close_pairs(x, reach):
    """All pairs (i, j), i < j, of points closer than ``reach``, by cell hashing (linear in the points)."""
    cell = np.floor(x / reach).astype(np.int64)
    cell -= cell.min(0) - 1
    dims = cell.max(0) + 2
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    found_i, found_j = [], []
    for ox in (-1, 0, 1):
        for oy in (-1, 0, 1):
            for oz in (-1, 0, 1):
                other = key + (ox * dims[1] + oy) * dims[2] + oz
                lo = np.searchsorted(sorted_key, other, "left")
                count = np.searchsorted(sorted_key, other, "right") - lo
                i = np.repeat(np.arange(len(x)), count)
                j = order[np.arange(count.sum()) + np.repeat(lo - np.cumsum(count) + count, count)]
                found_i.append(i[i < j])
                found_j.append(j[i < j])
    i, j = np.concatenate(found_i), np.concatenate(found_j)
    d = np.linalg.norm(x[i] - x[j], axis=1)
    near = d < reach
    return i[near], j[near], d[near]


# --- material and timestep ------------------------------------------------------------------------------------


@pytest.mark.parametrize("ks", [1e2, 1e3, 1e4, 1e5, 1e6])
def test_ks_range_is_stable_at_the_predicted_substeps(ks, device):
    # Stable: at CS184's 30 substeps, or the count from the predicted limit where ks needs more (77 for 1e6),
    # any ks from 1e2 to 1e6 stays finite, the pins hold and the Provot constraint keeps the stretch near 1.1.
    sc = small("pinned2", ks=ks)
    sc = sc.with_simulation(simulation_steps=max(30, stable_substeps(sc)))
    assert scene_warnings(sc) == []
    assert_stable(sc, Simulator(sc, device=device).rollout(30))


def test_stiff_cloth_beyond_the_limit_is_warned_and_stops_at_divergence(device):
    # Stopped: ks = 1e6 at CS184's 30 substeps is 2.1x beyond the predicted limit (measured limit: 1.04-1.09x).
    sc = small("pinned2", ks=1e6)
    assert sc.simulation.dt > 2.0 * stable_timestep(sc)
    assert any("stability limit" in w and "substeps per frame" in w for w in scene_warnings(sc))
    with pytest.raises(DivergenceError, match=r"diverged \(non-finite positions\) at frame \d+.*stability limit") as e:
        Simulator(sc, device=device).rollout(10)
    assert e.value.frame >= 1


@pytest.mark.parametrize("density", [1.0, 10.0, 1e3, 1e4])
def test_density_range_is_stable_at_the_predicted_substeps(density, device):
    # Stable: from a very light (1) to a very heavy (1e4) cloth. Heavy cloth hangs on the Provot constraint
    # (stretch near 1.1, bounded by 1.3); light cloth needs more substeps (ks / m is larger).
    sc = small("pinned2", density=density * N * N / CS184_POINTS)
    sc = sc.with_simulation(simulation_steps=max(30, stable_substeps(sc)))
    assert_stable(sc, Simulator(sc, device=device).rollout(30))


def test_light_cloth_at_cs184_substeps_stops_at_divergence(device):
    # Stopped: density 1 (0.0004 kg per point) at 30 substeps is 1.9x beyond the limit: warned, then a clear stop.
    sc = small("pinned2", density=1.0 * N * N / CS184_POINTS)
    assert any("stability limit" in w for w in scene_warnings(sc))
    with pytest.raises(DivergenceError, match="stability limit"):
        Simulator(sc, device=device).rollout(10)


@pytest.mark.parametrize("substeps", [1, 2])
def test_too_few_substeps_stop_at_divergence(substeps, device):
    # Stopped: 1 and 2 substeps per frame are 4.5x and 2.3x beyond the limit of CS184's cloth.
    sc = small("pinned2").with_simulation(simulation_steps=substeps)
    assert any("stability limit" in w for w in scene_warnings(sc))
    with pytest.raises(DivergenceError, match=r"at frame \d+ \(substep \d+\).*use more substeps"):
        Simulator(sc, device=device).rollout(30)


@pytest.mark.parametrize("substeps", [5, 30, 150])
def test_substeps_within_the_limit_are_stable(substeps, device):
    # Stable: from 5 substeps (just inside the limit of 4.1) to 150, in float32.
    sc = small("pinned2").with_simulation(simulation_steps=substeps)
    assert scene_warnings(sc) == []
    assert_stable(sc, Simulator(sc, device=device).rollout(20))


def test_300_substeps_refused_in_float32_and_stable_in_float64(device):
    # Refused: at 300 substeps one step of gravity (1.3e-8) is below a quarter of float32's resolution at 1.0;
    # the message says what to use instead. float64 runs it, stable.
    sc = small("pinned2").with_simulation(simulation_steps=300)
    with pytest.raises(PrecisionError, match=r"float32 cannot represent this motion.*Use precision float64"):
        Simulator(sc, precision="float32", device=device)
    assert_stable(sc, Simulator(sc, precision="float64", device=device).rollout(5))


def test_no_damping_stays_bounded(device):
    # Stable: without damping the cloth swings on; Verlet and Provot add no energy, so the centre of mass never
    # rises above its start, and the stretch stays bounded.
    sc = small("pinned2", damping=0.0)
    traj = Simulator(sc, precision="float64", device=device).rollout(90)
    assert_stable(sc, traj, stretch=1.5)
    assert traj[:, :, 1].mean(1).max() <= traj[0, :, 1].mean() + 1e-9
    assert traj[:, :, 1].mean(1).min() < 0.9  # and it did swing down (and back up: no damping)


def test_full_damping_creeps_at_one_gravity_step_per_step(device):
    # Stable: damping 100% removes all velocity each step, so a mass moves at most by its acceleration times dt^2
    # per step: the cloth creeps down, by at most steps * g * dt^2 (3.6 mm in a second), and never swings.
    sc = small("pinned2", damping=100.0)
    traj = Simulator(sc, precision="float64", device=device).rollout(90)
    assert_stable(sc, traj, stretch=1.01)
    steps = 90 * sc.simulation.simulation_steps
    bound = steps * 9.8 * sc.simulation.dt ** 2
    drop = traj[0, :, 1] - traj[-1, :, 1]
    assert drop.max() <= bound * (1 + 1e-6) and drop.max() > 0.9 * bound
    assert (np.diff(traj[:, :, 1], axis=0) <= 1e-12).all()  # only ever down


# --- collisions -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_fast_drop_onto_the_plane_does_not_tunnel(precision, device):
    # Stable: no damping, 100 g, a plane 200 units below: the cloth hits it at ~2000 units/s, 0.74 units per
    # substep (36 grid spacings). The plane test is a sign change of the signed distance between the step's start
    # and end, so no mass is ever below it, at any substep; the cloth ends flat on the plane (within the plane
    # rule's hop of up to 0.9 mm at 30 substeps, see test_mass_landing_on_the_plane_does_not_bounce).
    sc = edit(small("plane", damping=0.0), plane={"point": [0.0, -200.0, 0.0]},
              simulation={"gravity": [0.0, -9800.0, 0.0]})
    sim = Simulator(sc, precision=precision, graph=False, device=device)
    lowest = np.inf
    for _ in range(int(0.22 * 2700)):  # the fall takes 0.203 s
        sim.step()
        lowest = min(lowest, float(sim.positions[:, 1].min()))
    assert lowest > -200.0
    final = sim.positions
    assert np.isfinite(final).all() and final[:, 1].max() < -200.0 + 2e-3


def test_fast_drop_onto_the_sphere_drapes_without_passing_through():
    # Stable: no damping, 10 g, the sphere 20 units below: impact at 64 units/s, 0.024 units per substep (1/8 of
    # the radius). No mass crosses the sphere's interior (down through its centre's height while within 0.9 r of
    # its vertical axis), and the cloth rests on it: every mass outside the sphere to within 1% of r.
    sc = edit(small("sphere", damping=0.0), sphere={"origin": [0.5, -20.0, 0.5]},
              simulation={"gravity": [0.0, -98.0, 0.0]})
    crossed = _masses_crossing_sphere(sc, seconds=0.85)
    assert crossed["count"] == 0
    assert crossed["final_min_distance"] > 0.99 * sc.sphere.radius
    assert crossed["held"]  # the masses over the sphere rest on it


@pytest.mark.parametrize("speed", [30.0, 100.0])
def test_drop_onto_the_sphere_at_speed_never_enters_it(speed, device):
    # Stable at CS184's 30 substeps: no damping, the sphere 20 units below, gravity chosen so that the cloth hits
    # it at 30 and at 100 units/s (0.011 and 0.037 units per substep: 0.17 and 0.56 grid spacings, 0.06 and 0.19
    # of r). The masses stopped on the sphere are pulled back into it by their falling neighbours faster than one
    # Provot pass per substep holds the stretch, so the contact alone lets them in (at 100 units/s 12
    # crossings of the sphere and a mass within 0.70 r of its centre); the Provot pass's hold keeps every free mass
    # outside at every substep, in float32 to within its rounding. Through 0.1 s after the impact: at 100 units/s
    # the cloth, undamped, then wraps the sphere and slides off it.
    base = small("sphere", damping=0.0)
    o, r = np.array([0.5, -20.0, 0.5]), base.sphere.radius
    fall = 1.0 - (o[1] + r)  # the cloth starts at height 1
    g = speed * speed / (2.0 * fall)
    sc = edit(base, sphere={"origin": o.tolist()}, simulation={"gravity": [0.0, -g, 0.0]})
    assert sc.simulation.simulation_steps == 30
    sim = Simulator(sc, graph=False, device=device)
    free = np.ones(sc.cloth.num_points, dtype=bool)
    free[list(sc.cloth.pinned_indices)] = False
    prev, nearest, crossed = sim.positions, np.inf, 0
    for _ in range(int((speed / g + 0.1) / sc.simulation.dt)):
        sim.step()
        x = sim.positions
        nearest = min(nearest, float(np.linalg.norm(x[free] - o, axis=1).min()))
        axis_distance = np.linalg.norm((x - o)[:, [0, 2]], axis=1)
        crossed += int(((prev[:, 1] > o[1]) & (x[:, 1] <= o[1]) & (axis_distance < 0.9 * r)).sum())
        prev = x
    assert np.isfinite(x).all()
    assert crossed == 0
    assert nearest > (1.0 - 1e-4) * r
    assert nearest < 1.001 * r  # and the cloth did reach the sphere


@pytest.mark.parametrize("substeps", [30, 240])
def test_mass_landing_on_the_plane_hops_the_same_at_any_substep_count(substeps, device):
    # CS184 puts a crossing mass 1e-4 above the plane, which Verlet turns into an upward speed of
    # (1 - friction) * 1e-4 / dt. With a fixed offset that hop grew from 0.9 mm at 30 substeps to 5.3 cm at 240
    # and 0.89 m at 960; warpcloth scales the offset with dt (CS184's exactly at 30), so the kick stays at
    # 0.5 * 1e-4 * 2700 = 0.135 m/s: a hop of 0.135^2 / (2 g) = 0.93 mm at every substep count.
    sc = edit(small("plane", n=1, damping=0.0), plane={"point": [0.0, 0.99, 0.0]},
              simulation={"simulation_steps": substeps})
    sim = Simulator(sc, precision="float64", graph=False, device=device)
    heights = []
    for _ in range(int(0.3 * 90 * substeps)):
        sim.step()
        heights.append(sim.positions[0, 1] - 0.99)
    heights = np.array(heights)
    assert heights.min() > 0.0  # never below the plane
    landed = int(np.argmax(heights < 1e-3))
    assert heights[landed:].max() < 1.2e-3


def _masses_crossing_sphere(sc, seconds):
    sim = Simulator(sc, precision="float64", graph=False)
    o, r = np.array(sc.sphere.origin), sc.sphere.radius
    crossed = np.zeros(sc.cloth.num_points, dtype=bool)
    prev = sim.positions
    for _ in range(int(seconds / sc.simulation.dt)):
        sim.step()
        x = sim.positions
        axis_distance = np.linalg.norm((x - o)[:, [0, 2]], axis=1)
        crossed |= (prev[:, 1] > o[1]) & (x[:, 1] <= o[1]) & (axis_distance < 0.9 * r)
        prev = x
    over = np.linalg.norm((x - o)[:, [0, 2]], axis=1) < 0.5 * r
    return {"count": int(crossed.sum()), "final_min_distance": float(np.linalg.norm(x - o, axis=1).min()),
            "held": bool(over.any() and (x[over, 1] > o[1]).all())}


def test_cloth_starting_inside_the_sphere_is_pushed_out(device):
    # Stable: the sphere (r = 0.3) is centred on the cloth, so 23% of the masses start inside. The first steps
    # push them to the surface; from the second frame on no mass is inside by more than 1% of r, nothing is NaN,
    # and the springs, violently deformed, stay within 2x their rest length.
    sc = edit(small("sphere"), sphere={"origin": [0.5, 1.0, 0.5], "radius": 0.3})
    o, r = np.array(sc.sphere.origin), sc.sphere.radius
    traj = Simulator(sc, device=device).rollout(60)
    inside = np.linalg.norm(traj[0] - o, axis=1) < r
    assert inside.mean() > 0.2
    assert np.linalg.norm(traj[2:] - o, axis=2).min() > 0.99 * r
    assert_stable(sc, traj, stretch=2.0)


@pytest.mark.parametrize("normal", [[1.0, 1.0, 0.0], [0.3, 1.0, 0.2], [1.0, 0.2, 0.0]])
def test_tilted_plane_is_never_crossed(normal, device):
    # Stable: a plane through (0, 0.2, 0) whose normal is not axis aligned (45, 20 and 79 degrees from vertical).
    # No mass reaches its far side at any frame; the cloth lands on it (masses within 1 mm of it at the end) and
    # slides downhill.
    sc = edit(small("plane"), plane={"point": [0.0, 0.2, 0.0], "normal": normal})
    n, p = np.array(sc.plane.normal), np.array(sc.plane.point)
    traj = Simulator(sc, device=device).rollout(120)
    signed = (traj - p) @ n
    assert signed.min() >= -1e-6
    assert signed[-1].min() < 1e-3
    downhill = np.array([0.0, -1.0, 0.0]) - n * (-n[1])  # gravity's component along the plane
    assert (traj[-1].mean(0) - traj[0].mean(0)) @ downhill > 0.0
    assert_stable(sc, traj, stretch=1.3)


# --- self-collision -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ratio", [0.6, 2.0])
def test_thickness_beyond_half_the_spacing_is_warned_and_stays_bounded(ratio, device):
    # Stable but warned: with 2 * thickness beyond the grid spacing, neighbours push each other apart and fight the
    # springs. Said up front; the run stays finite, above the plane, and the stretch bounded (measured 1.14, 1.35).
    sc = small("selfCollision")
    sc = sc.with_cloth(thickness=ratio / (N - 1))
    assert any("2 * thickness" in w for w in scene_warnings(sc))
    traj = Simulator(sc, device=device).rollout(60)
    assert traj[:, :, 1].min() >= 0.0
    assert_stable(sc, traj, stretch=1.5)


def test_large_cloth_piling_onto_itself(device):
    # Stable: the selfCollision scene at 200 x 200 (thickness scaled with the spacing, 2t = 0.0047), 15 frames:
    # the lower rows fall on the plane and onto each other. Checks at frames 5, 10, 15: finite, above the plane,
    # stretch bounded, non-neighbouring masses in contact (it does pile) and not closer than 0.1 * 2t.
    # Measured: 0.79 * 2t at frame 10 and 0.23 * 2t at frame 15 (at 50 x 50 the scene keeps 0.59 * 2t). The
    # self-collision push is spread over a frame (divided by the substeps), so a finer grid, with a thinner cloth
    # but the same speeds, lets masses come much closer: reported as a limitation of the CS184 model.
    n = 200
    sc = small("selfCollision", n=n)
    reach = 2.0 * sc.cloth.thickness
    sim = Simulator(sc, graph=True, device=device)
    for frame in range(1, 16):
        sim.advance_frame()
        if frame % 5:
            continue
        x = sim.positions
        assert np.isfinite(x).all() and x[:, 1].min() >= 0.0
        assert max_stretch(sc, [x]) < 1.3
        i, j, d = close_pairs(x, reach)
        far = (np.abs(i % n - j % n) > 2) | (np.abs(i // n - j // n) > 2)
        if frame == 15:
            assert far.sum() > 100
        if far.any():
            assert d[far].min() > 0.1 * reach


# --- pins, grids and gravity ----------------------------------------------------------------------------------


def test_one_pinned_corner_swings_down(device):
    # Stable: pinned at one corner the cloth swings down and round; the pin holds, the stretch stays bounded,
    # and with damping the centre of mass never rises above its start.
    sc = small("pinned2", pinned=[[0, 0]])
    traj = Simulator(sc, device=device).rollout(90)
    assert_stable(sc, traj, stretch=1.3)
    assert traj[:, :, 1].mean(1).max() <= traj[0, :, 1].mean() + 1e-6
    assert traj[-1, :, 1].mean() < 0.6


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_all_masses_pinned_never_move(precision, device):
    # Stable: every mass pinned, nothing moves, to the bit.
    sc = small("pinned2", pinned=[[x, y] for x in range(N) for y in range(N)])
    traj = Simulator(sc, precision=precision, device=device).rollout(5)
    assert np.array_equal(traj, np.repeat(traj[:1], len(traj), axis=0))


def test_single_mass_falls_as_verlet_predicts(device):
    # Stable: a 1 x 1 grid has no spring (no stability limit); undamped, it falls as Verlet's exact discrete
    # solution for constant gravity, x_n = x_0 + g dt^2 n (n + 1) / 2, within 1 + 1/n of the continuous one.
    sc = small("pinned2", n=1, pinned=[], damping=0.0)
    assert stable_timestep(sc) == np.inf
    traj = Simulator(sc, precision="float64", device=device).rollout(30)
    n = 30 * sc.simulation.simulation_steps
    expected = 1.0 - 9.8 * sc.simulation.dt ** 2 * n * (n + 1) / 2
    assert abs(traj[-1, 0, 1] - expected) < 1e-9
    f32 = Simulator(sc, precision="float32", device=device).rollout(30)
    assert abs(f32[-1, 0, 1] - expected) < 1e-5


@pytest.mark.parametrize("shape", [(1, 12), (12, 1), (2, 2)])
def test_degenerate_grids_hang_from_a_pin(shape, device):
    # Stable: a 1 x N or N x 1 chain (structural and bending springs along one axis only) and a 2 x 2 grid
    # (no bending springs), pinned at one end: finite, pin fixed, stretch bounded, hanging below the pin.
    nw, nh = shape
    sc = small("pinned2", pinned=[[0, 0]]).with_cloth(num_width_points=nw, num_height_points=nh)
    traj = Simulator(sc, device=device).rollout(90)
    assert_stable(sc, traj, stretch=1.3)
    assert traj[-1, -1, 1] < 1.0 - 0.5 * max(sc.cloth.width, sc.cloth.height)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_zero_gravity_keeps_the_cloth_still(precision, device):
    # Stable: no gravity, springs at rest length: the cloth stays where it is (float64 exactly on the CPU; on
    # CUDA, whose compiler contracts the spring length's multiply-adds into FMAs, a spring's length differs from
    # its rest length, computed on the host, in the last bit, and the cloth drifts by rounding: 1.9e-16 and
    # 8.9e-16 in two runs on an H200, nine orders below one substep of gravity; float32 within the rounding of its
    # positions against the float64 rest lengths).
    sc = small("pinned2").with_simulation(gravity=[0.0, 0.0, 0.0])
    traj = Simulator(sc, precision=precision, device=device).rollout(30)
    moved = np.abs(traj - traj[0]).max()
    if precision == "float32":
        assert moved < 1e-6
    elif device == "cpu":
        assert moved == 0.0
    else:
        assert moved < 1e-12
