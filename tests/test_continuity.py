"""The step is continuous where CS184's switches: a spring reaching Provot's limit, a mass entering a collider.

Each test runs one pass of the solver (self-collision on, so that no pass fuses the stage with others) on two
inputs a hair apart on either side of a switch and checks that the outputs are a hair apart too (where a jump
would be a sizeable fraction of a grid spacing), in every form of the pass: the CPU's scatter, the gather passes,
and the differentiable solver's.
"""

import numpy as np
import pytest

from warpcloth.options import SolverOptions
from warpcloth.solver import Solver

from cases import pass_names, shipped, state_of

FORMS = {
    "forward": {},
    "gather": {"options": SolverOptions(grid_passes=True)},
    "differentiable": {"differentiable": True},
}
HAIR = 1e-9  # relative to a spring's limit


def run_stage(solver: Solver, stage: str, last: np.ndarray, x: np.ndarray) -> np.ndarray:
    names = pass_names(solver)
    k = next(i for i, name in enumerate(names) if name.split("+")[-1] == stage)
    dst = solver.new_state()
    solver.run_pass(k, solver.material(), state_of(solver, last, np.zeros_like(last)), state_of(solver, x, x - last),
                    dst)
    return dst.x.numpy()


def three_by_three(stretch: float) -> tuple[np.ndarray, float]:
    """A flat 3 x 3 grid (spacing r) whose middle mass has one spring 30% past Provot's limit, to its left, and
    the spring to its right at ``stretch`` times the limit; no other spring of it over. Returns (x, r)."""
    r = 1.0 / 49.0
    x = np.array([[px * r, 1.0, py * r] for py in range(3) for px in range(3)], dtype=np.float64)
    x[3, 0] -= 1.1 * 1.3 * r - r  # (0, 1): its spring to (1, 1) at 1.3 times the limit
    x[5, 0] += 1.1 * stretch * r - r  # (2, 1): its spring to (1, 1) at `stretch` times the limit
    return x, r


@pytest.mark.parametrize("form", FORMS)
def test_a_spring_reaching_the_limit_moves_its_mass_continuously(form):
    scene = shipped("pinned2").with_cloth(num_width_points=3, num_height_points=3, width=2 / 49, height=2 / 49,
                                          pinned=[])
    solver = Solver(scene, device="cpu", precision="float64", **FORMS[form])
    below, r = three_by_three(1.0 - HAIR)
    above, _ = three_by_three(1.0 + HAIR)
    got_below = run_stage(solver, "provot", below, below)
    got_above = run_stage(solver, "provot", above, above)
    moved = np.linalg.norm(got_below[4] - below[4])
    # The left spring's correction is half its excess of 0.3 * 1.1 r, shared with its other end; the right spring,
    # at its limit, counts fully in the mean, which halves it: 0.08 r. A plain mean would count the right spring
    # only once it is over, and jump from 0.165 r to 0.08 r as it crosses.
    assert moved == pytest.approx(0.5 * 0.5 * 0.33 * r, rel=1e-6)
    assert np.abs(got_above[4] - got_below[4]).max() < 1e-6 * r


def sphere_entry(depth: float) -> tuple[np.ndarray, np.ndarray]:
    """(last, x) for a 3 x 3 cloth above the sphere whose middle mass moves by 1 cm along x while ending ``depth``
    inside the sphere's top (the others far above)."""
    s = shipped("sphere").sphere
    top = np.array(s.origin) + np.array([0.0, s.radius, 0.0])
    last = np.array([[px * 0.1, top[1] + 0.5, py * 0.1] for py in range(3) for px in range(3)], dtype=np.float64)
    x = last.copy()
    x[4] = top - np.array([0.0, depth, 0.0])
    last[4] = x[4] - np.array([0.01, 0.0, 0.0])
    return last, x


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("ramp", [0.0, 0.005])
def test_friction_jumps_on_entry_unless_it_ramps_in(form, ramp):
    scene = shipped("sphere").with_cloth(num_width_points=3, num_height_points=3, width=0.2, height=0.2)
    scene = scene.with_simulation(friction_ramp=ramp)
    solver = Solver(scene, device="cpu", precision="float64", **FORMS[form])
    outside = run_stage(solver, "sphere", *sphere_entry(-1e-9))
    inside = run_stage(solver, "sphere", *sphere_entry(1e-9))
    jump = np.linalg.norm(inside[4] - outside[4])
    if ramp == 0.0:
        # CS184: friction 0.3 takes 30% of the mass's 1 cm motion on the step it enters.
        assert jump == pytest.approx(0.3 * 0.01, rel=1e-6)
    else:
        assert jump < 1e-8
