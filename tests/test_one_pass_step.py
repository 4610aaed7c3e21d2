"""The one-pass grid step (kernels/grid_step.py ``grid_step_kernel``), a CUDA layout for scenes without self-collision.

Its blocks stage positions in shared memory and share their masses' new positions, which the CPU runs only with
``wp.config.enable_cpu_blocks`` (each block's threads as fibers); the arithmetic is the two passes', so a step
must give their result bit for bit, whatever the block shape and wherever blocks overhang the grid.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from test_kernels_vs_oracle import (F64_ATOL, grid_passes_of, grid_passes_start, oracle_rollout, perturbed_start,
                                    separate_passes, state_of, unwritten_state, variant)
from warpcloth import grid_passes
from warpcloth.simulator import Simulator
from warpcloth.solver import Solver


@pytest.fixture
def cpu_blocks(monkeypatch):
    # CPU blocks on, and the one-pass step chosen where it applies (two passes are the shipped CUDA default: the
    # one-pass form measured slower, see warpcloth/grid_passes.py).
    monkeypatch.setattr(grid_passes, "CUDA_STEP_REGION", (16, 8))
    before = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield
    wp.config.enable_cpu_blocks = before


# Pins or none, the plane and the sphere, uniform rest lengths or read per spring (the vertical selfCollision
# cloth), a batch of three materials, a grid wider than any block; blocks of 8 x 8 (4 x 4 masses written each), 16 x 8
# and 32 x 16 threads, and blocks whose threads take two or four masses each.
ONE_PASS_CASES = [
    ("sphere+plane:small12:no-self-collision", 3, (8, 8)),
    ("sphere+plane:small12:no-self-collision", 1, (16, 8)),
    ("pinned4:small16:no-self-collision", 1, (8, 8)),
    ("selfCollision:small14:no-self-collision", 1, (16, 8)),
    ("plane:small24:pins:no-self-collision", 2, (32, 16)),
    ("pinned2:wide70x9:no-self-collision", 1, (32, 16)),
    # Several masses per thread, one in each band of rows: 8 x 12 masses by 8 x 6 threads, 16 x 16 by 16 x 4.
    ("sphere+plane:small12:no-self-collision", 2, (8, 12, 2)),
    ("pinned4:small16:pins:no-self-collision", 1, (16, 16, 4)),
    ("selfCollision:small14:no-self-collision", 1, (16, 16, 4)),
]


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("case,copies,region", ONE_PASS_CASES)
def test_one_pass_step_is_the_two_passes_bit_for_bit(cpu_blocks, case, copies, region, precision):
    scene, solver, mat, x, start = grid_passes_start(case, copies, precision)

    two = grid_passes_of(solver, scene, step_region=False)
    _, want = separate_passes(two, mat, start, solver)

    one = grid_passes_of(solver, scene, step_region=region)
    assert one.one_pass and not two.one_pass
    got = unwritten_state(solver)  # every mass must be written
    one.run_step(mat, start, start, got)

    moved = want.x.numpy()
    assert np.isfinite(moved).all() and not np.array_equal(moved, np.tile(x, (copies, 1)).astype(moved.dtype))
    np.testing.assert_array_equal(got.x.numpy(), want.x.numpy())
    np.testing.assert_array_equal(got.v.numpy(), want.v.numpy())


def test_one_pass_step_is_chosen_only_without_self_collision_between(cpu_blocks):
    names = {case: Solver(variant(case), device="cpu", grid_passes=True).stage_names
             for case in ("sphere+plane:small12:no-self-collision", "sphere+plane:small12", "pinned2:no-self-collision")}
    assert names == {
        "sphere+plane:small12:no-self-collision": ["verlet+plane+sphere+provot"],
        "sphere+plane:small12": ["verlet", "self_collision", "plane", "sphere", "provot"],
        "pinned2:no-self-collision": ["verlet+provot"],
    }
    # The differentiable solver keeps its stages (each one's gradient is checked alone).
    assert Solver(variant("pinned2:no-self-collision"), device="cpu", differentiable=True).stage_names == [
        "verlet", "provot"]


def test_one_pass_step_needs_cpu_blocks_on_the_cpu():
    scene = variant("pinned2:no-self-collision")
    solver = Solver(scene, device="cpu", grid_passes=True)
    assert solver.stage_names == ["verlet", "provot"]  # the CPU default: two passes
    with pytest.raises(ValueError, match="enable_cpu_blocks"):
        grid_passes_of(solver, scene, step_region=(32, 16))


def test_one_pass_step_follows_the_oracle(cpu_blocks):
    case, steps = "sphere+plane:small12:no-self-collision", 40
    scene = variant(case)
    solver = Solver(scene, device="cpu", precision="float64", grid_passes=True)
    assert solver.stage_names == ["verlet+plane+sphere+provot"]
    mat = solver.material()
    x, x_last = perturbed_start(scene)
    state = state_of(solver, x, x - x_last)
    scratch = solver.scratch()
    traj = [state.x.numpy().copy()]
    for _ in range(steps):
        solver.step(mat, state, state, scratch)  # in place: through the scratch state
        traj.append(state.x.numpy().copy())
    np.testing.assert_allclose(np.stack(traj), oracle_rollout(case, steps), rtol=0, atol=F64_ATOL)


@pytest.mark.parametrize("graph", [False, True])
def test_simulator_alternates_states_for_a_one_pass_step(cpu_blocks, graph):
    # An odd number of substeps per frame: each frame ends in the other state, and a captured frame must replay
    # from the right one. Frames must match the two-pass simulator's (run without CPU blocks) bit for bit.
    scene = variant("sphere+plane:small12:no-self-collision").with_simulation(simulation_steps=7)
    x, x_last = perturbed_start(scene)
    runs = []
    for blocks in (True, False):
        wp.config.enable_cpu_blocks = blocks
        sim = Simulator(scene, device="cpu", precision="float64", graph=graph, grid_passes=True)
        assert (sim.solver.stage_names == ["verlet+plane+sphere+provot"]) == blocks
        sim.state.x.assign(x)
        sim.state.v.assign(x - x_last)
        runs.append(sim.rollout(3))
    wp.config.enable_cpu_blocks = True
    assert not np.array_equal(runs[0][3], runs[0][0])
    np.testing.assert_array_equal(runs[0], runs[1])
