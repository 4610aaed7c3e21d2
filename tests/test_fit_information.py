"""Fits that find what the motion holds: a parameter that shows only late in the motion, parameters the target
cannot determine, several starts batched as copies of one rollout, and the uncertainty from the loss's curvature.

Small grids and few frames (the 50 x 50 case is measured in docs/gradients.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cases import small

import warpcloth
from warpcloth.diff import Objective, fit, scene_with
from warpcloth.diff import grad as grad_module
from warpcloth.diff.fit import INFORMATIVE


def late_sphere(n: int = 10):
    """The shipped sphere drape, cheaper: an n x n grid of the same 1 x 1 cloth, 10 substeps a frame, no
    self-collision, the sphere's top at 0.6 (the cloth falls from 1.0 and reaches it at frame 29 of 60)."""
    data = warpcloth.load_scene("sphere").to_dict()
    data["cloth"].update(num_width_points=n, num_height_points=n)
    data["sphere"].update(origin=[0.5, 0.4, 0.5])
    data["simulation"] = {"self_collision": False, "simulation_steps": 10}
    return warpcloth.parse_scene(data, source=f"sphere {n}x{n} raised")


LATE = {"ks": 5000.0, "damping": 0.2}
LATE_START = {"ks": 12000.0, "damping": 0.08}
LATE_FRAMES = 60


@pytest.fixture(scope="module")
def late_case():
    scene = late_sphere()
    target = warpcloth.Simulator(scene_with(scene, LATE)).rollout(LATE_FRAMES)
    return scene, target


def first_contact(scene, trajectory) -> int:
    o, r = np.asarray(scene.sphere.origin), scene.sphere.radius
    near = np.linalg.norm(trajectory - o, axis=2).min(axis=1) < r + 1e-3
    return int(np.argmax(near)) if near.any() else -1


def test_a_parameter_that_shows_only_late_is_found(late_case):
    scene, target = late_case
    contact = first_contact(scene, target)
    assert LATE_FRAMES // 3 < contact < LATE_FRAMES  # ks shows only late: a free fall stretches nothing
    result = fit(scene, target, ["ks", "damping"], frames=LATE_FRAMES, initial=LATE_START)
    errors = {k: abs(result.params[k] / v - 1.0) for k, v in LATE.items()}
    assert errors["ks"] < 0.03 and errors["damping"] < 0.01, (result.params, result.stop_reason, result.stages)
    assert result.determined == {"ks": True, "damping": True}
    assert result.stages[-1] == LATE_FRAMES and result.horizon_history[-1] == LATE_FRAMES
    assert result.onset["ks"] > result.onset["damping"]
    # Stages too short to see ks held it; the last fitted both.
    assert result.stage_params[0] == ["damping"] and result.stage_params[-1] == ["ks", "damping"], result.stage_params


def test_friction_without_contact_is_reported_undetermined(late_case):
    scene, target = late_case
    frames = 8  # the cloth is still falling freely
    assert first_contact(scene, target[:frames + 1]) == -1
    result = fit(scene, target, ["damping", "sphere_friction"], frames=frames,
                 initial={"damping": 0.1, "sphere_friction": 0.5})
    assert result.determined == {"damping": True, "sphere_friction": False}
    assert result.undetermined == ["sphere_friction"]
    assert result.params["sphere_friction"] == 0.5  # held where it started: nothing to fit it to
    assert result.sensitivity["sphere_friction"] < INFORMATIVE and result.onset["sphere_friction"] is None
    assert math.isinf(result.uncertainty["sphere_friction"])
    assert abs(result.params["damping"] / 0.2 - 1.0) < 0.01
    assert result.to_dict()["uncertainty"]["sphere_friction"] is None  # JSON has no infinity


def test_a_flat_direction_is_reported_undetermined():
    # Spring accelerations are ks / mass and gravity and damping do not depend on the mass: only ks / density
    # shows in the motion.
    scene = small("pinned2")
    target = warpcloth.Simulator(scene_with(scene, {"ks": 2000.0, "density": 150.0})).rollout(6)
    result = fit(scene, target, ["ks", "density"], frames=6, initial={"ks": 3000.0, "density": 150.0},
                 max_iterations=8)
    assert result.undetermined == ["ks", "density"], (result.sensitivity, result.hessian)
    assert min(result.sensitivity.values()) > INFORMATIVE  # each alone moves the cloth
    assert all(math.isinf(v) for v in result.uncertainty.values())
    assert result.params["ks"] / result.params["density"] == pytest.approx(2000.0 / 150.0, rel=0.01)


