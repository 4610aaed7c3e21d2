"""Physical behaviour of whole rollouts on the CPU device: pins, contact, stretch, settling, self-collision, energy."""

from pathlib import Path

import numpy as np
import pytest

import warpcloth
from warpcloth import DivergenceError, PrecisionError, Simulator, load_scene
from warpcloth.model import build_grid

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def scene(name):
    return load_scene(SCENES / f"{name}.json")


def max_stretch(sc, trajectory):
    a, b, _, rest = build_grid(sc).spring_list()
    return max((np.linalg.norm(f[a] - f[b], axis=1) / rest).max() for f in trajectory)


@pytest.mark.parametrize("name", ["pinned2", "pinned4"])
def test_pins_never_move(name, device):
    sc = scene(name)
    traj = Simulator(sc, device=device).rollout(30)
    pins = list(sc.cloth.pinned_indices)
    assert np.array_equal(traj[:, pins], np.repeat(traj[:1, pins], len(traj), axis=0))
    assert np.abs(traj[-1] - traj[0]).max() > 0.05  # the rest of the cloth did fall


def test_frame_zero_is_initial_state_and_frames_count_substeps(device):
    sc = scene("pinned2")
    sim = Simulator(sc, device=device)
    traj = sim.rollout(3)
    assert traj.shape == (4, 2500, 3)
    assert np.array_equal(traj[0], build_grid(sc).rest_positions.astype(np.float32))
    assert sim.steps == 3 * sc.simulation.simulation_steps and sim.frame == 3
    # A new Simulator starts again at the scene's initial state, and stepping by hand gives the same frames.
    other = Simulator(sc, device=device)
    for _ in range(sc.simulation.simulation_steps):
        other.step()
    assert np.array_equal(other.positions, traj[1])


def test_same_input_same_output(device):
    sc = scene("selfCollision")
    assert np.array_equal(Simulator(sc, device=device).rollout(10), Simulator(sc, device=device).rollout(10))


def test_stretch_stays_near_provot_limit(device):
    # One order-independent Provot pass moves each mass by the mean of its corrections, which does not clamp every
    # spring to exactly 1.1 * rest in one step. Measured on pinned2 over its first second: at most 1.18.
    sc = scene("pinned2")
    traj = Simulator(sc, device=device).rollout(90)
    assert max_stretch(sc, traj[1:]) < 1.2
    unconstrained = sc.with_cloth(ks=50.0)  # a soft cloth that the constraint has to hold up
    assert max_stretch(unconstrained, Simulator(unconstrained, device=device).rollout(60)[1:]) < 1.25


def test_masses_stay_outside_the_sphere(device):
    sc = scene("sphere")
    traj = Simulator(sc, device=device).rollout(120)
    dist = np.linalg.norm(traj - np.array(sc.sphere.origin), axis=2)
    # Provot runs after the collision and may pull a mass back in by a little: measured 2e-5.
    assert dist.min() > sc.sphere.radius - 1e-4
    # The cloth drapes on the sphere: its centre rests on top, the rest hangs below the top.
    centre = traj[-1, 25 * 50 + 25]
    assert abs(np.linalg.norm(centre - np.array(sc.sphere.origin)) - sc.sphere.radius) < 5e-3
    assert traj[-1, :, 1].min() < 0.2


def test_cloth_dropped_on_plane_settles_above_it(device):
    sc = scene("plane")
    traj = Simulator(sc, device=device).rollout(180)
    assert traj[:, :, 1].min() > 0.0  # never below the plane y = 0
    speed = np.abs(traj[-1] - traj[-2]).max() * sc.simulation.frames_per_sec
    assert speed < 0.05  # at rest after two seconds
    assert traj[-1, :, 1].max() < 0.01  # lying on the plane


def test_tilted_plane_keeps_masses_on_one_side(device):
    data = scene("plane").to_dict()
    data["plane"] = {"point": [0.5, 0.5, 0.5], "normal": [0.3, 1.0, -0.2], "friction": 0.2}
    sc = warpcloth.parse_scene(data)
    traj = Simulator(sc, device=device).rollout(60)
    n = np.array(sc.plane.normal)
    signed = (traj - np.array(sc.plane.point)) @ n
    assert signed.min() > 0.0


