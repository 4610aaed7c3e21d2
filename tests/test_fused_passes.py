"""The fused two passes (warpcloth/grid_passes.py ``fused``, the forward CUDA default where no self-collision comes
between): the Verlet pass keeps its new positions to itself and the Provot pass corrects v in place, reading and
writing it only for the masses it moves.

They must give the two separate passes' result (the row-major exact layout, the differentiable solver's) bit for bit,
into a separate state and over their input, in every forward layout, and the solver must step in place with them.
The cases are chosen so that Provot corrects some masses and not others (asserted), or the in-place update of v
would go untested.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import warpcloth.solver as solver_module
from test_kernels_vs_oracle import (grid_passes_of, grid_passes_start, perturbed_start, separate_passes, state_of,
                                    unwritten_state, variant)
from warpcloth.grid_passes import GridPasses
from warpcloth.simulator import Simulator
from warpcloth.solver import Solver


def copy_of(solver: Solver, state):
    out = solver.new_state()
    out.x.assign(state.x)
    out.v.assign(state.v)
    return out


CASES = [
    ("sphere+plane:small12:no-self-collision", 3),
    ("pinned4:small16:pins:no-self-collision", 1),
    ("selfCollision:small14", 2),
    ("pinned2:wide70x9", 1),
]
LAYOUTS = {
    "row-major": dict(tile_rows=0, fast_math=False),
    "tiles of 8 rows": dict(tile_rows=8, fast_math=False),
    "tiles, Provot edge form": dict(tile_rows=4, fast_math=False, provot_split=False),
    "tiles, 2 masses a thread": dict(tile_rows=4, fast_math=False, column=2),
    "tiles, 3 masses a thread": dict(tile_rows=2, fast_math=False, column=3),
    "patches 16x8x2": dict(patch=(16, 8, 2)),
}


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("case,copies", CASES)
def test_fused_passes_are_the_two_passes_bit_for_bit(case, copies, layout, precision):
    scene, solver, mat, x, start = grid_passes_start(case, copies, precision)
    separate = grid_passes_of(solver, scene, fused=False, step_region=False)
    assert not separate.fused
    mid, want = separate_passes(separate, mat, start, solver)
    corrected = (want.v.numpy() != mid.v.numpy()).any(axis=1)
    assert corrected.any() and not corrected.all(), "the case must have masses Provot moves and masses it leaves"

    fused = grid_passes_of(solver, scene, fused=True, step_region=False, **LAYOUTS[layout])
    assert fused.fused
    out = unwritten_state(solver)  # every mass's x and v must be written
    fused.run_passes(mat, start, start, out)
    over = copy_of(solver, start)
    fused.run_passes(mat, over, over, over)
    for got in (out, over):
        np.testing.assert_array_equal(got.x.numpy(), want.x.numpy())
        np.testing.assert_array_equal(got.v.numpy(), want.v.numpy())


def test_solver_steps_in_place_with_the_fused_passes(monkeypatch):
    # The forward CUDA solver's step; here on the CPU by asking for the fused passes.
    case = "sphere+plane:small12:no-self-collision"
    scene = variant(case)
    plain = Solver(scene, device="cpu", grid_passes=True)
    monkeypatch.setattr(solver_module, "GridPasses", functools.partial(GridPasses, fused=True))
    fused = Solver(scene, device="cpu", grid_passes=True)
    assert plain.stage_names == ["verlet+plane+sphere", "provot"]
    assert fused.stage_names == ["verlet+plane+sphere+provot"]
    assert fused.steps_in_place and fused.scratch() == []

    x, x_last = perturbed_start(scene)
    runs = []
    for solver in (plain, fused):
        state, scratch, mat = state_of(solver, x, x - x_last), solver.scratch(), solver.material()
        for _ in range(10):
            solver.step(mat, state, state, scratch)
        runs.append((state.x.numpy().copy(), state.v.numpy().copy()))
    assert not np.array_equal(runs[0][0], x)
    np.testing.assert_array_equal(runs[1][0], runs[0][0])
    np.testing.assert_array_equal(runs[1][1], runs[0][1])

    # The simulator steps the fused solver in place (one state), as it does the two stages.
    sims = [Simulator(scene, device="cpu", graph=False, grid_passes=True)]
    monkeypatch.setattr(solver_module, "GridPasses", GridPasses)
    sims.append(Simulator(scene, device="cpu", graph=False, grid_passes=True))
    assert sims[0].solver.stage_names != sims[1].solver.stage_names
    assert [len(sim._states) for sim in sims] == [1, 1]
    for sim in sims:
        sim.advance_frame()
        sim.advance_frame()
    assert np.isfinite(sims[0].positions).all()
    np.testing.assert_array_equal(sims[0].positions, sims[1].positions)
