"""The accuracy measures, the automatic substep choice and the stability prediction, on small fast cases."""

from pathlib import Path

import numpy as np
import pytest

from warpcloth import load_scene
from warpcloth.apps.accuracy.sweep import (
    SweepSettings,
    choose_substeps,
    errors,
    run_samples,
    same_material,
    stable_substeps,
    sweep,
)
from warpcloth.model import BENDING_KS_SCALE, build_grid
from warpcloth.stability import stable_timestep, stiffness_factor

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def small_pinned2(n=12):
    """pinned2 on an n x n grid with the 50 x 50 scene's mass per point (so its stability limit)."""
    sc = load_scene(SCENES / "pinned2.json")
    return sc.with_cloth(num_width_points=n, num_height_points=n, density=150.0 * n * n / 2500,
                         thickness=0.0095 * 49 / (n - 1), pinned=[[0, 0], [n - 1, 0]])


def rms_over(frames, a, b):
    return max(float(np.sqrt(np.mean(np.sum((a.samples[f] - b.samples[f]) ** 2, axis=1)))) for f in frames)


def test_error_measures():
    rng = np.random.default_rng(1)
    x = rng.uniform(size=(50, 3))
    shifted = x + np.array([0.0, 0.003, 0.004])
    e = errors(shifted, x)
    assert e["rms"] == pytest.approx(0.005) and e["max"] == pytest.approx(0.005)
    assert e["centroid"] == pytest.approx(0.005)
    # The chamfer distance ignores which point is which: a relabelled cloth has the same shape.
    e = errors(x[rng.permutation(50)], x)
    assert e["chamfer"] == pytest.approx(0.0, abs=1e-12) and e["rms"] > 0.1


def test_error_falls_with_substeps_at_first_order():
    # A short horizon (0.1 s) against float64 at 320 substeps: each doubling of the substeps halves the error.
    sc = same_material(small_pinned2())
    frames = [3, 9]
    ref = run_samples(sc, 320, "float64", frames)
    errs = [rms_over(frames, run_samples(sc, s, "float64", frames), ref) for s in (10, 20, 40)]
    assert errs[0] > errs[1] > errs[2] > 0.0
    for coarse, fine in zip(errs, errs[1:]):
        assert 1.6 < coarse / fine < 3.0
    # float32 tracks float64 closely here (its rounding is far below the truncation error).
    f32 = run_samples(sc, 20, "float32", frames)
    assert abs(rms_over(frames, f32, ref) - errs[1]) < 0.1 * errs[1]


