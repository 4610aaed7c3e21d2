"""The fused two passes (warpcloth/grid_passes.py ``run_fused``, the forward CUDA step where no self-collision comes
between): the Verlet pass keeps its new positions to itself and the Provot pass corrects v in place, reading and
writing it only for the masses it moves.

They must give the two separate passes' result (the row-major exact layout, the differentiable solver's) bit for bit,
into a separate state and over their input, in every layout, and the solver must step in place with them.
The cases are chosen so that Provot corrects some masses and not others (asserted), or the in-place update of v
would go untested.
"""

from __future__ import annotations

import numpy as np
import pytest

from cases import (GATHER, grid_passes_of, grid_passes_start, perturbed_start, separate_passes,
                                    state_of, unwritten_state, variant)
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
    "row-major": dict(tile_rows=0),
    "tiles of 8 rows": dict(tile_rows=8),
    "tiles of 4 rows": dict(tile_rows=4),
}


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("case,copies", CASES)
def test_fused_passes_are_the_two_passes_bit_for_bit(case, copies, layout, precision):
    scene, solver, mat, x, start = grid_passes_start(case, copies, precision)
    mid, want = separate_passes(grid_passes_of(solver), mat, start, solver)
    corrected = (want.v.numpy() != mid.v.numpy()).any(axis=1)
    assert corrected.any() and not corrected.all(), "the case must have masses Provot moves and masses it leaves"

    fused = grid_passes_of(solver, **LAYOUTS[layout])
    assert fused.fused
    out = unwritten_state(solver)  # every mass's x and v must be written
    fused.run_fused(mat, start, start, out)
    over = copy_of(solver, start)
    fused.run_fused(mat, over, over, over)
    for got in (out, over):
        np.testing.assert_array_equal(got.x.numpy(), want.x.numpy())
        np.testing.assert_array_equal(got.v.numpy(), want.v.numpy())


def test_solver_steps_in_place_with_the_fused_passes():
    # The forward CUDA solver's step; here on the CPU by asking for the gather passes.
    case = "sphere+plane:small12:no-self-collision"
    scene = variant(case)
    solver = Solver(scene, device="cpu", options=GATHER)
    assert [p.stages for p in solver.passes] == [("verlet", "plane", "sphere", "provot")]
    assert solver.new_intermediates() == []

    x, x_last = perturbed_start(scene)
    mat = solver.material()
    state = state_of(solver, x, x - x_last)
    separate, expected = grid_passes_of(solver), state_of(solver, x, x - x_last)
    for _ in range(10):
        solver.step(mat, state, state)
        _, expected = separate_passes(separate, mat, expected, solver)
    assert not np.array_equal(state.x.numpy(), x)
    np.testing.assert_array_equal(state.x.numpy(), expected.x.numpy())
    np.testing.assert_array_equal(state.v.numpy(), expected.v.numpy())

    # The simulator steps it in place, frame by frame or replaying a captured frame, to the same bits.
    frames = [Simulator(scene, device="cpu", graph=graph, options=GATHER).rollout(2) for graph in (False, True)]
    np.testing.assert_array_equal(frames[0], frames[1])
