"""Fitting: recovering the material a target was simulated with, on small grids (the 50 x 50 fits of the issue are
timed in benchmarks/fit_speed.py), with noise and sparse frames, and the ``warpcloth fit`` command."""

from __future__ import annotations

import argparse
import json
import numpy as np
import pytest

import warpcloth
from cases import small
from warpcloth.diff import fit, scene_with
from warpcloth.apps.fit_cli import add_fit_command
from warpcloth.diff.fit import horizon_stages

TRUTH = {"ks": 2000.0, "damping": 0.5}  # the scenes start at ks 5000, damping 0.2: 2.5 times off each


def relative_errors(result, truth):
    return {k: abs(result.params[k] / v - 1.0) for k, v in truth.items()}


def test_fit_recovers_ks_and_damping_on_a_pinned_cloth():
    scene = small("pinned2")
    target = warpcloth.Simulator(scene_with(scene, TRUTH)).rollout(12)
    result = fit(scene, target, ["ks", "damping"], frames=12)
    assert max(relative_errors(result, TRUTH).values()) < 0.01, (result.params, result.stop_reason)
    assert result.stop_reason.startswith("converged")
    assert result.initial == {"ks": 5000.0, "damping": 0.2}
    assert len(result.loss_history) == len(result.param_history) == len(result.horizon_history) > 3
    assert result.horizon_history[-1] == 12 and result.stages[-1] == 12
    assert result.loss < 1e-3 * result.loss_history[0]
    assert result.scene.cloth.ks == pytest.approx(result.params["ks"]) and result.wall_time > 0


def test_fit_recovers_ks_and_damping_with_sphere_contact():
    scene = small("sphere")
    truth = {"ks": 2000.0, "damping": 0.1}
    target = warpcloth.Simulator(scene_with(scene, truth)).rollout(12)
    result = fit(scene, target, ["ks", "damping"], frames=12)
    assert max(relative_errors(result, truth).values()) < 0.01, (result.params, result.stop_reason)


def test_fit_through_plane_contact_truncates_the_gradient():
    # A flat cloth landing flat on a plane: ks and density do not change its motion, damping does, and the frames
    # after the landing (frame 7) must not spoil the fit (the exact gradient grows ~25-fold per frame there).
    scene = small("plane")
    truth = {"damping": 0.1}
    target = warpcloth.Simulator(scene_with(scene, truth)).rollout(12)
    result = fit(scene, target, ["damping"], frames=12)
    assert result.settings["truncate"] == scene.simulation.simulation_steps  # "auto" with a plane
    assert relative_errors(result, truth)["damping"] < 0.01, (result.params, result.stop_reason)


def test_fit_with_noise_and_with_few_frames():
    scene = small("pinned2")
    target = warpcloth.Simulator(scene_with(scene, TRUTH)).rollout(12)
    noisy = target + np.random.default_rng(0).normal(scale=1e-3, size=target.shape)  # 1 mm on 2 cm spacing
    result = fit(scene, noisy, ["ks", "damping"], frames=12)
    assert max(relative_errors(result, TRUTH).values()) < 0.03, result.params
    sparse = {4: target[4], 8: target[8], 12: target[12]}
    result = fit(scene, sparse, ["ks", "damping"], frames=12)
    assert result.stages == horizon_stages([4, 8, 12], 12) == [4, 8, 12]
    assert max(relative_errors(result, TRUTH).values()) < 0.01, result.params


def test_fit_density_and_friction():
    scene = small("sphere")
    truth = {"density": 100.0, "friction": 0.6}
    target = warpcloth.Simulator(scene_with(scene, truth)).rollout(10)
    result = fit(scene, target, ["density", "friction"], frames=10)
    assert max(relative_errors(result, truth).values()) < 0.02, result.params


def test_fit_checks_its_arguments():
    scene = small("pinned2")
    target = warpcloth.Simulator(scene).rollout(3)
    with pytest.raises(ValueError, match="outside its bounds"):
        fit(scene, target, ["ks"], initial={"ks": 1e9})
    with pytest.raises(ValueError, match="curriculum"):
        fit(scene, target, ["ks"], curriculum=[2, 1])
    with pytest.raises(ValueError, match="not among the fitted"):
        fit(scene, target, ["ks"], initial={"damping": 0.3})


def test_fit_command_writes_the_fitted_scene_and_a_report(tmp_path, capsys):
    scene = small("pinned2")
    truth_scene = scene_with(scene, TRUTH)
    scene_path, target_path = tmp_path / "scene.json", tmp_path / "target.usda"
    scene_path.write_text(json.dumps(scene.to_dict()))
    warpcloth.write_usd(target_path, truth_scene, warpcloth.Simulator(truth_scene).rollout(12))
    parser = argparse.ArgumentParser()
    add_fit_command(parser.add_subparsers())
    out, report = tmp_path / "fitted.json", tmp_path / "report.json"
    args = parser.parse_args(["fit", str(scene_path), "--target", str(target_path), "--params", "ks,damping",
                              "--out", str(out), "--report", str(report)])
    assert args.run(args) == 0
    printed = capsys.readouterr().out
    assert "stage 1/" in printed and "ks = " in printed and f"wrote {out}" in printed
    fitted = warpcloth.load_scene(out)
    assert abs(fitted.cloth.ks / 2000.0 - 1) < 0.01 and abs(fitted.cloth.damping / 0.5 - 1) < 0.01
    data = json.loads(report.read_text())
    assert data["target_scene_values"] == TRUTH
    assert max(abs(e) for e in data["relative_error"].values()) < 0.01
    assert data["history"][0]["params"] == {"ks": 5000.0, "damping": 0.2} and data["stop_reason"]
    assert "short of the minimum" not in printed and set(data["remaining"]) == {"ks", "damping"}
    # Cut short after one step: the command says how far off the values still are.
    args = parser.parse_args(["fit", str(scene_path), "--target", str(target_path), "--params", "ks,damping",
                              "--max-iterations", "1", "--no-curriculum"])
    assert args.run(args) == 0
    assert "short of the minimum: the Gauss-Newton step left is" in capsys.readouterr().out
    # Bad input: exit code 2 and a message, nothing written.
    args = parser.parse_args(["fit", str(scene_path), "--target", str(target_path), "--params", "ks,sphere_friction"])
    assert args.run(args) == 2
    assert "no sphere" in capsys.readouterr().err
