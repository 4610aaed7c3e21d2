"""Whole rollouts: tape gradients of the loss against central finite differences, checkpointing, targets, losses.

The five CS184 scenes on 12 x 12 grids with the shipped spacing, arranged so that each scene's non-smooth stage is
active within a short horizon (checked): Provot on the pinned cloths, the sphere and the plane moved just below
the cloth, and self-collision with a reach above the grid spacing so that pairs are in contact from the first
step. float64, ``wp.config.verify_autograd_array_access`` on.

Where a stage switches (a contact starts, a spring passes 110%), the loss has small jumps and a difference
quotient whose interval straddles one is off; the tape gives the derivative of the branch the rollout is on. So
each parameter is checked at three steps and the best agreement must be within 1e-4 (a wrong derivative agrees
at none of them; the measured best is ~1e-7 to 1e-9).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import warp as wp

import warpcloth
from cases import small
from warpcloth.diff import Objective, finite_difference_check, load_target, loss_and_grad, scene_with
from warpcloth.diff.rollout import Rollout
from warpcloth.model import build_grid
from warpcloth.scene import Scene

SCENES = Path(__file__).resolve().parent.parent / "scenes"
N = 12


@pytest.fixture(autouse=True)
def _verify_access():
    wp.config.verify_autograd_array_access = True
    yield
    wp.config.verify_autograd_array_access = False


CASES = {  # scene: (frames, parameters)
    "pinned2": (10, ["ks", "damping", "density"]),
    "pinned4": (10, ["ks", "damping", "density"]),
    "sphere": (8, ["ks", "damping", "density", "friction"]),
    "plane": (8, ["damping", "friction"]),  # ks and density do not change a flat fall onto a flat plane
    "selfCollision": (6, ["ks", "damping", "density", "friction"]),
}


def other_material(scene: Scene, params: list[str]) -> Scene:
    changes = {"ks": 0.8 * scene.cloth.ks, "damping": 1.5 * scene.cloth.damping, "density": 1.2 * scene.cloth.density}
    for p in params:
        if p == "friction":
            changes[p] = 0.6
    return scene_with(scene, {p: changes[p] for p in params})


def stage_was_active(name: str, scene: Scene, objective: Objective) -> bool:
    traj = objective.trajectory()
    if name in ("pinned2", "pinned4"):
        a, b, _, rest = build_grid(scene).spring_list()
        return bool(max((np.linalg.norm(x[a] - x[b], axis=1) / rest).max() for x in traj[1:]) > 1.099)
    if name == "sphere":
        o, r = np.asarray(scene.sphere.origin), scene.sphere.radius
        return bool((np.linalg.norm(traj - o, axis=2) < r + 1e-6).any())
    if name == "plane":
        return bool((traj[..., 1] < scene.plane.point[1] + 2e-4).any())
    return objective.rollout.pairs.most_found > 0


@pytest.mark.parametrize("name", list(CASES))
def test_rollout_gradient_matches_finite_differences(name, device):
    frames, params = CASES[name]
    scene = small(name)
    target = warpcloth.Simulator(other_material(scene, params), precision="float64", device=device).rollout(frames)
    objective = Objective(scene, target, params, frames=frames, precision="float64", device=device)
    checks = finite_difference_check(objective, rel_steps=(1e-5, 1e-6, 1e-7))
    assert stage_was_active(name, scene, objective)
    for p in params:
        rows = [c for c in checks if c.name == p]
        best = min(c.rel_error for c in rows)
        assert best < 1e-4, [(c.step, c.tape, c.fd) for c in rows]
        assert rows[0].tape != 0.0


@pytest.mark.parametrize("name", list(CASES))
def test_gradient_is_the_same_on_every_device(name, device):
    # float64: the tape's loss and gradients on a CUDA device are the CPU's to 1e-9 relative, over the horizons
    # above, which include each scene's contact.
    if device == "cpu":
        pytest.skip("compares a CUDA device with the CPU: run with --devices=cuda:0")
    frames, params = CASES[name]
    scene = small(name)
    target = warpcloth.Simulator(other_material(scene, params), precision="float64").rollout(frames)
    results = [Objective(scene, target, params, frames=frames, precision="float64", device=d)() for d in ("cpu", device)]
    (loss_cpu, grad_cpu), (loss_dev, grad_dev) = results
    assert loss_dev == pytest.approx(loss_cpu, rel=1e-9)
    for p in params:
        assert grad_cpu[p] != 0.0
        assert grad_dev[p] == pytest.approx(grad_cpu[p], rel=1e-9), p


def test_checkpointed_gradient_equals_full_tape(device):
    scene = small("selfCollision")
    frames = 3  # 90 substeps: segments of 7 do not divide it
    target = warpcloth.Simulator(other_material(scene, ["ks", "damping"]), precision="float64").rollout(frames)
    full = Objective(scene, target, ["ks", "damping", "friction"], precision="float64", checkpoint=None,
                     device=device)
    split = Objective(scene, target, ["ks", "damping", "friction"], precision="float64", checkpoint=7,
                      device=device)
    loss_full, grad_full = full()
    loss_split, grad_split = split()
    assert split.last.segment == 7 and full.last.segment == 90
    assert loss_split == pytest.approx(loss_full, rel=1e-14)
    for p in grad_full:
        assert grad_split[p] == pytest.approx(grad_full[p], rel=1e-12)


def test_truncated_gradient():
    scene = small("plane")
    target = warpcloth.Simulator(other_material(scene, ["damping"]), precision="float64").rollout(9)
    exact = Objective(scene, target, ["damping", "friction"], precision="float64")
    whole = Objective(scene, target, ["damping", "friction"], precision="float64", truncate=9 * 30)
    one_frame = Objective(scene, target, ["damping", "friction"], precision="float64", truncate=30)
    (loss, grad), (loss_whole, grad_whole), (loss_one, grad_one) = exact(), whole(), one_frame()
    assert loss_whole == loss and grad_whole == grad  # a window as long as the rollout is the exact gradient
    assert loss_one == pytest.approx(loss, rel=1e-12)  # the same rollout, run segment after segment
    assert abs(grad["damping"]) > 10 * abs(grad_one["damping"]) > 0  # the exact one grows after the landing


def test_auto_checkpointing_grows_like_sqrt_of_steps():
    rollout = Rollout(warpcloth.load_scene(SCENES / "pinned2.json"), memory_budget=2 * 1024**3)
    per_step = rollout.bytes_per_step()
    assert rollout.segment_length(900) == 900  # fits the budget: one taped segment
    assert rollout.segment_length(27000) == math.ceil(math.sqrt(27000))  # 10 s of pinned2
    assert 27000 * per_step > 2 * 1024**3
    assert Rollout(small("pinned2"), checkpoint="sqrt").segment_length(100) == 10


def test_rollout_follows_the_simulator():
    # The forward solver may sum in another order (CPU scatter kernels), so float64 and rounding-level agreement.
    scene = small("selfCollision")
    sim = warpcloth.Simulator(scene, precision="float64").rollout(10)
    rollout = Rollout(scene, precision="float64")
    np.testing.assert_allclose(rollout.trajectory({}, 10), sim, rtol=0, atol=1e-10)
    assert rollout.pairs.most_found > 0


def test_pair_lists_grow_on_overflow():
    scene = small("selfCollision").with_cloth(thickness=0.0205)  # reach 0.041: up to ~12 neighbours each
    target = warpcloth.Simulator(scene.with_cloth(ks=4000.0), precision="float64").rollout(2)
    reference = Objective(scene, target, ["ks"], precision="float64")
    loss_ref, grad_ref = reference()
    assert reference.rollout.pairs.max_pairs > 8  # grew from the default of 8
    squeezed = Objective(scene, target, ["ks"], precision="float64")
    squeezed.rollout.pairs.set_max_pairs(1)
    loss, grad = squeezed()
    assert squeezed.rollout.pairs.max_pairs >= reference.rollout.pairs.most_found
    assert loss == pytest.approx(loss_ref, rel=1e-12) and grad["ks"] == pytest.approx(grad_ref["ks"], rel=1e-10)


def test_loss_is_mean_squared_distance_over_the_target_frames():
    scene = small("sphere")
    traj = warpcloth.Simulator(scene, precision="float64").rollout(6)
    rng = np.random.default_rng(1)
    sparse = {2: traj[2] + rng.normal(scale=1e-3, size=traj[2].shape), 5: traj[5] + 0.01, 9: traj[5]}
    loss, _ = loss_and_grad(scene, sparse, ["ks"], frames=6, precision="float64")
    expected = np.mean([np.sum((traj[f] - sparse[f]) ** 2, axis=1).mean() for f in (2, 5)])  # frame 9 > 6
    assert loss == pytest.approx(expected, rel=1e-10)
    # Frame 0 never counts, and an exact target gives 0.
    loss, grads = loss_and_grad(scene, traj, ["ks", "damping"], precision="float64")
    assert loss < 1e-25 and abs(grads["damping"]) < 1e-12


def test_targets_from_array_mapping_and_usd_agree(tmp_path):
    scene = small("pinned2")
    traj = warpcloth.Simulator(scene.with_cloth(ks=3000.0)).rollout(4)
    path = tmp_path / "target.usda"
    warpcloth.write_usd(path, scene, traj)
    from_usd = load_target(path, scene.cloth.num_points)
    assert sorted(from_usd.positions) == [0, 1, 2, 3, 4]
    values = [loss_and_grad(scene, t, ["ks"], frames=4)[0] for t in (traj, dict(enumerate(traj)), str(path))]
    assert values[0] > 0 and values[1] == values[0]
    assert values[2] == pytest.approx(values[0], rel=1e-5)  # the stage holds float32 points


def test_damping_gradient_goes_through_the_scenes_damping_mode():
    for mode in ("per_step", "per_second"):
        scene = small("pinned2").with_simulation(damping_mode=mode, simulation_steps=20)
        target = warpcloth.Simulator(scene.with_cloth(damping=0.5), precision="float64").rollout(4)
        objective = Objective(scene, target, ["damping"], precision="float64")
        best = min(c.rel_error for c in finite_difference_check(objective, rel_steps=(1e-5, 1e-6)))
        assert best < 1e-6, mode


def test_bad_requests_say_what_is_wrong():
    scene = small("pinned2")
    traj = warpcloth.Simulator(scene).rollout(2)
    with pytest.raises(ValueError, match="unknown parameter 'stiffness'"):
        loss_and_grad(scene, traj, ["stiffness"])
    with pytest.raises(ValueError, match="no sphere"):
        loss_and_grad(scene, traj, ["sphere_friction"])
    with pytest.raises(ValueError, match="no collider|none"):
        loss_and_grad(scene, traj, ["friction"])
    with pytest.raises(ValueError, match=r"expected \(144, 3\)"):
        loss_and_grad(scene, traj[:, :10], ["ks"])
    with pytest.raises(ValueError, match="no frame after frame 0"):
        loss_and_grad(scene, {0: traj[0]}, ["ks"])
