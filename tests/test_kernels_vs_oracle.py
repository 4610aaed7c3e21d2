"""The Warp kernels against the NumPy oracle (tests/oracle.py), stage by stage and for whole steps, on the CPU.

Every pass alone (``Solver.run_pass``: a stage, or the stages one launch fuses) gets inputs built so that the stage has work to do (masses crossing the
plane, inside the sphere, within self-collision reach, springs beyond 110%), and its output is compared with the
oracle's on the same inputs. Short rollouts compare whole steps. Scenes: the five shipped ones and variants of them
(spring types disabled, extra pins, a sphere and a plane together, a batch of copies with different materials).

On the CPU the forward solver runs its own kernels (each spring and pair once, with atomics) and keeps a
self-collision neighbour list across steps; the tests at the end check that list's bookkeeping (reuse, staleness,
overflow) and run the gather kernels and per-step hash grid that CUDA uses, on the CPU.

Tolerances: see tests/cases.py.
"""

from __future__ import annotations


import numpy as np
import pytest

import oracle
from cases import (F32_ATOL, F64_ATOL, GATHER, SCENE_NAMES, STAGE_CASES, grid_passes_of, grid_passes_start,
                   material_for, copy_scenes, oracle_rollout, pass_names, perturbed_start, separate_passes, shipped,
                   stage_case, state_of, variant, warp_rollout)
from warpcloth.grid_passes import uniform_rest_lengths
from warpcloth.options import SolverOptions
from warpcloth.simulator import Simulator
from warpcloth.solver import Solver

@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("case", STAGE_CASES)
def test_each_stage_alone(case, precision):
    scene = variant(case)
    solver = Solver(scene, device="cpu", precision=precision)
    mat = solver.material()
    for k, stage in enumerate(pass_names(solver)):
        last, x, v, want, ok = stage_case(case, stage)
        dst = solver.new_state()
        solver.run_pass(k, mat, state_of(solver, last, np.zeros_like(last)), state_of(solver, x, v), dst)
        got_x, got_v = dst.x.numpy().astype(np.float64), dst.v.numpy().astype(np.float64)
        # The state's v is this step's displacement: verlet's is measured from its input, the others' from last.
        want_v = want - (x if stage == "verlet" else last)
        if precision == "float64":
            np.testing.assert_allclose(got_x, want, rtol=0, atol=F64_ATOL, err_msg=stage)
            np.testing.assert_allclose(got_v, want_v, rtol=0, atol=F64_ATOL, err_msg=stage)
        else:
            assert ok.mean() > 0.97, (stage, ok.mean())  # the plane probe puts 2% of the masses on the plane
            np.testing.assert_allclose(got_x[ok], want[ok], rtol=0, atol=F32_ATOL, err_msg=stage)
            np.testing.assert_allclose(got_v[ok], want_v[ok], rtol=0, atol=F32_ATOL, err_msg=stage)
        assert not np.array_equal(want, x), f"{stage} had nothing to do: the probe misses its case"


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("case", ["sphere+plane:small20", "pinned2:small20:pins"])
def test_each_stage_alone_batched(case, precision):
    # Three copies in one launch, each with its own material and its own positions, all in the same place: the
    # self-collision of one copy must not see the others.
    scene = variant(case)
    copies = 3
    solver = Solver(scene, device="cpu", precision=precision, copies=copies)
    mat = material_for(solver, copy_scenes(scene, copies))
    for k, stage in enumerate(pass_names(solver)):
        last, x, v, want, ok = stage_case(case, stage, copies)
        dst = solver.new_state()
        solver.run_pass(k, mat, state_of(solver, last, v), state_of(solver, x, v), dst)
        got = dst.x.numpy().astype(np.float64)
        if precision == "float64":
            np.testing.assert_allclose(got, want, rtol=0, atol=F64_ATOL, err_msg=stage)
        else:
            np.testing.assert_allclose(got[ok], want[ok], rtol=0, atol=F32_ATOL, err_msg=stage)


# --- whole steps -------------------------------------------------------------------------------------------------


