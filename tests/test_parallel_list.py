"""The self-collision over a neighbour list built in parallel and kept over steps (warpcloth/parallel_list.py, a
CUDA option), run on the CPU: every step must give the oracle's pushes, across rebuilds and for masses whose lists
overflow, and a cloth moving as a whole must not make the list stale."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from test_kernels_vs_oracle import F64_ATOL, oracle_stage, perturbed_start, state_of, variant
from warpcloth import parallel_list, self_collision
from warpcloth.parallel_list import ParallelListStage
from warpcloth.solver import Solver


def drive(stage, solver, scene, x, x_last, v, steps):
    """Steps the stage along x + k v and compares each step with the oracle; returns how many steps it moved."""
    mat = solver.material()
    moved = 0
    for k in range(steps):
        positions = x + k * v
        dst = solver.new_state()
        stage(mat, state_of(solver, x_last + k * v, v), state_of(solver, positions, v), dst)
        want = oracle_stage(scene, "self_collision", x_last + k * v, positions, None)
        np.testing.assert_allclose(dst.x.numpy(), want, rtol=0, atol=F64_ATOL)
        moved += int(not np.array_equal(want, positions))
    return moved


@pytest.mark.parametrize("list_pairs,blocks", [(32, False), (3, False), (32, True)])
def test_kept_list_gives_the_oracles_pushes_across_rebuilds(monkeypatch, list_pairs, blocks):
    # The crumpled cloth drifting fast as a whole (0.5 skin a step) with a scatter of 0.08 skin a step about that:
    # the box of the displacements grows by the scatter alone, so the list lasts several steps. With room for 3
    # pairs most masses overflow and query the build's cells instead. With CPU blocks the box is reduced over
    # blocks of threads, as on CUDA (otherwise each CPU thread is its own block).
    monkeypatch.setattr(parallel_list, "LIST_PAIRS", list_pairs)
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", blocks)
    scene = variant("selfCollision:small14")
    solver = Solver(scene, device="cpu", precision="float64")
    stage = ParallelListStage(solver, self_collision.SKIN)
    skin = self_collision.SKIN * 2.0 * scene.cloth.thickness
    x, x_last = perturbed_start(scene)
    rng = np.random.default_rng(9)
    v = np.array([0.4, 0.3, 0.0]) * skin + rng.uniform(-0.04, 0.04, x.shape) * skin
    moved = drive(stage, solver, scene, x, x_last, v, 80)
    assert moved > 40  # there were pushes to get right
    assert ((stage.found.numpy() > list_pairs).sum() > 50) == (list_pairs == 3)
    # The scatter alone brings two masses up to 0.08 * sqrt(3) * 2 skin closer a step: a build every few steps.
    assert 5 <= stage.builds <= 25


def test_a_still_cloth_builds_once():
    scene = variant("selfCollision:small14")
    solver = Solver(scene, device="cpu", precision="float64")
    stage = ParallelListStage(solver, self_collision.SKIN)
    x, x_last = perturbed_start(scene)
    drive(stage, solver, scene, x, x_last, np.zeros_like(x), 5)
    assert stage.builds == 1


def test_hash_grid_cells_span_the_cloth_within_a_cap_that_grows_with_the_masses(monkeypatch):
    cells = parallel_list.hash_grid_cells
    # Below the smallest cap (256): the cloth's span and the two cells a query reaches past it, at least 32.
    for span in (0.5, 10.0, 137.2, 253.9):
        assert cells(span, 64 * 64) == max(32, int(np.ceil(span)) + 2)
    # A cloth wider than the cap: a multiple of 64 cells, the first with HASH_CELLS_PER_MASS cells a mass or more.
    per_mass = parallel_list.HASH_CELLS_PER_MASS
    last = 0
    for masses in (512 ** 2, 700 ** 2, 1024 ** 2, 1500 ** 2, 2048 ** 2, 4096 ** 2):
        got = cells(1e6, masses)
        assert got % 64 == 0 and 256 <= got <= parallel_list.MAX_HASH_CELLS and got >= last
        assert got == 256 or (got ** 3 >= per_mass * masses > (got - 64) ** 3)
        last = got
    assert cells(1e6, 10 ** 9) == parallel_list.MAX_HASH_CELLS
    monkeypatch.setattr(parallel_list, "HASH_CELLS_CAP", 40)  # a fixed cap in place of the rule
    assert cells(1e6, 2048 ** 2) == 40 and cells(20.0, 2048 ** 2) == 32 and cells(37.5, 10) == 40


def test_a_hash_grid_that_wraps_the_cloth_still_gives_the_oracles_pushes(monkeypatch):
    # With fewer cells than the cloth spans, distant masses share cells: more candidates, the same pushes.
    from test_kernels_vs_oracle import oracle_stage, probe, variant
    from warpcloth.self_collision import _hash_grid_stage

    base = variant("selfCollision")
    scene = base.with_cloth(thickness=base.cloth.thickness / 3)  # spans 79 cells of 4 thicknesses
    last, x = probe(scene, "self_collision", np.random.default_rng(11))
    want = oracle_stage(scene, "self_collision", last, x, None)
    assert (np.abs(want - x).max(axis=1) > 0).sum() > 50, "the case must have many pairs within reach"
    solver = Solver(scene, device="cpu", precision="float64")
    for cap in (None, 32):  # the rule (79 + 2 cells: no wrap), then 32 cells: each axis wrapped 2.5 times over
        monkeypatch.setattr(parallel_list, "HASH_CELLS_CAP", cap)
        stage, dst = _hash_grid_stage(solver), solver.new_state()
        stage(solver.material(), state_of(solver, last, np.zeros_like(x)), state_of(solver, x, x - last), dst)
        np.testing.assert_allclose(dst.x.numpy(), want, rtol=0, atol=F64_ATOL, err_msg=f"cap {cap}")
