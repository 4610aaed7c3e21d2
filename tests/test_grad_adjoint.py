"""The hand-written adjoint of a substep (kernels/grid_adjoint.py, warpcloth/diff/substep_adjoint.py) against central
finite differences and against Warp's generated adjoints on the tape, float64, on small grids.

One substep from inputs where its non-smooth stages have work to do (springs past 110% and in the ramp of Provot's
weights, masses entering the plane or the sphere, with and without the friction ramp, pairs within the
self-collision's reach), checked to be active: the adjoint of a random linear functional of the end state against
central differences along a random direction of the start state and the material (steps of 2e-8 and 1e-8,
extrapolated: Provot's weights ramp in over 0.5% of a spring's limit, 1e-4 of length, where the substep's
curvature is large), and the
adjoint's every entry against the tape's through the differentiable solver. Pinned masses are left out of the
directions and the comparison: their adjoint is passed on without the self-collision's share (it changes no other
mass and no material derivative, as a pinned mass never moves). Then whole rollouts: the hand-written gradient
against the tape's over the horizons of tests/test_grad_rollout.py.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import warp as wp
from cases import small

import warpcloth
from warpcloth.diff.loss import load_target
from warpcloth.diff.params import material_values, scene_with
from warpcloth.diff.rollout import Rollout, warn_hand_on_cuda
from warpcloth.diff.substep_adjoint import SubstepAdjoint
from warpcloth.model import build_grid, grid_positions
from warpcloth.scene import Scene, parse_scene
from warpcloth.solver import Solver, State

H = 2e-8
FIELDS = ("ks", "damping", "mass", "sphere_friction", "plane_friction")
MATERIAL = {"ks": 5000.0, "damping": 0.01, "mass": 0.06, "sphere_friction": 0.3, "plane_friction": 0.4}


def substep_case(case: str, rng: np.random.Generator) -> tuple[Scene, np.ndarray, np.ndarray]:
    """A scene of tests/cases.py ``small`` (pinned at one corner) and a start state ``(x, v)`` for one substep."""
    name, _, ramp = case.partition(":")
    scene = small(name, n=10).with_cloth(pinned=[[0, 0]])
    if ramp:
        scene = scene.with_simulation(friction_ramp=0.003)
    c = scene.cloth
    spacing = c.width / (c.num_width_points - 1)
    x = grid_positions(scene)
    v = rng.normal(scale=spacing / 50.0, size=x.shape)
    if name == "pinned2":  # springs well past 110%, others in the ramp of their weights
        x = x + rng.normal(scale=spacing / 5.0, size=x.shape)
    elif name == "plane":  # about half of the masses cross the plane in this substep
        x[:, 1] = scene.plane.point[1] + rng.uniform(1e-4, 2e-3, len(x))
        v[:, 1] = -rng.uniform(0.0, 4e-3, len(x))
    elif name == "sphere":  # the masses over the sphere at its surface, half of them inside
        o, r = np.asarray(scene.sphere.origin), scene.sphere.radius
        d = x - o
        d[:, 1] = np.sqrt(np.maximum(r * r - d[:, 0] ** 2 - d[:, 2] ** 2, 0.0))
        x = o + d / np.linalg.norm(d, axis=1, keepdims=True) * r * rng.uniform(0.98, 1.01, (len(x), 1))
    elif name == "selfCollision":  # reach above the spacing: neighbours push each other
        x = x + rng.normal(scale=spacing / 10.0, size=x.shape)
    return scene, x, v


def hand_substep(hand: SubstepAdjoint, material, x, v, wx=None, wv=None):
    """One recorded substep from (x, v); with the weights, their functional's adjoint: (x0, v0) and the material."""
    vec3 = hand.solver.vec3
    source = State(wp.array(x, dtype=vec3), wp.array(v, dtype=vec3))
    hand.ensure(1)
    loss = wp.zeros(1, dtype=wp.float64)
    hand.forward(material, source, 1, [None], 0.0, loss)
    end = hand.chain[1]
    if wx is None:
        return end.x.numpy(), end.v.numpy()
    hand.adjoint.x.assign(wp.array(wx, dtype=vec3))
    hand.adjoint.v.assign(wp.array(wv, dtype=vec3))
    hand.backward(material, 1, [None], 0.0, carry=True)
    grads = {f: getattr(material, f).grad.numpy()[0] for f in FIELDS}
    return hand.adjoint.x.numpy(), hand.adjoint.v.numpy(), grads


