"""``"simulation": {"provot": "sequential"}``: CS184's own in-place self-collision and Provot, and their adjoints.

The stages are held to independent NumPy ports of CS184's loops (its spring list, its spatial map of boxes), the
whole step to warpcloth.cs184.CS184Reference, and the hand-written adjoints to central finite differences, stage by
stage and over whole rollouts. float64 throughout; the stage inputs are arranged so that many springs are over
110% and many pairs within reach (counted), and the rollouts so that Provot acts (counted).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import warp as wp
from cases import small

import warpcloth
from warpcloth.cs184 import CS184Reference
from warpcloth.diff import Objective, finite_difference_check, loss_and_grad, scene_with
from warpcloth.model import build_grid, grid_springs
from warpcloth.scene import SceneError, parse_scene
from warpcloth.solver import Solver, State

SCENES = Path(__file__).resolve().parent.parent / "scenes"
SEQUENTIAL = {"provot": "sequential"}


def sequential(scene):
    return scene.with_simulation(**SEQUENTIAL)


# --- independent NumPy ports of CS184's loops -------------------------------------------------------------------


def provot_numpy(scene, x, v):
    """CS184's Provot loop over its spring list, in place."""
    grid = build_grid(scene)
    a, b, _, rest = grid.spring_list()
    pinned = grid.pinned
    out = x.copy()
    corrected = 0
    for s in range(len(a)):
        d = out[b[s]] - out[a[s]]
        length = np.linalg.norm(d)
        limit = 1.1 * rest[s]
        if length > limit:
            corrected += 1
            u, excess = d / length, length - limit
            if pinned[a[s]] and not pinned[b[s]]:
                out[b[s]] -= u * excess
            elif pinned[b[s]] and not pinned[a[s]]:
                out[a[s]] += u * excess
            elif not pinned[a[s]] and not pinned[b[s]]:
                out[a[s]] += u * (0.5 * excess)
                out[b[s]] -= u * (0.5 * excess)
    return out, v + (out - x), corrected


def self_collision_numpy(scene, x, v):
    """CS184's spatial map (boxes of 3 grid cells) and its in-place pushes, mass by mass; pins are not pushed."""
    c, s = scene.cloth, scene.simulation
    w, h = 3.0 * c.width / c.num_width_points, 3.0 * c.height / c.num_height_points
    box = np.array([w, h, max(w, h)])
    keys = [tuple(k) for k in np.floor(x / box).astype(int)]
    members = defaultdict(list)
    for i, key in enumerate(keys):
        members[key].append(i)
    pinned = build_grid(scene).pinned
    reach = 2.0 * c.thickness
    out = x.copy()
    pushes = 0
    for i in range(len(x)):
        if pinned[i]:
            continue
        total, count = np.zeros(3), 0
        for j in members[keys[i]]:
            r = out[i] - out[j]
            dist = np.linalg.norm(r)
            if j != i and 0.0 < dist < reach:
                total += r * ((reach - dist) / dist)
                count += 1
        if count:
            out[i] = x[i] + total / (count * s.simulation_steps)
            pushes += count
    return out, v + (out - x), pushes


# --- stage inputs -----------------------------------------------------------------------------------------------


def provot_case():
    # Stretched 1.2 x 1.15 with noise: about half the springs over 110%. Three pins, two of them neighbours, so
    # that every share (half each, all on one end, none) is taken.
    scene = sequential(small("pinned2")).with_cloth(pinned=[[0, 0], [1, 0], [11, 0]])
    rng = np.random.default_rng(1)
    x0 = build_grid(scene).rest_positions
    x = x0 * np.array([1.2, 1.0, 1.15]) + rng.normal(scale=3e-3, size=x0.shape)
    return scene, x, rng.normal(scale=1e-3, size=x.shape)