@pytest.mark.parametrize("tolerance", [1e-3, 1e-4])
def test_choose_substeps_meets_its_tolerance(tolerance):
    sc = small_pinned2()
    horizon = 0.1
    chosen = choose_substeps(sc, tolerance, precision="float64", horizon=horizon)
    assert chosen >= stable_substeps(same_material(sc))
    # Check against a converged run over the same horizon.
    frames = list(range(1, 10))
    ref = run_samples(same_material(sc), 640, "float64", frames)
    error = rms_over(frames, run_samples(same_material(sc), chosen, "float64", frames), ref)
    assert error <= tolerance
    # ... and it is not wasteful: half the count misses the tolerance (or is below the stability start).
    half = max(chosen // 2, 1)
    if half >= stable_substeps(same_material(sc)):
        assert rms_over(frames, run_samples(same_material(sc), half, "float64", frames), ref) > 0.5 * tolerance


def test_choose_substeps_float32_and_its_limits():
    sc = small_pinned2()
    s32 = choose_substeps(sc, 1e-3, precision="float32", horizon=0.05)
    s64 = choose_substeps(sc, 1e-3, precision="float64", horizon=0.05)
    assert s32 == s64  # float32's rounding is far below 1 mm here
    with pytest.raises(ValueError, match="float64"):
        # 1e-7 needs more substeps than float32 can represent (or rounding above it): float64 is the advice.
        choose_substeps(sc, 1e-7, precision="float32", horizon=0.02)
    with pytest.raises(ValueError, match="tolerance"):
        choose_substeps(sc, 0.0)


def test_stable_substeps_respect_the_predicted_limit():
    sc = small_pinned2()
    s = stable_substeps(sc)
    assert 1.0 / (90.0 * s) <= 0.9 * stable_timestep(sc) < 1.0 / (90.0 * (s - 1))
    stiff = sc.with_cloth(ks=1e6)
    assert stable_substeps(stiff) > 30  # CS184's 30 are not enough for ks = 1e6 at 0.06 kg per point


def stiffness_matrix(sc):
    """The (3N, 3N) Hessian of the spring energy at rest, from the spring list (an independent construction)."""
    c = sc.cloth
    grid = build_grid(sc)
    a, b, kind, _ = grid.spring_list()
    enabled = np.array([c.enable_structural, c.enable_shearing, c.enable_bending])[kind]
    k = np.where(kind == 2, BENDING_KS_SCALE * c.ks, c.ks) * enabled
    x = grid.rest_positions
    n = (x[b] - x[a]) / np.linalg.norm(x[b] - x[a], axis=1)[:, None]
    K = np.zeros((3 * grid.num_points, 3 * grid.num_points))
    for ai, bi, ki, ni in zip(a, b, k, n):
        block = ki * np.outer(ni, ni)
        for i, j, s in ((ai, ai, 1), (bi, bi, 1), (ai, bi, -1), (bi, ai, -1)):
            K[3 * i:3 * i + 3, 3 * j:3 * j + 3] += s * block
    return K


@pytest.mark.parametrize("springs", [(True, True, True), (True, False, False), (True, True, False)])
def test_stable_timestep_bounds_the_stiffest_mode(springs):
    # The predicted limit 2 / omega with omega^2 = c ks / m bounds the stiffest mode of a real (finite) grid,
    # and is tight: a 16 x 16 grid's stiffest mode is within 10% of the infinite grid's.
    structural, shearing, bending = springs
    sc = small_pinned2(16).with_cloth(enable_structural=structural, enable_shearing=shearing, enable_bending=bending)
    lam = np.linalg.eigvalsh(stiffness_matrix(sc)).max() / sc.cloth.ks
    c = stiffness_factor(sc)
    assert lam <= c * (1 + 1e-9)
    assert lam > 0.9 * c
    assert {(True, True, True): 8.0, (True, False, False): 4.0}.get(springs, c) == pytest.approx(c)


def test_stiffness_factor_of_degenerate_grids():
    sc = small_pinned2()
    assert stiffness_factor(sc.with_cloth(num_width_points=1, num_height_points=1, pinned=[])) == 0.0
    assert stable_timestep(sc.with_cloth(num_width_points=1, num_height_points=1, pinned=[])) == np.inf
    assert stiffness_factor(sc.with_cloth(num_width_points=1, num_height_points=8, pinned=[])) == pytest.approx(4.0)


def test_sweep_records_refusals_divergences_and_errors(tmp_path):
    sc = small_pinned2(8)
    settings = SweepSettings(substeps=(1, 10, 300), precisions=("float32",), times=(0.05,), rest_time=0.3,
                             reference_substeps=600)
    result = sweep({"tiny": sc}, settings)
    runs = {r["substeps"]: r for r in result["scenes"]["tiny"]["runs"] if not r["forced"]}
    forced = [r for r in result["scenes"]["tiny"]["runs"] if r["forced"]]
    assert runs[1]["status"] == "diverged" and runs[1]["diverged_frame"] >= 1
    assert "stability limit" in runs[1]["message"]
    assert runs[300]["status"] == "refused" and "float32 cannot represent" in runs[300]["message"]
    # The refused setting also runs with the check skipped, to show what the refusal prevents.
    assert [r["substeps"] for r in forced] == [300] and forced[0]["status"] == "ok"
    assert runs[10]["status"] == "ok" and set(runs[10]["errors"]) == set(result["times"])
    assert runs[10]["wall_s_per_simulated_s"] > 0.0
    ref = result["scenes"]["tiny"]["reference"]
    assert set(ref["self"]) == set(result["times"]) and all(v["rms"] >= 0.0 for v in ref["self"].values())

    pytest.importorskip("matplotlib")
    from warpcloth.apps.accuracy.report import write_all

    paths = write_all(str(tmp_path), result, command="test")
    assert [Path(p).name for p in paths] == ["accuracy.json", "accuracy.md", "accuracy.png"]
    text = (tmp_path / "accuracy.md").read_text()
    assert "Which setting to pick" in text and "refused" in text and "diverged at frame" in text