def was_active(case: str, scene: Scene, hand: SubstepAdjoint, x0: np.ndarray) -> bool:
    record = hand._records[0]
    x1, x2 = record.x1.numpy(), record.x2.numpy()
    name = case.partition(":")[0]
    if name == "pinned2":
        a, b, _, rest = build_grid(scene).spring_list()
        ratio = np.linalg.norm(x2[a] - x2[b], axis=1) / (1.1 * rest)
        return bool((ratio > 1.0).mean() > 0.05 and ((ratio > 0.995) & (ratio < 1.0)).any())
    if name == "plane":
        p, nrm = np.asarray(scene.plane.point), np.asarray(scene.plane.normal)
        return bool((((x1 - p) @ nrm) * ((x0 - p) @ nrm) < 0).mean() > 0.2)
    if name == "sphere":
        return bool((np.linalg.norm(x1 - scene.sphere.origin, axis=1) < scene.sphere.radius).mean() > 0.2)
    return bool((record.lists.found.numpy() > 0).mean() > 0.5)


@pytest.mark.parametrize("gather", [False, True], ids=["scatter", "gather"])  # the CPU's layout, and CUDA's
@pytest.mark.parametrize("case", ["pinned2", "plane", "plane:ramp", "sphere", "sphere:ramp", "selfCollision"])
def test_substep_adjoint_matches_finite_differences_and_the_tape(case, gather):
    rng = np.random.default_rng(11)
    scene, x, v = substep_case(case, rng)
    solver = Solver(scene, precision="float64", differentiable=True)
    hand = SubstepAdjoint(solver, graph=False, gather=gather)
    free = (build_grid(scene).pinned == 0)[:, None]
    wx, wv = rng.normal(size=x.shape), rng.normal(size=x.shape)
    dx, dv = rng.normal(size=x.shape) * free, rng.normal(size=x.shape)
    dmat = {f: rng.normal() * MATERIAL[f] for f in FIELDS}

    material = solver.material(**MATERIAL, requires_grad=True)
    adj_x, adj_v, grads = hand_substep(hand, material, x, v, wx, wv)
    assert was_active(case, scene, hand, x)
    directional = np.sum(adj_x * dx) + np.sum(adj_v * dv) + sum(grads[f] * dmat[f] for f in FIELDS)

    def functional(h: float) -> float:
        m = solver.material(**{f: MATERIAL[f] + h * dmat[f] for f in FIELDS})
        end_x, end_v = hand_substep(hand, m, x + h * dx, v + h * dv)
        return float(np.sum(wx * end_x) + np.sum(wv * end_v))

    # Central differences at H and H / 2, extrapolated (Richardson).
    fd_h, fd_h2 = ((functional(h) - functional(-h)) / (2 * h) for h in (H, H / 2))
    fd = (4.0 * fd_h2 - fd_h) / 3.0
    assert abs(directional - fd) <= 1e-6 * abs(fd), (directional, fd)

    # Warp's generated adjoint of the differentiable solver's stages, on the tape.
    taped = solver.material(**MATERIAL, requires_grad=True)
    start = State(wp.array(x, dtype=solver.vec3, requires_grad=True), wp.array(v, dtype=solver.vec3, requires_grad=True))
    end = solver.new_state(requires_grad=True)
    tape = wp.Tape()
    with tape:
        solver.step(taped, start, end, solver.new_intermediates(requires_grad=True))
    tape.backward(grads={end.x: wp.array(wx, dtype=solver.vec3), end.v: wp.array(wv, dtype=solver.vec3)})
    scale = np.abs(start.x.grad.numpy()).max()
    np.testing.assert_allclose(adj_x * free, start.x.grad.numpy() * free, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(adj_v, start.v.grad.numpy(), rtol=0, atol=1e-10 * np.abs(adj_v).max())
    for f in FIELDS:
        assert grads[f] == pytest.approx(getattr(taped, f).grad.numpy()[0], rel=1e-9, abs=1e-12 * abs(grads["ks"])), f


ROLLOUTS = {  # scene: frames (tests/test_grad_rollout.py's horizons, over which each scene's stage is active)
    "pinned2": 10,
    "pinned4": 10,
    "sphere": 8,
    "plane": 8,
    "selfCollision": 6,
    "pinned2:no-self-collision": 10,  # Verlet and Provot alone
    "sphere:no-self-collision": 8,  # the colliders alone between them
    "sphere:plane": 10,  # both colliders: a plane through the sphere, 2 cm below its top
}


def rollout_scene(name: str) -> Scene:
    base, _, change = name.partition(":")
    scene = small(base)
    if change == "no-self-collision":
        return scene.with_simulation(self_collision=False)
    if change == "plane":
        data = scene.to_dict()
        top = data["sphere"]["origin"][1] + data["sphere"]["radius"]
        data["plane"] = {"point": [0.0, top - 0.02, 0.0], "normal": [0.0, 1.0, 0.0], "friction": 0.4}
        return parse_scene(data, source="sphere and plane")
    return scene


@pytest.mark.parametrize("name", list(ROLLOUTS))
def test_rollout_gradient_is_the_tapes(name, device):
    frames = ROLLOUTS[name]
    scene = rollout_scene(name)
    changes = {"ks": 4000.0, "damping": 0.3, "density": 180.0}
    changes.update({f"{k}_friction": 0.6 for k in ("plane", "sphere") if getattr(scene, k) is not None})
    other = scene_with(scene, changes)
    target = load_target(warpcloth.Simulator(other, precision="float64").rollout(frames), scene.cloth.num_points)
    results = {}
    for adjoint in ("hand", "tape"):
        rollout = Rollout(scene, device=device, precision="float64", adjoint=adjoint)
        results[adjoint] = rollout.evaluate(material_values(scene), target, frames)
    hand, tape = results["hand"], results["tape"]
    assert hand.loss[0] == pytest.approx(tape.loss[0], rel=1e-12)
    scale = max(abs(tape.grad[f][0]) for f in ("damping", "plane_friction", "sphere_friction"))
    for f in FIELDS:
        # ks and mass have no effect on a flat landing on the plane: 0 against the tape's rounding.
        assert hand.grad[f][0] == pytest.approx(tape.grad[f][0], rel=1e-9, abs=1e-12 * scale), f


def test_hand_written_adjoint_refuses_what_it_does_not_cover():
    scene = small("pinned2").with_simulation(provot="sequential")
    with pytest.raises(ValueError, match="hand-written adjoint covers grid cloths"):
        Rollout(scene, adjoint="hand")
    assert Rollout(scene)._hand is None  # "auto" takes the tape


def test_hand_written_adjoint_on_cuda_is_asked_for_with_a_warning():
    # Its CUDA passes have been measured wrong on a large cloth: asked for there, it says so; on the CPU it is silent.
    with pytest.warns(RuntimeWarning, match=r"adjoint='hand' on cuda:0: .* check them against adjoint='tape'"):
        warn_hand_on_cuda(wp.get_device("cuda:0") if wp.get_cuda_device_count() else _StandInCuda())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Rollout(small("pinned2"), adjoint="hand")._hand is not None


class _StandInCuda:
    """What warn_hand_on_cuda reads of a CUDA device, where the machine has none."""

    is_cuda = True

    def __str__(self) -> str:
        return "cuda:0"


@pytest.mark.parametrize("name", ["sphere", "selfCollision"])
def test_cpu_and_cuda_layouts_agree_over_a_segment(name):
    # CUDA's layout (gather passes, hash-grid pairs, Provot's sums gathered again) run on the CPU against the
    # CPU's, over a segment of 20 substeps with loss terms at two of them: the same loss and gradient but for the
    # order of the sums.
    scene, x, v = substep_case(name, np.random.default_rng(5))  # contact, or pairs, from the first substep
    solver = Solver(scene, precision="float64", differentiable=True)
    start = State(wp.array(x, dtype=solver.vec3), wp.array(v, dtype=solver.vec3))
    target = wp.array(grid_positions(scene) - 0.01, dtype=solver.vec3)
    targets = [target if i in (9, 19) else None for i in range(20)]
    results = []
    for gather in (False, True):
        hand = SubstepAdjoint(solver, graph=False, gather=gather)
        hand.ensure(20)
        material = solver.material(**MATERIAL, requires_grad=True)
        loss = wp.zeros(1, dtype=wp.float64)
        hand.forward(material, start, 20, targets, 1e-3, loss)
        hand.backward(material, 20, targets, 1e-3, carry=False)
        results.append((loss.numpy()[0], {f: getattr(material, f).grad.numpy()[0] for f in FIELDS}))
        if name == "selfCollision":
            assert hand.pairs.most_found > 0
    (loss_scatter, grad_scatter), (loss_gather, grad_gather) = results
    assert grad_scatter["sphere_friction" if name == "sphere" else "plane_friction"] != 0.0
    assert loss_gather == pytest.approx(loss_scatter, rel=1e-12)
    for f in FIELDS:
        assert grad_gather[f] == pytest.approx(grad_scatter[f], rel=1e-9, abs=1e-12 * abs(grad_scatter["damping"])), f


def test_cuda_layout_sums_each_copys_gradient_on_its_own():
    # CUDA's layout sums the masses' derivatives in two passes, by chunks of each copy's masses: two copies with
    # different materials over a segment each get the gradient of the copy simulated alone.
    scene, x, v = substep_case("sphere", np.random.default_rng(7))
    target = grid_positions(scene) - 0.01
    ks, damping = (5000.0, 3000.0), (0.01, 0.02)

    def segment(copies: int, k: slice) -> dict[str, np.ndarray]:
        solver = Solver(scene, precision="float64", differentiable=True, copies=copies)
        hand = SubstepAdjoint(solver, graph=False, gather=True)
        hand.ensure(5)
        start = State(wp.array(np.tile(x, (copies, 1)), dtype=solver.vec3),
                      wp.array(np.tile(v, (copies, 1)), dtype=solver.vec3))
        material = solver.material(**dict(MATERIAL, ks=ks[k], damping=damping[k]), requires_grad=True)
        targets = [None, None, wp.array(target, dtype=solver.vec3), None, None]
        hand.forward(material, start, 5, targets, 1e-3, wp.zeros(copies, dtype=wp.float64))
        hand.backward(material, 5, targets, 1e-3, carry=False)
        return {f: getattr(material, f).grad.numpy() for f in FIELDS}

    both = segment(2, slice(0, 2))
    for k in range(2):
        alone = segment(1, slice(k, k + 1))
        for f in FIELDS:
            assert both[f][k] != 0.0 or f == "plane_friction", f  # the sphere scene has no plane
            assert both[f][k] == pytest.approx(alone[f][0], rel=1e-12), f


def test_copies_have_the_gradients_of_their_own_rollouts():
    # Two materials as copies of one rollout (the fit's batched starts): each copy's loss and gradient are those of
    # its own rollout alone.
    scene = small("selfCollision")
    target = load_target(warpcloth.Simulator(scene.with_cloth(ks=4000.0), precision="float64").rollout(3),
                         scene.cloth.num_points)
    values = [dict(material_values(scene), ks=ks, damping=d) for ks, d in ((5000.0, 0.002), (3000.0, 0.004))]
    batched = Rollout(scene, precision="float64", copies=2).evaluate(
        {k: np.array([v[k] for v in values]) for k in values[0]}, target, 3)
    for k, v in enumerate(values):
        alone = Rollout(scene, precision="float64").evaluate(v, target, 3)
        assert batched.loss[k] == pytest.approx(alone.loss[0], rel=1e-12)
        for f in FIELDS:
            assert batched.grad[f][k] == pytest.approx(alone.grad[f][0], rel=1e-9, abs=1e-15), f


@pytest.mark.parametrize("checkpoint", [None, 7])
def test_replayed_graphs_give_the_launches_gradients(device, checkpoint):
    # The hand-written passes replayed as graphs (on CUDA every pass from its second run; on the CPU the forward
    # runs without records: the checkpoint pass, the loss alone) against the same passes launched one by one, over
    # three materials: the first run, a capture, and a replay with a material the capture never saw.
    scene = small("selfCollision")
    frames = 3
    truth = warpcloth.Simulator(scene.with_cloth(ks=4000.0, damping=0.3), precision="float64").rollout(frames)
    target = load_target(truth, scene.cloth.num_points)
    rollouts = {g: Rollout(scene, device=device, precision="float64", checkpoint=checkpoint, graph=g)
                for g in (False, True)}
    for ks, damping in ((5000.0, 0.002), (4500.0, 0.003), (3000.0, 0.0025)):
        values = {"ks": ks, "damping": damping}
        plain, graphed = (rollouts[g].evaluate(values, target, frames) for g in (False, True))
        assert graphed.loss == pytest.approx(plain.loss, rel=1e-12)
        for f in ("ks", "damping", "mass", "plane_friction"):
            assert plain.grad[f][0] != 0.0
            assert graphed.grad[f][0] == pytest.approx(plain.grad[f][0], rel=1e-12), f
        loss_only = rollouts[True].evaluate(values, target, frames, grad=False)
        assert loss_only.loss == pytest.approx(plain.loss, rel=1e-12)


def test_loss_and_grad_and_fit_take_the_adjoint_they_are_given():
    # The public entry points pass `adjoint` through: the two give the same derivatives, and a wrong name is refused.
    scene = small("pinned2")
    target = warpcloth.Simulator(scene.with_cloth(ks=0.8 * scene.cloth.ks), precision="float64").rollout(3)
    hand = warpcloth.loss_and_grad(scene, target, ["ks", "damping"], precision="float64", adjoint="hand")
    tape = warpcloth.loss_and_grad(scene, target, ["ks", "damping"], precision="float64", adjoint="tape")
    assert hand[0] == pytest.approx(tape[0], rel=1e-12)
    for name in ("ks", "damping"):
        assert hand[1][name] != 0.0 and hand[1][name] == pytest.approx(tape[1][name], rel=1e-9)
    result = warpcloth.fit(scene, target, ["ks"], precision="float64", max_iterations=2, adjoint="tape")
    assert result.settings["adjoint"] == "tape"
    with pytest.raises(ValueError, match="adjoint must be"):
        warpcloth.loss_and_grad(scene, target, ["ks"], adjoint="generated")


def test_replayed_passes_read_the_material_and_state_they_are_given(device):
    # The passes' graphs (on the CPU the forward runs without records, on CUDA every pass from its second run) replay
    # the arrays they were captured with: three materials and a second velocity array through the same buffers
    # must each give what the passes launched one by one give, not a replay of an earlier material's run.
    scene, x, v = substep_case("pinned2", np.random.default_rng(3))  # springs stretched: ks matters at once
    solver = Solver(scene, device=device, precision="float64", differentiable=True)
    vec3 = solver.vec3
    target = wp.array(grid_positions(scene) - 0.01, dtype=vec3, device=device)
    targets = [target if i in (1, 3) else None for i in range(4)]
    runs = [(5000.0, 0.01, 0), (3000.0, 0.02, 0), (2000.0, 0.03, 0), (2000.0, 0.03, 1)]  # (ks, damping, which v)
    results = {}
    for graph in (False, True):
        hand = SubstepAdjoint(solver, graph=graph)
        hand.ensure(4)
        state = State(wp.empty(len(x), dtype=vec3, device=device), wp.empty(len(x), dtype=vec3, device=device))
        velocities = [state.v, wp.empty(len(x), dtype=vec3, device=device)]
        out = []
        materials = {}  # the last run reuses the material of the one before, with another v array
        for ks, damping, which in runs:
            material = materials.setdefault((ks, damping), solver.material(ks=ks, damping=damping, requires_grad=True))
            moved = State(state.x, velocities[which])
            moved.x.assign(x)
            moved.v.assign(v)
            loss = wp.zeros(1, dtype=wp.float64, device=device)
            hand.advance(material, moved, 3, targets[:3], 1e-3, loss)
            hand.forward(material, moved, 4, targets, 1e-3, loss)
            hand.backward(material, 4, targets, 1e-3, carry=False)
            out.append((moved.x.numpy().copy(), loss.numpy()[0], material.ks.grad.numpy()[0],
                        material.damping.grad.numpy()[0], hand.adjoint.x.numpy().copy()))
        results[graph] = out
    for k, (plain, graphed) in enumerate(zip(results[False], results[True])):
        for a, b in zip(plain, graphed):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=0, err_msg=f"run {k}")
    first, second = results[False][0], results[False][1]
    assert np.abs(first[0] - second[0]).max() > 1e-6 and first[2] != second[2]  # the materials differ in effect
    np.testing.assert_allclose(results[False][3][0], results[False][2][0], rtol=1e-12)  # same values, other v array