def self_collision_case(squeeze: float):
    # The vertical 12 x 12 cloth squeezed to a fraction of its spacing with noise, two pins. At 0.9 (reach 0.025,
    # spacing 0.0184) a mass has a few neighbours within reach; at 0.35 dozens, more earlier ones near it than its
    # list holds (kernels/self_collision_sequential.py NEAR_CAPACITY), so it walks its whole chain.
    scene = sequential(small("selfCollision")).with_cloth(pinned=[[0, 0], [5, 5]])
    rng = np.random.default_rng(2)
    x = build_grid(scene).rest_positions * squeeze + rng.normal(scale=2e-3, size=(144, 3))
    return scene, x, rng.normal(scale=1e-3, size=x.shape)


STAGES = {  # case: (stage, input, NumPy port)
    "provot": ("provot", provot_case, provot_numpy),
    "self_collision": ("self_collision", lambda: self_collision_case(0.9), self_collision_numpy),
    "self_collision_crowded": ("self_collision", lambda: self_collision_case(0.35), self_collision_numpy),
}


def run_stage(solver, stage, x, v, requires_grad=False):
    src = State(x=wp.array(x, dtype=solver.vec3, requires_grad=requires_grad),
                v=wp.array(v, dtype=solver.vec3, requires_grad=requires_grad))
    dst = solver.new_state(requires_grad=requires_grad)
    solver.run_stage(stage, solver.material(), src, src, dst)
    return src, dst


@pytest.mark.parametrize("case", list(STAGES))
@pytest.mark.parametrize("differentiable", [False, True])
def test_stage_matches_numpy_port_of_cs184(case, differentiable, device):
    stage, make, port = STAGES[case]
    scene, x, v = make()
    want_x, want_v, events = port(scene, x, v)
    assert events > 100  # corrections or pushes: the order matters
    solver = Solver(scene, device=device, precision="float64", differentiable=differentiable)
    _, dst = run_stage(solver, stage, x, v)
    assert np.abs(dst.x.numpy() - want_x).max() < 1e-12
    assert np.abs(dst.v.numpy() - want_v).max() < 1e-12
    pins = list(scene.cloth.pinned_indices)
    assert np.array_equal(dst.x.numpy()[pins], x[pins])


@pytest.mark.parametrize("case", list(STAGES))
def test_stage_adjoint_matches_finite_differences(case):
    # The tape's vector-Jacobian product against central differences of the stage along random directions of its
    # inputs (x and v), for a random weighting of its outputs.
    stage, make, _ = STAGES[case]
    scene, x, v = make()
    solver = Solver(scene, precision="float64", differentiable=True)
    rng = np.random.default_rng(3)
    wx, wv = rng.normal(size=x.shape), rng.normal(size=x.shape)
    tape = wp.Tape()
    with tape:
        src, dst = run_stage(solver, stage, x, v, requires_grad=True)
    tape.backward(grads={dst.x: wp.array(wx, dtype=solver.vec3), dst.v: wp.array(wv, dtype=solver.vec3)})
    gx, gv = src.x.grad.numpy(), src.v.grad.numpy()

    def weighted(xs, vs):
        _, out = run_stage(solver, stage, xs, vs)
        return float((wx * out.x.numpy()).sum() + (wv * out.v.numpy()).sum())

    h = 1e-7
    for _ in range(3):
        dx, dv = rng.normal(size=x.shape), rng.normal(size=x.shape)
        fd = (weighted(x + h * dx, v + h * dv) - weighted(x - h * dx, v - h * dv)) / (2.0 * h)
        tape_value = float((gx * dx).sum() + (gv * dv).sum())
        assert tape_value == pytest.approx(fd, rel=1e-6)
    # The stage is not the identity's adjoint: without its correction the product would be wv + wx (x) and wv (v).
    assert np.abs(gx - (wx + wv) + wv).max() > 1e-2
    assert np.allclose(gv, wv)


# --- the whole step ---------------------------------------------------------------------------------------------


# Scenes whose order-dependent stage acts within the 12 frames of the small cases (cases.small): Provot on the
# pinned cloths from frame 8, self-collision in contact from the first step; the plane's flat landing (frame 7)
# stretches no spring, so there the two modes agree.
ORDER_MATTERS = {"pinned2": True, "pinned4": True, "plane": False, "sphere": True, "selfCollision": True}