def test_self_collision_keeps_far_masses_apart(device):
    # selfCollision drops a vertical cloth onto the plane, where it folds over itself.
    def min_far_distance(sc):
        final = Simulator(sc, device=device).rollout(270)[-1]
        i = np.arange(sc.cloth.num_points)
        px, py = i % 50, i // 50
        far = (np.abs(px[:, None] - px[None]) + np.abs(py[:, None] - py[None])) >= 3
        d = np.linalg.norm(final[:, None] - final[None], axis=2)
        return d[far].min()

    sc = scene("selfCollision")
    with_sc = min_far_distance(sc)
    without = min_far_distance(sc.with_simulation(self_collision=False))
    # Measured: 0.0136-0.018 with self-collision (2 * thickness = 0.019; the folding is chaotic, so the closest far
    # pair moves with the summation order of the pushes: 0.0136 to 0.0170 over exact variants of the CPU neighbour
    # list) and 0.0004 without. The bound, one thickness (half the reach), sits between with room on both sides.
    assert with_sc > sc.cloth.thickness
    assert without < 0.5 * sc.cloth.thickness


def total_energy(sc, x, v):
    c = sc.cloth
    a, b, kind, rest = build_grid(sc).spring_list()
    k = np.where(kind == 2, 0.2 * c.ks, c.ks)
    length = np.linalg.norm(x[a] - x[b], axis=1)
    springs = 0.5 * (k * (length - rest) ** 2).sum()
    gravity = -c.mass_per_point * (x @ np.array(sc.simulation.gravity)).sum()
    kinetic = 0.5 * c.mass_per_point * ((v / sc.simulation.dt) ** 2).sum()
    return springs + gravity + kinetic


def test_energy_without_damping_stays_bounded(device):
    sc = scene("pinned2").with_cloth(damping=0.0).with_simulation(self_collision=False)
    sim = Simulator(sc, precision="float64", device=device)
    e0 = total_energy(sc, sim.positions, np.zeros((2500, 3)))
    energies = []
    for _ in range(60):
        sim.advance_frame()
        energies.append(total_energy(sc, sim.positions, sim.state.v.numpy()))
    swing = max(energies) - min(energies + [e0])
    # Verlet conserves a shadow energy and Provot only removes energy: no growth beyond the swing of the motion.
    assert max(energies) <= e0 + 0.02 * swing
    assert np.isfinite(energies).all()


def test_float32_tracks_float64(device):
    sc = scene("pinned2")
    f32 = Simulator(sc, precision="float32", device=device).rollout(10)
    f64 = Simulator(sc, precision="float64", device=device).rollout(10)
    assert np.abs(f32 - f64).max() < 1e-4


def test_float32_refuses_substeps_it_cannot_represent(device):
    sc = scene("pinned2").with_simulation(simulation_steps=2000)
    with pytest.raises(PrecisionError, match="float32 cannot represent this motion"):
        Simulator(sc, device=device)
    Simulator(sc, precision="float64", device=device)  # float64 is fine


def test_divergence_names_the_frame_and_cause(device):
    sc = scene("pinned2").with_simulation(simulation_steps=2)
    assert any("stability limit" in w for w in warpcloth.scene_warnings(sc))
    with pytest.raises(DivergenceError, match=r"diverged .* at frame \d+ .*stability limit") as err:
        Simulator(sc, device=device).rollout(60)
    assert err.value.frame > 0


def test_step_is_assembled_from_the_scene():
    # The physics stages a scene pays for, named the same on every device and layout; on the CPU the colliders are
    # resolved in the self-collision's pass where a scene has both.
    def passes(sc):
        return [p.stages for p in Simulator(sc).solver.passes]

    assert Simulator(scene("pinned2")).solver.stage_names == ["verlet", "self_collision", "provot"]
    assert Simulator(scene("sphere")).solver.stage_names == ["verlet", "self_collision", "sphere", "provot"]
    assert passes(scene("sphere")) == [("verlet",), ("self_collision", "sphere"), ("provot",)]
    both = warpcloth.parse_scene({**scene("sphere").to_dict(), "plane": scene("plane").to_dict()["plane"]})
    assert passes(both) == [("verlet",), ("self_collision", "plane", "sphere"), ("provot",)]
    off = scene("plane").with_simulation(self_collision=False)
    assert passes(off) == [("verlet",), ("plane",), ("provot",)]
    assert "self_collision" not in Simulator(scene("plane").with_cloth(thickness=0.0)).solver.stage_names


def test_disabled_spring_types_exert_no_force(device):
    # Without any springs every free mass falls freely; Provot still holds the cloth together at 110%.
    sc = scene("plane").with_cloth(enable_structural=False, enable_shearing=False, enable_bending=False)
    sim = Simulator(sc.with_simulation(self_collision=False), precision="float64", device=device)
    sim.step()
    dt, g = sc.simulation.dt, -9.8
    assert np.allclose(sim.positions[:, 1], 1.0 + g * dt * dt, atol=1e-15)