def test_batched_copies_give_each_point_its_own_loss_and_gradient():
    scene = small("pinned2")
    target = warpcloth.Simulator(scene_with(scene, {"ks": 2000.0, "damping": 0.5})).rollout(4)
    objective = Objective(scene, target, ["ks", "damping"], frames=4)
    points = [{"ks": 3000.0, "damping": 0.3}, {"ks": 1500.0, "damping": 0.6}, {"ks": 2000.0, "damping": 0.5}]
    batched = objective.evaluate_many(points)
    for point, (loss, grads) in zip(points, batched):
        want_loss, want_grads = objective(point)
        assert loss == pytest.approx(want_loss, rel=1e-5)
        for name in grads:
            assert grads[name] == pytest.approx(want_grads[name], rel=1e-4, abs=1e-12)
    traj = objective.trajectories(points[:2])
    assert np.allclose(traj[1], objective.trajectory(points[1]), atol=1e-6)


def test_starts_returns_the_best_of_k_and_all_k(monkeypatch):
    scene = small("pinned2")
    truth = {"ks": 2000.0, "damping": 0.5}
    target = warpcloth.Simulator(scene_with(scene, truth)).rollout(8)
    copies = []
    original = grad_module.Rollout.__init__

    def recording(self, *args, **kwargs):
        copies.append(kwargs.get("copies", 1))
        original(self, *args, **kwargs)

    monkeypatch.setattr(grad_module.Rollout, "__init__", recording)
    result = fit(scene, target, ["ks", "damping"], frames=8, starts=3, max_iterations=20)
    monkeypatch.undo()
    assert 3 in copies  # the three searches' rollouts ran as copies of one
    assert len(result.starts) == 3
    assert result.loss == min(r.loss for r in result.starts)
    assert [r.params for r in result.starts if r.loss == result.loss] == [result.params]
    assert result.starts[0].initial == {"ks": 5000.0, "damping": 0.2}  # the first start is the scene's
    assert len({tuple(r.initial.values()) for r in result.starts}) == 3
    assert all(r.starts == [] for r in result.starts)
    assert result.evaluations == sum(r.evaluations for r in result.starts)
    assert abs(result.params["ks"] / truth["ks"] - 1.0) < 0.01, [(r.initial, r.params) for r in result.starts]
    # Explicit starting points: the better one wins.
    result = fit(scene, target, ["ks", "damping"], frames=8, max_iterations=3, curriculum=None,
                 starts=[{"ks": 9000.0, "damping": 0.05}, {"ks": 2100.0, "damping": 0.48}])
    assert [r.initial for r in result.starts] == [{"ks": 9000.0, "damping": 0.05}, {"ks": 2100.0, "damping": 0.48}]
    assert result.params == result.starts[1].params and result.loss < result.starts[0].loss
    with pytest.raises(ValueError, match="starts"):
        fit(scene, target, ["ks"], frames=8, starts=0)


def test_uncertainty_is_positive_and_shrinks_with_more_frames():
    scene = small("pinned2")
    truth = {"ks": 2000.0, "damping": 0.5}
    clean = warpcloth.Simulator(scene_with(scene, truth)).rollout(12)
    noisy = clean + np.random.default_rng(1).normal(scale=2e-3, size=clean.shape)  # 2 mm on 2 cm spacing
    short = fit(scene, noisy, ["ks", "damping"], frames=6, initial={"ks": 2200.0, "damping": 0.45}, curriculum=None)
    long = fit(scene, noisy, ["ks", "damping"], frames=12, initial={"ks": 2200.0, "damping": 0.45}, curriculum=None)
    for r in (short, long):
        assert all(r.determined.values())
        assert all(0.0 < v < math.inf for v in r.uncertainty.values()), r.uncertainty
        # One standard deviation means something: the truth lies within a few of them.
        for name, value in truth.items():
            assert abs(r.params[name] - value) < 4.0 * r.uncertainty[name], (name, r.params, r.uncertainty)
    for name in truth:
        assert long.uncertainty[name] < short.uncertainty[name], (short.uncertainty, long.uncertainty)