# 50 x 50 scenes for a few steps (the oracle's brute-force self-collision is the cost), small ones for longer.
ROLLOUT_CASES = [(name, 2) for name in SCENE_NAMES] + [
    ("sphere+plane:small12", 40),
    ("pinned4:small16", 40),
    ("selfCollision:small14", 40),
    ("pinned2:no-self-collision", 10),
]


@pytest.mark.parametrize("case,steps", ROLLOUT_CASES)
def test_rollout_float64(case, steps, device):
    got = warp_rollout(case, steps, "float64", device=device)
    want = oracle_rollout(case, steps)
    np.testing.assert_allclose(got, want, rtol=0, atol=F64_ATOL)


# The two-pass step CUDA uses (kernels/grid_step.py), run on the CPU: without self-collision the colliders join the
# Verlet pass; a horizontal cloth takes the uniform rest lengths, a vertical one (selfCollision) reads them; pins or
# none; a batch of copies with different materials.
GRID_PASS_CASES = [
    ("sphere+plane:small12:no-self-collision", 40, 1),
    ("sphere+plane:small12", 20, 1),
    ("pinned4:small16:no-self-collision", 40, 1),
    ("selfCollision:small14:no-self-collision", 40, 1),
    ("plane:small12:no-self-collision", 40, 1),
    ("sphere+plane:small12:no-self-collision", 20, 3),
    ("sphere+plane:small12:no-self-collision:friction-ramp", 40, 1),
]


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("case,steps,copies", GRID_PASS_CASES)
def test_grid_passes_rollout(case, steps, copies, precision):
    steps = steps if precision == "float64" else min(steps, 10)  # float32: see F32_ROLLOUT_ATOL
    got = warp_rollout(case, steps, precision, copies=copies, options=GATHER)
    want = oracle_rollout(case, steps, copies=copies)
    np.testing.assert_allclose(got, want, rtol=0, atol=F64_ATOL if precision == "float64" else F32_ROLLOUT_ATOL)


def test_grid_passes_fuse_only_what_the_scene_allows():
    cases = ("sphere+plane:small12:no-self-collision", "sphere+plane:small12", "pinned2:no-self-collision")
    solvers = {case: Solver(variant(case), device="cpu", options=GATHER) for case in cases}
    assert {case: pass_names(s) for case, s in solvers.items()} == {
        "sphere+plane:small12:no-self-collision": ["verlet+plane+sphere+provot"],
        "sphere+plane:small12": ["verlet", "self_collision", "plane", "sphere", "provot"],
        "pinned2:no-self-collision": ["verlet+provot"],
    }
    # The physics stages are named the same whatever the layout.
    for case, s in solvers.items():
        assert s.stage_names == Solver(variant(case), device="cpu").stage_names


def test_rollout_float64_batched(device):
    got = warp_rollout("sphere+plane:small12", 20, "float64", copies=3, device=device)
    np.testing.assert_allclose(got, oracle_rollout("sphere+plane:small12", 20, copies=3), rtol=0, atol=F64_ATOL)


# float32 rollouts from the crumpled start: each step adds about half an ulp per mass and the springs, Provot and
# the self-collision spread it to neighbours; measured 4e-7 at most over these few steps. Longer float32 runs part
# from float64 by much more as soon as rounding decides one threshold differently (a plane crossing, a Provot
# count: 1e-3 after 40 steps on sphere+plane:small12), so these rollouts stay short. A wrong kernel is off by far
# more than 5e-6 (a dropped push or spring moves masses by >= 1e-4 within one step here).
F32_ROLLOUT_ATOL = 5e-6