def reference_spread(scene, frames: int) -> float:
    """How far CS184's own step goes from a start moved by 1e-14 (free masses, random): the rounding yardstick."""
    moved = CS184Reference(scene)
    x = moved.position.numpy()
    free = ~build_grid(scene).pinned
    x[free] += np.random.default_rng(0).normal(scale=1e-14, size=x[free].shape)
    moved.position.assign(x)
    moved.last_position.assign(x)
    return float(np.abs(moved.rollout(frames) - CS184Reference(scene).rollout(frames)).max())


@pytest.mark.parametrize("name", list(ORDER_MATTERS))
def test_sequential_mode_reproduces_cs184_reference(name):
    # float64, 12 frames, each scene's contact or Provot active: the same motion to rounding. Measured at most
    # 3e-12, but on the plane 9e-7: its bouncing contact amplifies rounding about tenfold a frame, and the reference
    # itself, started 1e-14 away, ends 8e-8 to 7e-6 away (by the draw). So the bound is the larger of 1e-10 and 100
    # times that spread (1e-11 elsewhere). The default mode is far where the order matters (measured 1e-5 to 3 cm)
    # and the same as the sequential one where it does not.
    scene = sequential(small(name))
    ref = CS184Reference(scene).rollout(12)
    ours = warpcloth.Simulator(scene, precision="float64").rollout(12)
    mean = warpcloth.Simulator(scene.with_simulation(provot="mean"), precision="float64").rollout(12)
    assert np.abs(ours - ref).max() < max(1e-10, 100.0 * reference_spread(scene, 12))
    if ORDER_MATTERS[name]:
        assert np.abs(mean - ref).max() > 1e-5
    else:
        assert np.array_equal(mean, ours)


@pytest.mark.slow
@pytest.mark.parametrize("name, frames", [("pinned2", 40), ("pinned4", 60), ("plane", 60), ("sphere", 50),
                                          ("selfCollision", 3)])
def test_shipped_scenes_reproduce_cs184_reference(name, frames):
    # The shipped 50 x 50 scenes, float64. Measured after these frames: 8e-12 to 8e-11, and selfCollision 6e-13;
    # later pinned2, sphere and selfCollision grow apart as the reference does from a start changed by 1e-14
    # (docs/model.md).
    scene = warpcloth.load_scene(SCENES / f"{name}.json")
    ref = CS184Reference(scene).rollout(frames)
    ours = warpcloth.Simulator(sequential(scene), precision="float64").rollout(frames)
    assert np.abs(ours - ref).max() < 1e-9


def test_variants_step_each_copy_as_its_own_cloth():
    scene = sequential(small("selfCollision"))
    ks = [3000.0, 5000.0, 8000.0]
    together = warpcloth.Simulator(scene, precision="float64", variants={"ks": ks}).rollout(5)
    for k, value in enumerate(ks):
        alone = warpcloth.Simulator(scene.with_cloth(ks=value), precision="float64").rollout(5)
        assert np.abs(together[:, k] - alone).max() < 1e-13


def test_gather_layout_matches_scatter_layout():
    scene = sequential(small("sphere"))
    a = warpcloth.Simulator(scene, precision="float64").rollout(10)
    b = warpcloth.Simulator(scene, precision="float64", options=warpcloth.SolverOptions(grid_passes=True)).rollout(10)
    assert np.abs(a - b).max() < 1e-12


# --- gradients over rollouts ------------------------------------------------------------------------------------


def provot_corrections(scene, frames):
    """Springs over 110% at the Provot stage's input, summed over the substeps of ``frames`` frames (counted over
    the grid's six directions)."""
    solver = Solver(scene, precision="float64")
    grid = build_grid(scene)
    springs = grid_springs(grid.nw, grid.nh)
    mat, state, between = solver.material(), solver.initial_state(), solver.new_intermediates()
    total = 0
    for _ in range(frames * scene.simulation.simulation_steps):
        solver.step(mat, state, state, between)
        x = between[-1].x.numpy()
        for d, (i, j) in enumerate(springs):
            total += int((np.linalg.norm(x[j] - x[i], axis=1) > 1.1 * grid.rest_length[d, i]).sum())
    return total


