"""The CUDA self-collision's hash grid (warpcloth/self_collision.py ``HashGridStage``), run on the CPU: its size,
and the pushes it finds, against the oracle's."""

from __future__ import annotations

import numpy as np

from cases import F64_ATOL, oracle_stage, probe, state_of, variant
from warpcloth import self_collision
from warpcloth.self_collision import HashGridStage
from warpcloth.solver import Solver


def test_hash_grid_cells_span_the_cloth_within_a_cap_that_grows_with_the_masses():
    cells = self_collision.hash_grid_cells
    # Below the smallest cap (256): the cloth's span and the two cells a query reaches past it, at least 32.
    for span in (0.5, 10.0, 137.2, 253.9):
        assert cells(span, 64 * 64) == max(32, int(np.ceil(span)) + 2)
    # A cloth wider than the cap: a multiple of 64 cells, the first with HASH_CELLS_PER_MASS cells a mass or more.
    per_mass = self_collision.HASH_CELLS_PER_MASS
    last = 0
    for masses in (512 ** 2, 700 ** 2, 1024 ** 2, 1500 ** 2, 2048 ** 2, 4096 ** 2):
        got = cells(1e6, masses)
        assert got % 64 == 0 and 256 <= got <= self_collision.MAX_HASH_CELLS and got >= last
        assert got == 256 or (got ** 3 >= per_mass * masses > (got - 64) ** 3)
        last = got
    assert cells(1e6, 10 ** 9) == self_collision.MAX_HASH_CELLS
    # A fixed cap in place of the rule (SolverOptions.hash_grid_cells).
    assert cells(1e6, 2048 ** 2, 40) == 40 and cells(20.0, 2048 ** 2, 40) == 32 and cells(37.5, 10, 40) == 40


def test_a_hash_grid_that_wraps_the_cloth_still_gives_the_oracles_pushes():
    # With fewer cells than the cloth spans, distant masses share cells: more candidates, the same pushes.
    base = variant("selfCollision")
    scene = base.with_cloth(thickness=base.cloth.thickness / 3)  # spans 79 cells of 4 thicknesses
    last, x = probe(scene, "self_collision", np.random.default_rng(11))
    want = oracle_stage(scene, "self_collision", last, x, None)
    assert (np.abs(want - x).max(axis=1) > 0).sum() > 50, "the case must have many pairs within reach"
    solver = Solver(scene, device="cpu", precision="float64")
    for cap in (None, 32):  # the rule (79 + 2 cells: no wrap), then 32 cells: each axis wrapped 2.5 times over
        stage, dst = HashGridStage(solver.model, cap), solver.new_state()
        assert stage.cells == (81 if cap is None else 32)
        stage(solver.material(), state_of(solver, last, np.zeros_like(x)), state_of(solver, x, x - last), dst)
        np.testing.assert_allclose(dst.x.numpy(), want, rtol=0, atol=F64_ATOL, err_msg=f"cap {cap}")