@pytest.mark.parametrize("case,steps", [(name, 2) for name in SCENE_NAMES] + [("sphere+plane:small12", 10)])
def test_rollout_float32(case, steps, device):
    got = warp_rollout(case, steps, "float32", device=device)
    want = oracle_rollout(case, steps)
    np.testing.assert_allclose(got, want, rtol=0, atol=F32_ROLLOUT_ATOL)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_simulator_frames_with_and_without_graph(precision, device):
    # Whole frames through the user-facing Simulator, replayed from a captured graph or launched one by one, from
    # the crumpled start: both give the same bits, and they follow the oracle.
    case = "sphere+plane:small12"
    scene = variant(case)
    x, x_last = perturbed_start(scene)
    frames = []
    for graph in (False, True):
        sim = Simulator(scene, device=device, precision=precision, graph=graph)
        sim.state.x.assign(x)
        sim.state.v.assign(x - x_last)
        frames.append(sim.rollout(2))
        if not graph and device == "cpu":  # the CPU's list went stale within these frames, so the graph must have
            assert _self_collision_stage(sim.solver).rebuilds > 2  # rebuilt it in its replays
    np.testing.assert_array_equal(frames[0], frames[1])
    steps = scene.simulation.simulation_steps
    want = oracle_rollout(case, 2 * steps)[::steps]
    if precision == "float64":
        np.testing.assert_allclose(frames[0], want, rtol=0, atol=F64_ATOL)
    else:  # 60 steps: loose, see F32_ROLLOUT_ATOL; this checks that the float32 frames are the right frames
        np.testing.assert_allclose(frames[0], want, rtol=0, atol=1e-2)


# --- the CPU self-collision's neighbour list ------------------------------------------------------------------


def _self_collision_stage(solver):
    return solver.self_collision


def test_neighbour_list_overflow_looks_in_the_cells():
    # With room for one listed pair per mass, most masses of the crumpled start have more: they must find them in
    # the cells of the build instead, and the rollout must still match the oracle.
    case, steps = "selfCollision:small14", 20
    scene = variant(case)
    solver = Solver(scene, device="cpu", precision="float64", options=SolverOptions(neighbour_list_capacity=1))
    x, x_last = perturbed_start(scene)
    state = state_of(solver, x, x - x_last)
    mat = solver.material()
    for _ in range(steps):
        solver.step(mat, state, state)
    stage = _self_collision_stage(solver)
    assert stage.list.neighbours.shape[1] == 1 and stage.list.neighbour_count.numpy().max() > 1
    np.testing.assert_allclose(state.x.numpy(), oracle_rollout(case, steps)[-1], rtol=0, atol=F64_ATOL)


def test_neighbour_list_is_kept_while_valid_and_rebuilt_when_stale():
    scene = variant("pinned4:small16")
    solver = Solver(scene, device="cpu", precision="float64")
    stage = _self_collision_stage(solver)
    mat = solver.material()
    x, x_last = perturbed_start(scene)
    skin = 0.5 * 2 * scene.cloth.thickness

    def run(positions):
        dst = solver.new_state()
        stage(mat, state_of(solver, x_last, np.zeros_like(x)), state_of(solver, positions, np.zeros_like(x)), dst)
        np.testing.assert_allclose(dst.x.numpy(), oracle.self_collision(scene, positions), rtol=0, atol=F64_ATOL)
        return stage.rebuilds

    assert run(x) == 1  # the first call builds
    rng = np.random.default_rng(5)
    # Each mass moves less than skin / 2: the list holds every pair in reach.
    assert run(x + rng.uniform(-0.28, 0.28, x.shape) * skin) == 1
    # The whole cloth moves by 3 skins: pairs keep their distances, the list is kept.
    assert run(x + np.array([3.0, -1.5, 2.0]) * skin) == 1
    # A deformation beyond what the list allows: rebuilt.
    assert run(x + rng.uniform(-1.0, 1.0, x.shape) * skin) == 2


# --- the CUDA and differentiable path's kernels, run on the CPU -------------------------------------------------