@pytest.mark.parametrize("name", ["pinned2", "pinned4"])
def test_rollout_gradient_matches_finite_differences(name):
    # 12 x 12, 10 frames: Provot corrects 302 (pinned2) and 1182 (pinned4) springs, from frame 8. Measured best
    # agreement 1e-9 to 2e-8.
    scene = sequential(small(name))
    frames = 10
    assert provot_corrections(scene, frames) > 200
    target = CS184Reference(scene_with(scene, {"ks": 4000.0, "damping": 0.3})).rollout(frames)
    objective = Objective(scene, target, ["ks", "damping"], frames=frames, precision="float64")
    checks = finite_difference_check(objective, rel_steps=(1e-5, 1e-6))
    for p in ("ks", "damping"):
        rows = [c for c in checks if c.name == p]
        assert rows[0].tape != 0.0
        assert min(c.rel_error for c in rows) < 1e-6, [(c.step, c.tape, c.fd) for c in rows]


def test_loss_and_grad_runs_the_sequential_step():
    # Against CS184's own motion with the scene's material, the sequential mode's loss is rounding; the default's is
    # not.
    scene = sequential(small("pinned4"))
    target = CS184Reference(scene).rollout(10)
    loss, grad = loss_and_grad(scene, target, ["ks"], precision="float64")
    mean_loss, _ = Objective(scene.with_simulation(provot="mean"), target, ["ks"], precision="float64")(grad=False)
    assert loss < 1e-20 and mean_loss > 1e-11  # measured 2e-10 (a 14 micrometre RMS distance) for the default
    assert grad["ks"] != 0.0


def test_cuda_forward_and_gradient_match_the_cpu(device):
    if device == "cpu":
        pytest.skip("compares a CUDA device with the CPU: run with --devices=cuda:0")
    scene = sequential(small("selfCollision"))
    cpu = warpcloth.Simulator(scene, precision="float64").rollout(5)
    gpu = warpcloth.Simulator(scene, precision="float64", device=device).rollout(5)
    assert np.abs(cpu - gpu).max() < 1e-12
    target = CS184Reference(scene_with(scene, {"ks": 4000.0})).rollout(5)
    results = [loss_and_grad(scene, target, ["ks", "damping"], precision="float64", device=d) for d in ("cpu", device)]
    (loss_cpu, grad_cpu), (loss_dev, grad_dev) = results
    assert loss_dev == pytest.approx(loss_cpu, rel=1e-9)
    for p in grad_cpu:
        assert grad_dev[p] == pytest.approx(grad_cpu[p], rel=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pinned2", "pinned4"])
def test_fit_recovers_cs184s_parameters(name):
    # 50 x 50, 20 frames, a target made by CS184's own step with ks 3000 and damping 0.3 (the scenes ship 5000 and
    # 0.2). Measured: ks and damping within 2e-6 and 8e-6 (the default mode: ks +1.6%).
    scene = warpcloth.load_scene(SCENES / f"{name}.json")
    truth = {"ks": 3000.0, "damping": 0.3}
    target = CS184Reference(scene_with(scene, truth)).rollout(20)
    result = warpcloth.fit(sequential(scene), target, ["ks", "damping"], frames=20)
    assert abs(result.params["ks"] / truth["ks"] - 1.0) < 0.03
    assert abs(result.params["damping"] / truth["damping"] - 1.0) < 0.05


# --- the scene key ----------------------------------------------------------------------------------------------


def test_scene_key_default_round_trip_and_refusals():
    scene = warpcloth.load_scene(SCENES / "pinned2.json")
    assert scene.simulation.provot == "mean"
    chosen = sequential(scene)
    assert parse_scene(chosen.to_dict()).simulation.provot == "sequential"
    for bad in ("Sequential", "", 1, None, ["sequential"]):
        with pytest.raises(SceneError, match=r"'simulation.provot' expected \"mean\" or \"sequential\""):
            scene.with_simulation(provot=bad)
