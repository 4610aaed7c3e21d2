"""The CPU self-collision's neighbour list against brute force: the pairs it lists and when it goes stale."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from test_kernels_vs_oracle import perturbed_start, state_of, variant
from warpcloth.kernels.launch import CachedLaunch
from warpcloth.kernels.neighbour_list import build_list_kernel
from warpcloth.solver import Solver


def _stage(solver):
    return next(run for name, run in solver._stages if name.startswith("self_collision"))


def _listed(nl) -> set[tuple[int, int]]:
    counts, lists = nl.neighbour_count.numpy(), nl.neighbours.numpy()
    assert counts.max() <= lists.shape[1]
    return {(i, int(j)) for i in range(len(counts)) for j in lists[i, :counts[i]]}


def _within(x: np.ndarray, radius: float, nw: int) -> set[tuple[int, int]]:
    # Every pair i < j closer than the radius, but the stencil pairs (x + 1, y) and (x, y + 1).
    d2 = ((x[:, None] - x[None]) ** 2).sum(-1)
    i, j = np.nonzero(np.triu(d2 < radius * radius, 1))
    stencil = (j == i + nw) | ((j == i + 1) & (j % nw != 0))
    return set(zip(i[~stencil].tolist(), j[~stencil].tolist()))


@pytest.mark.parametrize("found_capacity", [None, 1])
def test_build_lists_each_pair_within_the_radius_once_at_its_lower_mass(found_capacity):
    # found_capacity=1: most masses of the crumpled start find more pairs than that and take the slow path.
    scene = variant("selfCollision:small14")
    solver = Solver(scene, device="cpu", precision="float64")
    nl = _stage(solver).list
    if found_capacity is not None:
        nl._list = CachedLaunch(build_list_kernel(solver.dtype, nl.neighbours.shape[1], found_capacity), nl.masses,
                                solver.device)
    x, _ = perturbed_start(scene)
    nl.build(wp.array(x, dtype=solver.vec3, device=solver.device))
    want = _within(x, float(nl.radius), nl.nw)
    assert len(want) > nl.masses // 2  # the crumpled start has pairs to list
    assert _listed(nl) == want
    # The flat per-row layout holds the same pairs, each in the row of its lower mass.
    pairs, row_start = nl.pairs.numpy(), nl.row_start.numpy()
    flat = [tuple(p) for p in pairs[:row_start[-1]].tolist()]
    assert set(flat) == want and len(flat) == len(want)
    for row in range(len(row_start) - 1):
        assert all(i // nl.nw == row for i, _ in flat[row_start[row]:row_start[row + 1]])


def test_list_is_kept_while_the_two_largest_displacements_about_the_centre_add_up_to_less_than_the_skin():
    # A cloth that slides as a whole keeps its list (the box of the displacements is a point); once the centre the
    # check extrapolates has caught up, four masses moving 0.45 skin apart along x and y also keep it, though the
    # box's diagonal (1.27 skin) alone would not; a fifth displacement of 0.6 skin does not.
    scene = variant("pinned4:small16")
    solver = Solver(scene, device="cpu", precision="float64")
    stage = _stage(solver)
    mat = solver.material()
    x, x_last = perturbed_start(scene)
    skin = 0.5 * 2 * scene.cloth.thickness
    free = [i for i in range(len(x)) if i not in scene.cloth.pinned_indices]

    def run(positions):
        stage(mat, state_of(solver, x_last, np.zeros_like(x)), state_of(solver, positions, np.zeros_like(x)),
              solver.new_state())
        return stage.rebuilds

    assert run(x) == 1
    moved = x + np.array([2.0, 1.0, -1.0]) * skin
    assert run(moved) == 1
    assert run(moved) == 1
    for k, step in enumerate([(0.45, 0, 0), (-0.45, 0, 0), (0, 0.45, 0), (0, -0.45, 0)]):
        moved[free[k]] += np.array(step) * skin
    assert run(moved) == 1
    moved[free[4]] += np.array([0.0, 0.0, 0.6]) * skin
    assert run(moved) == 2