@pytest.mark.parametrize("case", ["sphere+plane", "pinned2:small20:pins", "selfCollision"])
def test_gather_kernels_and_hash_grid_stage(case):
    # CUDA and the differentiable solver use the gather kernels (kernels/grid_step.py) and (CUDA) a hash grid built
    # every step; the CPU forward solver does not. Run them here on the CPU, stage by stage (the differentiable
    # solver's stages, the hash grid for the self-collision), in float64, against the oracle.
    from warpcloth.self_collision import HashGridStage

    solver = Solver(variant(case), device="cpu", precision="float64", differentiable=True)
    mat = solver.material()
    hash_grid = HashGridStage(solver.model)
    assert solver.stage_names[0] == "verlet" and solver.stage_names[-1] == "provot"
    for stage in solver.stage_names:
        last, x, v, want, _ = stage_case(case, stage)
        dst = solver.new_state()
        src, before = state_of(solver, x, v), state_of(solver, last, np.zeros_like(last))
        if stage == "self_collision":
            hash_grid(mat, before, src, dst)
        else:
            solver.run_stage(stage, mat, before, src, dst)
        np.testing.assert_allclose(dst.x.numpy(), want, rtol=0, atol=F64_ATOL, err_msg=stage)


def test_neighbour_list_first_build_for_a_tiny_cloth():
    # A cloth smaller than the skin, all of it within reach of itself: the first call must build the list even
    # though every mass "moved" by the same amount from wherever the unbuilt list says it was.
    scene = shipped("pinned2").with_cloth(num_width_points=4, num_height_points=3, width=0.004, height=0.003,
                                          pinned=[[0, 0]])
    solver = Solver(scene, device="cpu", precision="float64")
    x = oracle.grid_positions(scene)
    dst = solver.new_state()
    solver.run_stage("self_collision", solver.material(), state_of(solver, x, 0 * x), state_of(solver, x, 0 * x), dst)
    want = oracle.self_collision(scene, x)
    assert not np.array_equal(want, x)
    np.testing.assert_allclose(dst.x.numpy(), want, rtol=0, atol=F64_ATOL)


def test_grid_passes_take_rest_lengths_as_numbers_only_where_they_are_uniform():
    flat = Solver(variant("pinned2"), device="cpu", options=GATHER)
    vertical = Solver(variant("selfCollision"), device="cpu", options=GATHER)
    uniform = [uniform_rest_lengths(s.grid.rest_length, s.grid.has_spring) for s in (flat, vertical)]
    assert uniform[1] is None
    spacing = 1.0 / 49.0
    np.testing.assert_allclose(uniform[0], spacing * np.array([1, 1, np.sqrt(2), np.sqrt(2), 2, 2]), rtol=1e-6)
    np.testing.assert_allclose(np.array(grid_passes_of(flat).rest_uniform), uniform[0], rtol=1e-6)
    with pytest.raises(ValueError, match="forward-only"):
        Solver(variant("pinned2"), device="cpu", differentiable=True, options=GATHER)


@pytest.mark.parametrize("tile_rows", [4, 8])
@pytest.mark.parametrize("case,copies", [("sphere+plane:small12:no-self-collision", 3), ("pinned2:wide70x9", 1)])
def test_grid_passes_tiled_layout_updates_every_mass_as_the_row_major_one(case, copies, tile_rows):
    # The tiled layout only changes which thread updates which mass (tiles of 4 x 64 or 8 x 32 masses, here
    # overhanging the grid in x and y): one step of the two passes as separate stages must give the row-major
    # result bit for bit.
    scene, solver, mat, x, start = grid_passes_start(case, copies)
    results = []
    for rows in (0, tile_rows):
        mid, end = separate_passes(grid_passes_of(solver, tile_rows=rows), mat, start, solver)
        results.append((mid.x.numpy().copy(), end.x.numpy().copy(), end.v.numpy().copy()))
    assert np.isfinite(results[0][1]).all() and not np.array_equal(results[0][1], np.tile(x, (copies, 1)))
    for got, want in zip(results[1], results[0]):
        np.testing.assert_array_equal(got, want)


def test_solver_options_refuse_a_layout_that_does_not_exist():
    for bad in (dict(tile_rows=3), dict(tile_rows=-1), dict(hash_grid_cells=8), dict(neighbour_list_capacity=0),
                dict(neighbour_list_lead=-1.0)):
        with pytest.raises(ValueError, match="SolverOptions"):
            SolverOptions(**bad)
