"""The CPU self-collision's neighbour list against brute force: the pairs it lists, when it goes stale, and the
masses it exempts from its bound (whose pairs the stage finds in the cells)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

import oracle
from cases import F64_ATOL, oracle_stage, perturbed_start, state_of, variant
from warpcloth import self_collision
from warpcloth.kernels.launch import CachedLaunch
from warpcloth.kernels.neighbour_list import FLAT_SLOTS, build_list_kernel
from warpcloth.self_collision import NeighbourList
from warpcloth.options import SolverOptions
from warpcloth.solver import Solver


def _stage(solver):
    return solver.self_collision


def _named_stage(solver):
    """``(name, run)`` of the pass that holds the self-collision, its name as ``oracle_stage`` takes it."""
    p = next(p for p in solver.passes if p.stages[0] == "self_collision")
    return "+".join(p.stages), p.run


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


def _crumpled_list(capacity: int | None = None, seed: int = 3):
    # A float64 list of the crumpled selfCollision:small14 start (``capacity``: the stage's own, or a list of that
    # capacity), and the positions.
    scene = variant("selfCollision:small14")
    solver = Solver(scene, device="cpu", precision="float64")
    nl = _stage(solver).list
    if capacity is not None:
        nl = NeighbourList(solver.model, float(nl.radius), capacity)
    x, _ = perturbed_start(scene, seed)
    return solver, nl, x


def _build(solver, nl, x):
    nl.build(wp.array(x, dtype=solver.vec3, device=solver.device))


def test_sort_puts_each_bucket_in_index_order_and_leaves_its_counts_zero():
    solver, nl, x = _crumpled_list()
    _build(solver, nl, x)
    cell, start, order = nl.cell.numpy(), nl.cell_start.numpy(), nl.cell_sorted.numpy()
    bucket = nl.bucket.numpy()
    assert sorted(order.tolist()) == list(range(nl.masses)) and start[0] == 0 and start[-1] == nl.masses
    assert np.all(np.diff(start) >= 0)
    for b in np.unique(bucket):
        masses = order[start[b]:start[b + 1]]
        assert np.all(bucket[masses] == b) and np.all(np.diff(masses) > 0)
    # The bucket is the cell's: its row's hash, and x.
    row = (cell[:, 1] * 37 + cell[:, 2]) & (nl.cell_rows - 1)
    np.testing.assert_array_equal(bucket, (cell[:, 3] * nl.cell_rows + row) * nl.gx + cell[:, 0])
    np.testing.assert_array_equal(nl.x_sorted.numpy(), x[order])
    np.testing.assert_array_equal(nl.x_built.numpy(), x)
    assert not nl.count.numpy().any()  # zero for the next build


def test_a_rebuild_matches_a_fresh_build():
    # What one build leaves (counts, neighbour counts, cursors) must not leak into the next.
    solver, nl, x = _crumpled_list()
    _, fresh, y = _crumpled_list(seed=4)
    _build(solver, nl, x)
    _build(solver, nl, y)
    _build(solver, fresh, y)
    for name in ("x_built", "cell", "cell_start", "cell_sorted", "x_sorted", "neighbour_count", "row_start"):
        np.testing.assert_array_equal(getattr(nl, name).numpy(), getattr(fresh, name).numpy(), err_msg=name)
    end = nl.row_start.numpy()[-1]
    np.testing.assert_array_equal(nl.pairs.numpy()[:end], fresh.pairs.numpy()[:end])
    assert _listed(nl) == _within(y, float(nl.radius), nl.nw)


@pytest.mark.parametrize("spread", [0.01, 1.0])
def test_a_build_given_displacements_lists_the_pairs_where_the_masses_will_be(spread):
    # Displacements per step: a common one and ``spread`` skins of scatter. The build looks LEAD steps ahead, or less
    # where the masses would move more than LEAD_SHARE skins apart on the way; the check's centres are those of a
    # cloth moving at the centre of the displacements' box.
    scene = variant("selfCollision:small14")
    solver = Solver(scene, device="cpu", precision="float64")
    nl = _stage(solver).list
    skin = self_collision.SKIN * 2.0 * scene.cloth.thickness
    x, _ = perturbed_start(scene)
    rng = np.random.default_rng(5)
    v = np.array([0.3, -0.2, 0.1]) * skin + rng.uniform(-0.5, 0.5, x.shape) * spread * skin
    nl.build(wp.array(x, dtype=solver.vec3, device=solver.device), wp.array(v, dtype=solver.vec3, device=solver.device))
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    lead = SolverOptions().neighbour_list_lead
    h = min(lead, self_collision.LEAD_SHARE * skin / (2.0 * np.linalg.norm(v - centre, axis=1).max()))
    assert (h == lead) == (spread < 0.1)
    ahead = x + h * v
    np.testing.assert_allclose(nl.x_built.numpy(), ahead, rtol=0, atol=1e-15)
    np.testing.assert_allclose(nl.centre.numpy()[:2], [-h * centre, -(h + 1) * centre], rtol=0, atol=1e-15)
    assert _listed(nl) == _within(nl.x_built.numpy(), float(nl.radius), nl.nw)
    # Every pair within reach now is listed: looking ahead moved no two masses a skin apart.
    assert _within(x, 2.0 * scene.cloth.thickness, nl.nw) <= _listed(nl)


def test_a_list_built_ahead_gives_the_oracles_pushes_and_lasts_longer():
    # The crumpled cloth's masses move steadily (a common displacement per step and a scatter of 0.08 skin about it).
    # The stage must give the oracle's pushes at every step, from lists built ahead as from lists built where the
    # masses are (LEAD 0), and build fewer of them.
    scene = variant("selfCollision:small14")
    skin = self_collision.SKIN * 2.0 * scene.cloth.thickness
    x, x_last = perturbed_start(scene)
    rng = np.random.default_rng(9)
    v = np.array([0.2, 0.1, 0.0]) * skin + rng.uniform(-0.04, 0.04, x.shape) * skin
    builds, ahead = {}, SolverOptions().neighbour_list_lead
    for lead in (ahead, 0.0):
        solver = Solver(scene, device="cpu", precision="float64", options=SolverOptions(neighbour_list_lead=lead))
        name, stage = _named_stage(solver)
        mat = solver.material()
        for k in range(80):
            positions = x + k * v
            dst = solver.new_state()
            stage(mat, state_of(solver, x_last + k * v, v), state_of(solver, positions, v), dst)
            want = oracle_stage(scene, name, x_last + k * v, positions, None)
            np.testing.assert_allclose(dst.x.numpy(), want, rtol=0, atol=F64_ATOL)
        builds[lead] = stage.rebuilds
    assert builds[ahead] < builds[0.0]


@pytest.mark.parametrize("capacity", [1, FLAT_SLOTS - 1, 16])
def test_flat_layout_lists_each_mass_pairs_or_sends_it_to_the_cells(capacity):
    # Capacity 1: most masses overflow; FLAT_SLOTS - 1: fewer slots than the copies made without a branch; 16:
    # masses with more pairs than FLAT_SLOTS (the crumpled cloth squeezed to half its size), copied past those
    # slots one by one.
    solver, nl, x = _crumpled_list(capacity)
    x = x.mean(axis=0) + 0.5 * (x - x.mean(axis=0))
    _build(solver, nl, x)
    want = _within(x, float(nl.radius), nl.nw)
    per_mass = {i: [] for i in range(nl.masses)}
    for i, j in sorted(want):
        per_mass[i].append(j)
    counts = np.array([len(v) for v in per_mass.values()])
    np.testing.assert_array_equal(nl.neighbour_count.numpy(), counts)
    if capacity == 16:
        assert FLAT_SLOTS < counts.max() <= capacity
    else:
        assert (counts > capacity).any() and ((counts > 0) & (counts <= capacity)).any()
    pairs, row_start = nl.pairs.numpy(), nl.row_start.numpy()
    expect = []
    for i in range(nl.masses):
        if counts[i] > capacity:
            expect.append((i, -1))
        else:
            expect += [(i, j) for j in nl.neighbours.numpy()[i, :counts[i]]]
    assert [tuple(p) for p in pairs[:row_start[-1]].tolist()] == expect
    assert {(i, j) for i, j in expect if j >= 0} == {(i, j) for i, j in want if counts[i] <= capacity}
    np.testing.assert_array_equal(row_start, [sum(1 for i, _ in expect if i < r * nl.nw) for r in range(nl.nh + 1)])


def test_list_is_kept_while_the_two_largest_displacements_about_the_centre_add_up_to_less_than_the_skin():
    # A cloth that slides as a whole keeps its list (the box of the displacements is a point); once the centre the
    # check extrapolates has caught up, four masses moving 0.45 skin apart along x and y also keep it with no mass
    # exempted, though the box's diagonal (1.27 skin) alone would not; a fifth displacement of 0.6 skin (0.6 + 0.45 >=
    # 1) keeps it with that mass exempted.
    scene = variant("pinned4:small16")
    solver = Solver(scene, device="cpu", precision="float64")
    stage = _stage(solver)
    mat = solver.material()
    x, x_last = perturbed_start(scene)
    skin = 0.5 * 2 * scene.cloth.thickness
    free = [i for i in range(len(x)) if i not in scene.cloth.pinned_indices]

    def run(positions):
        dst = solver.new_state()
        stage(mat, state_of(solver, x_last, np.zeros_like(x)), state_of(solver, positions, np.zeros_like(x)), dst)
        np.testing.assert_allclose(dst.x.numpy(), oracle.self_collision(scene, positions), rtol=0, atol=F64_ATOL)
        return stage.rebuilds

    assert run(x) == 1
    moved = x + np.array([2.0, 1.0, -1.0]) * skin
    assert run(moved) == 1
    assert run(moved) == 1
    for k, step in enumerate([(0.45, 0, 0), (-0.45, 0, 0), (0, 0.45, 0), (0, -0.45, 0)]):
        moved[free[k]] += np.array(step) * skin
    assert run(moved) == 1 and _fast(stage) == set()
    moved[free[4]] += np.array([0.0, 0.0, 0.6]) * skin
    assert run(moved) == 1 and _fast(stage) == {free[4]}


def _fast(stage) -> set[int]:
    # The masses the last check exempted, from its list and from the flags (which must agree).
    count = int(stage.fast_count.numpy()[0])
    listed = set(stage.fast.numpy()[:count].tolist())
    assert len(listed) == count and set(np.flatnonzero(stage.is_fast.numpy()).tolist()) == listed
    return listed


def _stage_case(case: str, options: SolverOptions | None = None):
    # The float64 self-collision stage of a scene, a crumpled start, and a call that checks the stage's output
    # against the oracle's on the same inputs (the self-collision, and the colliders the stage resolves too).
    scene = variant(case)
    solver = Solver(scene, device="cpu", precision="float64", options=options)
    name, stage = _named_stage(solver)
    mat = solver.material()
    x, x_last = perturbed_start(scene)

    def run(positions):
        dst = solver.new_state()
        zero = np.zeros_like(x)
        stage(mat, state_of(solver, x_last, zero), state_of(solver, positions, zero), dst)
        want = oracle_stage(scene, name, x_last, positions, None)
        np.testing.assert_allclose(dst.x.numpy(), want, rtol=0, atol=F64_ATOL)
        return stage.rebuilds

    return scene, solver, stage, x, run


@pytest.mark.parametrize("slide,list_capacity", [((0.0, 0.0, 0.0), None), ((3.0, -1.5, 2.0), None),
                                                 ((0.0, 0.0, 0.0), 1)])
def test_fast_masses_are_exempted_and_their_pairs_found_in_the_cells(slide, list_capacity):
    # After a build on the crumpled cloth (with a pinned row and column), a few masses move by 0.8-0.9 skin, each
    # towards a mass it was not listed with (1.51-1.56 reach away at the build, beyond the list's 1.5), or
    # towards a pinned mass, or two towards each other; the others move by less than 0.3 skin. The list must be kept
    # with exactly the fast masses exempted, and the pushes must be the oracle's: pairs of a fast and a slow mass
    # (found in the cells), of two fast masses, and the listed pairs of the others, each once. ``slide``: the cloth
    # also slides as a whole by that many skins, which the centre of the displacements follows (the fast masses'
    # cells are looked up from their positions less that centre). ``list_capacity`` 1: most masses have more pairs
    # than the list holds, and the pushes skip the fast masses in the cells too.
    options = SolverOptions(neighbour_list_capacity=list_capacity) if list_capacity is not None else None
    scene, solver, stage, x, run = _stage_case("selfCollision:small14:pins", options)
    nw = scene.cloth.num_width_points
    reach = 2.0 * scene.cloth.thickness
    skin = self_collision.SKIN * reach
    pinned = set(scene.cloth.pinned_indices)
    assert run(x) == 1
    shift = np.array(slide) * skin
    if slide[0]:  # twice, so that the centre the check extrapolates from its last two catches up
        assert run(x + shift) == 1 and run(x + shift) == 1
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    stencil = {(i, j) for i in range(len(x)) for j in (i + 1, i + nw) if j < len(x) and (j != i + 1 or j % nw)}

    def free_pair(i, j):
        return (min(i, j), max(i, j)) not in stencil and i not in pinned

    rng = np.random.default_rng(7)
    moved = x + rng.uniform(-0.17, 0.17, x.shape) * skin  # |d| < 0.3 skin
    used, fast = set(), set()

    def pick(lo, hi, want, ok):
        # ``want`` pairs (i, j) of unused masses lo * reach <= |x_i - x_j| < hi * reach that ``ok`` accepts.
        out = []
        for i, j in zip(*np.nonzero((d >= lo * reach) & (d < hi * reach))):
            i, j = int(i), int(j)
            if len(out) < want and not {i, j} & used and free_pair(i, j) and ok(i, j):
                out.append((i, j))
                used.update((i, j))
        assert len(out) == want
        return out

    def toward(i, j, amount):
        u = x[j] - x[i]
        return x[i] + amount * skin * u / np.linalg.norm(u)

    for i, j in pick(1.51, 1.56, 3, lambda i, j: j not in pinned):  # fast i, slow j, not listed
        moved[i], moved[j] = toward(i, j, 0.9), toward(j, i, 0.25)
        fast.add(i)
    for i, j in pick(1.51, 1.56, 2, lambda i, j: j not in pinned):  # two fast masses, not listed
        moved[i], moved[j] = toward(i, j, 0.85), toward(j, i, 0.8)
        fast.update((i, j))
    for i, j in pick(1.1, 1.4, 1, lambda i, j: j in pinned):  # fast i onto a pinned mass
        moved[i], moved[j] = toward(i, j, 0.85), x[j]
        fast.add(i)
    # Pairs in reach now that the list could not have held: each has a fast mass.
    new = {p for p in _within(moved, reach, nw) if d[p] >= 1.5 * reach}
    assert len(new) >= 5 and all(set(p) & fast for p in new)
    assert any(set(p) <= fast for p in new)  # a pair of two fast masses
    assert run(moved + shift) == 1 and _fast(stage) == fast
    # Back where they were built: no mass exempted (the last check's flags cleared), the list still kept.
    assert run(x) == 1 and _fast(stage) == set()


@pytest.mark.parametrize("extra", [0, 1])
def test_more_fast_masses_than_the_capacity_rebuild_the_list(extra):
    # FAST_CAPACITY (+ 1) masses move by 0.7 skin, the others by 0.35 (0.7 + 0.35 >= 1: none of them can join the
    # others): the list is kept with them exempted, one more and it is rebuilt (and none exempted).
    scene, solver, stage, x, run = _stage_case("selfCollision:small14")
    skin = self_collision.SKIN * 2.0 * scene.cloth.thickness
    capacity = self_collision.FAST_CAPACITY
    assert capacity + 1 < len(x)
    assert run(x) == 1
    rng = np.random.default_rng(11)
    u = rng.normal(size=x.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    fast = rng.choice(len(x), capacity + extra, replace=False)
    amount = np.full(len(x), 0.35)
    amount[fast] = 0.7
    assert run(x + amount[:, None] * skin * u) == 1 + extra
    assert _fast(stage) == (set() if extra else set(fast.tolist()))