def test_gauss_newton_hessian_matches_differences_of_the_tape_gradient():
    scene = small("pinned2")
    truth = {"ks": 2000.0, "damping": 0.5}
    target = warpcloth.Simulator(scene_with(scene, truth), precision="float64").rollout(8)
    # Started at the optimum: the fit has nothing to do but to tell the curvature there.
    result = fit(scene, target, ["ks", "damping"], frames=8, precision="float64", initial=truth, curriculum=None)
    assert result.params == truth or result.loss < 1e-20
    objective = Objective(scene, target, ["ks", "damping"], frames=8, precision="float64")
    names, h = ["ks", "damping"], 1e-3
    fd = np.zeros((2, 2))
    for j, name in enumerate(names):
        grads = []
        for sign in (1.0, -1.0):
            point = dict(result.params)
            point[name] *= math.exp(sign * h)
            _, g = objective(point)
            grads.append(np.array([g[n] * point[n] for n in names]))  # gradient in log space
        fd[:, j] = (grads[0] - grads[1]) / (2 * h)
    fd = 0.5 * (fd + fd.T)
    gn = np.array(result.hessian)
    assert np.allclose(gn, fd, rtol=0.05, atol=0.05 * np.abs(fd).max()), (gn, fd)
    assert all(0.0 < v < math.inf for v in result.uncertainty.values())


def test_a_gradient_that_is_not_finite_is_backed_off_from(monkeypatch):
    """A float32 gradient can overflow over a long horizon where the loss does not: the search must treat such a
    point as diverged and back off, never step to NaN parameters."""
    scene = small("pinned2")
    truth = {"ks": 2000.0, "damping": 0.5}
    target = warpcloth.Simulator(scene_with(scene, truth)).rollout(8)
    original = Objective.evaluate_many
    poisoned = []

    def overflowing_above(limit):
        def evaluate_many(self, points, frames=None, grad=True):
            out = original(self, points, frames=frames, grad=grad)
            for k, point in enumerate(points):
                if grad and point["ks"] > limit:
                    poisoned.append(dict(point))
                    out[k] = (out[k][0], {n: math.nan for n in out[k][1]})
            return out
        return evaluate_many

    # Everywhere: the fit stops at its start and says why.
    monkeypatch.setattr(Objective, "evaluate_many", overflowing_above(0.0))
    with pytest.raises(warpcloth.DivergenceError, match="gradient is not finite over 8 frames"):
        fit(scene, target, ["ks", "damping"], frames=8, initial={"ks": 3000.0, "damping": 0.4}, curriculum=None)
    # Poisoned beyond a ks short of the target: the search backs off there, and the Gauss-Newton steps (which need
    # no gradient) carry the fit on to the target.
    poisoned.clear()
    monkeypatch.setattr(Objective, "evaluate_many", overflowing_above(1800.0))
    result = fit(scene, target, ["ks", "damping"], frames=8, initial={"ks": 1200.0, "damping": 0.6}, curriculum=None)
    monkeypatch.undo()
    assert poisoned, "the search never reached the poisoned region: the case tests nothing"
    assert all(math.isfinite(v) for v in result.params.values()), result.stop_reason
    assert abs(result.params["ks"] / truth["ks"] - 1.0) < 0.01, result.params


def test_remaining_says_how_far_a_stopped_search_is_from_the_minimum():
    """A fit cut short by its iteration limit is off by far more than its noise-based uncertainty; ``remaining``
    (the Gauss-Newton step left) must say by about how much, and be small once the fit has converged."""
    scene = small("pinned2")
    truth = {"ks": 2000.0, "damping": 0.5}
    target = warpcloth.Simulator(scene_with(scene, truth)).rollout(12)
    start = {"ks": 3000.0, "damping": 0.4}
    stopped = fit(scene, target, ["ks", "damping"], frames=12, initial=start, curriculum=None, max_iterations=1)
    assert stopped.stop_reason.startswith("stopped")
    for name, value in truth.items():
        error = abs(stopped.params[name] - value)
        assert error > 10 * stopped.uncertainty[name]  # the case: the uncertainty alone would mislead
        assert stopped.remaining[name] == pytest.approx(error, rel=0.25), (name, error, stopped.remaining)
    assert stopped.to_dict()["remaining"] == stopped.remaining
    converged = fit(scene, target, ["ks", "damping"], frames=12, initial=start, curriculum=None)
    for name, value in truth.items():
        assert converged.remaining[name] < 1e-4 * value, converged.remaining
