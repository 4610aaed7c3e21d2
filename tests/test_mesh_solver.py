"""The mesh cloth's solver (kernels/mesh_step.py, warpcloth/mesh_passes.py): a grid stepped as a mesh follows the
grid, and a general mesh steps as an independent NumPy step says.

The grid and the mesh evaluate every spring, push and contact with the same arithmetic but sum a vertex's terms in
another order, so they agree to float64 rounding, the same as the grid's own two layouts (its CPU scatter step and
its gather passes) agree with each other. Rounding grows where the motion is unstable (a crumpled cloth, a cloth
buckling on the plane), so each case runs a horizon over which the grid's two layouts stay within 1e-13 of each
other; the bound 1e-12 is ten times that and a thousand times below any real difference (a wrong spring, push or
contact moves a vertex by 1e-9 or more within a substep). Each case asserts that its non-smooth stage acted.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import oracle
import pytest
import warp as wp
from cases import perturbed_start, probe, small, state_of
from warpcloth.kernels.largest import Largest

from warpcloth.cloth_mesh import ClothMesh, cloth_mesh_from_grid
from warpcloth.diff.loss import load_target
from warpcloth.diff.rollout import Rollout
from warpcloth.mesh_passes import MESH_SLICE, MeshPasses, mesh_adjacency, upload_adjacency
from warpcloth.mesh_self_collision import excluded_pairs
from warpcloth.model import build_grid
from warpcloth.options import SolverOptions
from warpcloth.scene import Scene
from warpcloth.simulator import Simulator
from warpcloth.solver import Solver

TOLERANCE = 1e-12  # scene units; the small scenes span less than 1


def scene_of(name: str) -> Scene:
    """``cases.small``, but selfCollision keeps the shipped thickness: its reach stays below the grid spacing, so
    that the mesh leaves out no pair (kernels/mesh_self_collision.py) and the two rules are one."""
    scene = small(name)
    return scene.with_cloth(thickness=0.0095) if name == "selfCollision" else scene


def mesh_of(scene: Scene) -> ClothMesh:
    return cloth_mesh_from_grid(build_grid(scene))


def rollout(scene: Scene, frames: int, device: str, start=None, **kwargs) -> np.ndarray:
    sim = Simulator(scene, device=device, precision="float64", **kwargs)
    if start is not None:
        x, x_last = start
        sim.state.x.assign(np.tile(x, (sim.copies or 1, 1)))
        sim.state.v.assign(np.tile(x - x_last, (sim.copies or 1, 1)))
    return sim.rollout(frames)


def pairs_in_reach(scene: Scene, x: np.ndarray) -> int:
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    return int(((d > 0) & (d < 2.0 * scene.cloth.thickness)).sum()) // 2


def stage_acted(name: str, scene: Scene, traj: np.ndarray) -> bool:
    """Whether the case's non-smooth stage did something along ``traj`` (frames, N, 3)."""
    if name in ("pinned2", "pinned4"):
        a, b, _, rest = build_grid(scene).spring_list()
        return bool(max((np.linalg.norm(x[a] - x[b], axis=1) / rest).max() for x in traj[1:]) > 1.099)
    if name == "sphere":
        o, r = np.asarray(scene.sphere.origin), scene.sphere.radius
        return bool((np.linalg.norm(traj - o, axis=2) < r + 1e-6).any())
    if name == "plane":
        return bool((traj[..., 1] < scene.plane.point[1] + 2e-4).any())
    return pairs_in_reach(scene, traj[0]) > 0


# (scene, start, frames): from the scene's own start the stages come into play within the horizon (cases.small);
# the crumpled start has springs past Provot's limit and pairs in reach from the first substep, and is unstable, so
# one frame.
CASES = [("pinned2", "own", 10), ("pinned4", "own", 10), ("sphere", "own", 10), ("plane", "own", 10),
         ("selfCollision", "crumpled", 1), ("pinned2", "crumpled", 1)]


@pytest.mark.parametrize("name,start,frames", CASES, ids=[f"{n}-{s}" for n, s, _ in CASES])
def test_grid_as_mesh_follows_the_grid(name, start, frames, device):
    scene = scene_of(name)
    begin = perturbed_start(scene) if start == "crumpled" else None
    grid = rollout(scene, frames, device, begin)
    mesh = rollout(scene, frames, device, begin, mesh=mesh_of(scene))
    assert stage_acted(name, scene, grid)
    assert np.abs(grid[-1] - grid[0]).max() > 1e-3  # it moved
    np.testing.assert_allclose(mesh, grid, rtol=0.0, atol=TOLERANCE)


def test_grid_as_mesh_follows_the_grid_in_copies(device):
    # Copies with their own material in one launch, as the grid's (Simulator variants).
    scene = scene_of("sphere")
    variants = {"ks": [3000.0, 5000.0, 9000.0], "density": [100.0, 150.0, 260.0], "damping": [0.1, 0.2, 0.4],
                "sphere_friction": [0.0, 0.3, 0.9]}
    grid = rollout(scene, 8, device, variants=variants)
    mesh = rollout(scene, 8, device, variants=variants, mesh=mesh_of(scene))
    assert np.abs(grid[-1, 0] - grid[-1, 2]).max() > 1e-3  # the copies differ
    np.testing.assert_allclose(mesh, grid, rtol=0.0, atol=TOLERANCE)


@pytest.mark.parametrize("differentiable", [False, True], ids=["forward", "differentiable"])
@pytest.mark.parametrize("name", ["pinned2", "sphere", "plane", "selfCollision"])
def test_mesh_solver_has_the_grid_stages(name, differentiable):
    scene = scene_of(name)
    grid = Solver(scene, differentiable=differentiable)
    mesh = Solver(scene, differentiable=differentiable, mesh=mesh_of(scene))
    assert mesh.stage_names == grid.stage_names
    assert mesh.grid is None and mesh.cloth.num_points == grid.num_points


STAGE_SCENES = {"verlet": "pinned4", "provot": "pinned2", "self_collision": "selfCollision", "plane": "plane",
                "sphere": "sphere"}


@pytest.mark.parametrize("stage", list(STAGE_SCENES))
def test_differentiable_stages_are_the_grid_stages(stage, device):
    # The differentiable solver launches each stage alone (the unrolled kernels the tape differentiates); from
    # inputs that give the stage work to do (cases.probe), mesh and grid write the same state.
    scene = scene_of(STAGE_SCENES[stage])
    last, x = probe(scene, stage, np.random.default_rng(7))
    out = []
    for mesh in (None, mesh_of(scene)):
        solver = Solver(scene, device=device, precision="float64", differentiable=True, mesh=mesh)
        dst = solver.new_state()
        solver.run_stage(stage, solver.material(), state_of(solver, last, np.zeros_like(x)),
                         state_of(solver, x, x - last), dst)
        out.append((dst.x.numpy(), dst.v.numpy()))
    (gx, gv), (mx, mv) = out
    assert np.abs(gx - x).max() > 1e-6  # the stage moved something
    np.testing.assert_allclose(mx, gx, rtol=0.0, atol=TOLERANCE)
    np.testing.assert_allclose(mv, gv, rtol=0.0, atol=TOLERANCE)


# --- a general mesh -------------------------------------------------------------------------------------------


def irregular_mesh(scene: Scene, seed: int = 5) -> ClothMesh:
    """The scene's grid made irregular: rest positions jittered (rest lengths from them), one spring in five
    dropped, so that vertices have from 3 to 12 springs, and masses that differ by vertex."""
    rng = np.random.default_rng(seed)
    mesh = mesh_of(scene)
    spacing = scene.cloth.width / (scene.cloth.num_width_points - 1)
    x = mesh.rest_positions + rng.normal(scale=0.1 * spacing, size=mesh.rest_positions.shape)
    keep = rng.uniform(size=mesh.num_springs) > 0.2
    a, b = mesh.spring_a[keep], mesh.spring_b[keep]
    return dataclasses.replace(mesh, rest_positions=x, spring_a=a, spring_b=b, spring_kind=mesh.spring_kind[keep],
                               rest_length=np.linalg.norm(x[a] - x[b], axis=1),
                               mass=mesh.mass * rng.uniform(0.5, 1.5, size=mesh.num_points))


def pinned_mesh_case() -> tuple[Scene, ClothMesh, np.ndarray, np.ndarray]:
    """The sphere scene without self-collision on a general mesh with three pins, and a perturbed start
    ``(x, x_last)`` with the pins in place."""
    scene = scene_of("sphere").with_simulation(self_collision=False)
    mesh = irregular_mesh(scene)
    pinned = np.zeros(mesh.num_points, dtype=bool)
    pinned[[0, 5, 77]] = True
    mesh = dataclasses.replace(mesh, pinned=pinned)
    x, x_last = perturbed_start(scene)
    x[pinned] = mesh.rest_positions[pinned]
    x_last[pinned] = x[pinned]
    return scene, mesh, x, x_last


def numpy_verlet(scene: Scene, mesh: ClothMesh, x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Verlet stage by hand: gravity and Hooke springs of the enabled kinds on per-vertex masses."""
    c, dt = scene.cloth, scene.simulation.dt
    a, b, kind = mesh.spring_a, mesh.spring_b, mesh.spring_kind
    on = np.array([c.enable_structural, c.enable_shearing, c.enable_bending])[kind]
    k = np.where(kind == 2, 0.2 * c.ks, c.ks)
    d = x[b] - x[a]
    length = np.linalg.norm(d, axis=1)
    f = np.where(on, k * (length - mesh.rest_length) / length, 0.0)[:, None] * d
    force = mesh.mass[:, None] * np.asarray(scene.simulation.gravity)
    np.add.at(force, a, f)
    np.add.at(force, b, -f)
    v_new = (1.0 - c.damping / 100.0) * v + force / mesh.mass[:, None] * dt * dt
    v_new[mesh.pinned] = 0.0
    return x + v_new, v_new


def test_adjacency_lists_every_spring_from_both_ends():
    scene = scene_of("pinned2").with_cloth(enable_shearing=False)
    mesh = irregular_mesh(scene)
    adj = mesh_adjacency(mesh, structural=True, shearing=False, bending=True)
    begin, bending, passive, end = adj.ranges.T
    assert (begin[1:] == end[:-1]).all() and begin[0] == 0 and end[-1] == 2 * mesh.num_springs
    vertex = np.repeat(np.arange(mesh.num_points), end - begin)
    ends = {(int(i), int(j)) for i, j in zip(vertex, adj.other)}
    assert ends == {(int(i), int(j)) for i, j in zip(mesh.spring_a, mesh.spring_b)} | {
        (int(j), int(i)) for i, j in zip(mesh.spring_a, mesh.spring_b)}
    np.testing.assert_array_equal(adj.rest, mesh.rest_length[adj.spring])
    kind = mesh.spring_kind[adj.spring]
    position = np.arange(len(adj.other)) - begin[vertex]
    assert (kind[position < (bending - begin)[vertex]] == 0).all()  # pulling with ks: structural (shearing off)
    in_bending = (position >= (bending - begin)[vertex]) & (position < (passive - begin)[vertex])
    assert (kind[in_bending] == 2).all() and (kind[position >= (passive - begin)[vertex]] == 1).all()
    assert adj.max_degree == int((end - begin).max()) and (end - begin).min() < adj.max_degree


def test_mesh_layouts_agree_bit_for_bit(device):
    # The CPU's forward form (each spring once, one thread a copy), the gather passes over CSR and over CUDA's
    # sliced layout, and the differentiable solver's unrolled kernels make the same sums in the same order: the
    # same states, bit for bit, on a general mesh with pins, per-vertex masses and two copies of different
    # materials.
    scene, mesh, x, x_last = pinned_mesh_case()
    out = []
    for layout in ({}, {"options": SolverOptions(grid_passes=True)}, {"differentiable": True}, "sliced"):
        solver = Solver(scene, device=device, precision="float64", copies=2, mesh=mesh,
                        **({} if layout == "sliced" else layout))
        mat = solver.material(ks=[5000.0, 8000.0], damping=[0.002, 0.01], mass=[0.06, 0.09],
                              sphere_friction=[0.3, 0.7])
        state = state_of(solver, np.tile(x, (2, 1)), np.tile(x - x_last, (2, 1)))
        step = solver.step
        if layout == "sliced":  # CUDA's layout, whatever the device: a warp's vertices interleave their springs
            with wp.ScopedDevice(solver.device):
                arrays = upload_adjacency(mesh, solver.model.adjacency, wp.float64, MESH_SLICE)
            passes = MeshPasses(dataclasses.replace(solver.model, adjacency_arrays=arrays), collide=True)

            def step(mat, src, dst, passes=passes):
                passes.run_fused(mat, src, src, dst)

        for _ in range(20):
            step(mat, state, state)
        out.append(state.x.numpy())
    assert np.abs(out[0] - np.tile(x, (2, 1))).max() > 1e-3
    for other in out[1:]:
        np.testing.assert_array_equal(other, out[0])


def sliced_passes(solver: Solver, mesh: ClothMesh, dtype, **options) -> MeshPasses:
    """CUDA's sliced layout of ``mesh``'s passes on ``solver``'s device."""
    with wp.ScopedDevice(solver.device):
        arrays = upload_adjacency(mesh, solver.model.adjacency, dtype, MESH_SLICE)
    return MeshPasses(dataclasses.replace(solver.model, adjacency_arrays=arrays), collide=True, **options)


def test_rest_lengths_measured_in_the_rest_shape_follow_the_listed_ones(device):
    # CUDA's float32 forward passes measure each spring's rest length in the rest shape instead of reading it: over
    # 20 substeps of a general mesh with pins and contact the motion is the listed lengths' to float32 rounding,
    # and a cloth at rest in its rest shape, without gravity, stays where it is exactly (its springs measure their
    # own rest lengths), where listed lengths rounded to float32 leave small forces.
    scene, mesh, x, x_last = pinned_mesh_case()
    solver = Solver(scene, device=device, precision="float32", mesh=mesh)
    mat = solver.material()
    out = []
    for in_shape in (False, True):
        passes = sliced_passes(solver, mesh, wp.float32, rest_shape=in_shape)
        state = state_of(solver, x, x - x_last)
        for _ in range(20):
            passes.run_fused(mat, state, state, state)
        out.append(state.x.numpy())
    assert np.abs(out[0] - x).max() > 1e-3
    assert 0.0 < np.abs(out[1] - out[0]).max() < 1e-5

    weightless = scene.with_simulation(gravity=[0.0, 0.0, 0.0])
    solver = Solver(weightless, device=device, precision="float32", mesh=mesh)
    rest = mesh.rest_positions.astype(np.float32)
    moved = []
    for in_shape in (False, True):
        passes = sliced_passes(solver, mesh, wp.float32, rest_shape=in_shape)
        state = state_of(solver, rest, np.zeros_like(rest))
        passes.run_fused(solver.material(), state, state, state)
        moved.append(np.abs(state.x.numpy() - rest).max())
    assert moved[1] == 0.0 and moved[0] > 0.0, moved
    with pytest.raises(ValueError, match="holds no rest shape"):
        MeshPasses(solver.model, collide=True, rest_shape=True)  # the CPU's CSR keeps none


@pytest.mark.parametrize("size", [1, 1000, 1025, 1024 * 1024 + 1])  # one, two and three tiled passes
def test_largest_displacement_is_the_largest_value(size, device):
    # The Provot bound's largest displacement (kernels/largest.py), re-read at each call: NumPy's maximum.
    rng = np.random.default_rng(size)
    values = wp.array(rng.random(size).astype(np.float32), dtype=wp.float32, device=device)
    largest = Largest(values)
    for _ in range(2):
        largest()
        assert largest.value.numpy()[0] == values.numpy().max()
        values.assign(rng.random(size).astype(np.float32))


FRAMES_IN = {"pinned4": 8, "sphere": 13}  # frames in which Provot acts


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("name", ["pinned4", "sphere"])
def test_provot_bound_skips_only_vertices_provot_leaves_alone(name, precision, device):
    # The fused stage's Provot pass reads a vertex's springs only where the Verlet pass's bound (the vertex's
    # headroom against the largest displacement) cannot rule Provot out: the same states bit for bit as without
    # the bound over 40 substeps in which Provot tests springs (the pinned corners' stretch, the sphere's contact),
    # with the bound ruling out a part of the vertices, not all.
    scene = small(name).with_simulation(self_collision=False)
    mesh = cloth_mesh_from_grid(build_grid(scene))
    solver = Solver(scene, device=device, precision=precision, mesh=mesh)
    moving = Simulator(scene, device=device, precision=precision, mesh=mesh)  # the motion, from a few frames in
    moving.rollout(FRAMES_IN[name])
    x, v = moving.state.x.numpy(), moving.state.v.numpy()
    x_last = x - v
    dtype = wp.float32 if precision == "float32" else wp.float64
    out, ruled_out, tested = [], [], 0
    for bound in (False, True):
        passes = sliced_passes(solver, mesh, dtype, provot_bound=bound)
        state = state_of(solver, x, x - x_last)
        for _ in range(40):
            if not bound:  # the Verlet pass alone, for its positions
                alone = solver.new_state()
                passes.run_verlet(solver.material(), state, state, alone)
            passes.run_fused(solver.material(), state, state, state)
            if bound:
                ruled_out.append(float(np.mean(passes._headroom.numpy() >= passes._bound.numpy()[0])))
            else:  # springs past Provot's first test at the Verlet pass's positions
                e = alone.x.numpy()[mesh.spring_b] - alone.x.numpy()[mesh.spring_a]
                tested += int((np.linalg.norm(e, axis=1) > 0.995 * 1.1 * mesh.rest_length).sum())
        out.append(state.x.numpy())
    np.testing.assert_array_equal(out[1], out[0])
    assert tested >= 40, tested
    assert 0.1 < float(np.mean(ruled_out)) < 1.0, ruled_out
    with pytest.raises(ValueError, match="bounds the fused stage"):
        MeshPasses(solver.model, collide=False, provot_bound=True)


@pytest.mark.parametrize("differentiable", [False, True], ids=["forward", "differentiable"])
def test_general_mesh_verlet_and_provot_match_numpy(differentiable, device):
    scene = scene_of("pinned2").with_simulation(self_collision=False)
    mesh = irregular_mesh(scene)
    solver = Solver(scene, device=device, precision="float64", differentiable=differentiable, mesh=mesh)
    last, x = probe(scene, "provot", np.random.default_rng(11))
    src = state_of(solver, x, x - last)
    mid, dst = solver.new_state(), solver.new_state()
    mat = solver.material()
    assert np.isclose(mat.mass.numpy()[0], mesh.mass.mean())
    if differentiable:
        solver.run_stage("verlet", mat, src, src, mid)
        solver.run_stage("provot", mat, src, mid, dst)
    else:  # one fused stage: the Verlet pass's result is the stage's alone
        solver.step(mat, src, dst)
        mid = None
    want_x, want_v = numpy_verlet(scene, mesh, x, x - last)
    if mid is not None:
        np.testing.assert_allclose(mid.x.numpy(), want_x, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(mid.v.numpy(), want_v, rtol=0.0, atol=1e-12)
    springs = (mesh.spring_a, mesh.spring_b, mesh.spring_kind, mesh.rest_length)
    corrected = oracle.provot(scene, want_x, springs)
    assert np.abs(corrected - want_x).max() > 1e-4  # Provot moved vertices
    np.testing.assert_allclose(dst.x.numpy(), corrected, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(dst.v.numpy(), want_v + corrected - want_x, rtol=0.0, atol=1e-12)


def test_mesh_gradient_matches_finite_differences():
    # A general mesh (per-vertex masses, irregular springs) under the sphere: the tape's gradient of a trajectory
    # loss w.r.t. each material field against central differences of the forward rollout, in float64.
    wp.config.verify_autograd_array_access = True
    try:
        scene = scene_of("sphere").with_simulation(self_collision=False)
        mesh = irregular_mesh(scene)
        frames = 8
        roll = Rollout(scene, precision="float64", mesh=mesh)
        base = {"ks": scene.cloth.ks, "damping": scene.cloth.damping / 100.0, "mass": float(mesh.mass.mean()),
                "sphere_friction": scene.sphere.friction}
        target_values = {**base, "ks": 0.8 * base["ks"], "damping": 1.5 * base["damping"],
                         "mass": 1.2 * base["mass"], "sphere_friction": 0.6}
        target = load_target(roll.trajectory(target_values, frames), mesh.num_points)
        ev = roll.evaluate(base, target, frames)
        traj = roll.trajectory(base, frames)
        o, r = np.asarray(scene.sphere.origin), scene.sphere.radius
        assert (np.linalg.norm(traj - o, axis=2) < r + 1e-6).any()  # the sphere was in contact
        for name, value in base.items():
            errors = []
            for rel in (1e-5, 1e-6):
                h = rel * value
                plus = roll.evaluate({**base, name: value + h}, target, frames, grad=False).loss[0]
                minus = roll.evaluate({**base, name: value - h}, target, frames, grad=False).loss[0]
                fd, tape = (plus - minus) / (2.0 * h), ev.grad[name][0]
                errors.append(abs(tape - fd) / max(abs(tape), abs(fd)))
            assert abs(ev.grad[name][0]) > 0 and min(errors) < 1e-4, (name, ev.grad[name][0], errors)
    finally:
        wp.config.verify_autograd_array_access = False


# --- self-collision on a mesh -----------------------------------------------------------------------------------


def two_sheets(reach: float) -> tuple[Scene, ClothMesh]:
    """Two 6 x 6 sheets, 0.5 reach apart, each of edges 0.8 reach long: within each sheet the neighbours joined by
    a structural spring are in reach at rest (left out), the diagonals (1.13 reach) are not; across the sheets every
    facing pair is in reach."""
    scene = scene_of("pinned2").with_cloth(num_width_points=6, num_height_points=12, width=4.0 * reach,
                                           height=11 * 0.8 * reach, thickness=reach / 2.0, pinned=[])
    mesh = mesh_of(scene)
    x = mesh.rest_positions.copy()
    top = np.arange(mesh.num_points) >= 36  # rows 6..11 become the second sheet, above the first
    x[top, 2] -= 6 * 0.8 * reach
    x[top, 1] += 0.5 * reach
    inside = ~((mesh.spring_a >= 36) ^ (mesh.spring_b >= 36))  # no spring joins the sheets
    a, b = mesh.spring_a[inside], mesh.spring_b[inside]
    return scene, dataclasses.replace(mesh, rest_positions=x, spring_a=a, spring_b=b,
                                      spring_kind=mesh.spring_kind[inside],
                                      rest_length=np.linalg.norm(x[a] - x[b], axis=1))


def numpy_pushes(scene: Scene, mesh: ClothMesh, x: np.ndarray) -> np.ndarray:
    """CS184's self-collision over every pair in reach but those :func:`excluded_pairs` lists, by brute force."""
    reach = 2.0 * scene.cloth.thickness
    start, excluded = excluded_pairs(mesh, reach)
    skip = np.zeros((len(x), len(x)), dtype=bool)
    skip[np.repeat(np.arange(len(x)), np.diff(start)), excluded] = True
    d = x[:, None, :] - x[None, :, :]
    dist = np.linalg.norm(d, axis=2)
    hit = (dist > 0) & (dist < reach) & ~skip
    push = np.where(hit, (reach - dist) / np.where(dist > 0, dist, 1.0), 0.0)[..., None] * d
    count = hit.sum(axis=1)
    out = x.copy()
    moved = count > 0
    out[moved] += push.sum(axis=1)[moved] / count[moved, None] / scene.simulation.simulation_steps
    return out


def test_cpu_neighbour_list_is_kept_while_the_cloth_falls_as_a_whole():
    # The CPU's list is rebuilt only when two vertices may have moved a skin apart: a cloth falling flat keeps the
    # list of its first step, and a crumpled one rebuilds it as it unfolds; the pushes over it are those of a hash
    # grid queried every step (the differentiable solver's pairs).
    scene = scene_of("pinned4")
    mesh = mesh_of(scene)
    builds = {}
    for start in ("flat", "crumpled"):
        x, x_last = perturbed_start(scene) if start == "crumpled" else (mesh.rest_positions, mesh.rest_positions)
        out = []
        for differentiable in (False, True):
            solver = Solver(scene, precision="float64", differentiable=differentiable, mesh=mesh)
            mat = solver.material()
            state = state_of(solver, x, x - x_last)
            for _ in range(60):
                solver.step(mat, state, state)
            out.append(state.x.numpy())
            if not differentiable:
                builds[start] = solver.self_collision.builds
        assert np.abs(out[0] - x).max() > 1e-4
        np.testing.assert_allclose(out[0], out[1], rtol=0.0, atol=TOLERANCE)
    assert builds["flat"] == 1 and builds["crumpled"] > 1


def test_excluded_pairs_are_the_springs_within_reach():
    reach = 0.02
    _, mesh = two_sheets(reach)
    start, excluded = excluded_pairs(mesh, reach)
    listed = {(i, int(j)) for i in range(mesh.num_points) for j in excluded[start[i]:start[i + 1]]}
    x = mesh.rest_positions
    want = {(int(i), int(j)) for i, j in zip(mesh.spring_a, mesh.spring_b) if np.linalg.norm(x[i] - x[j]) < reach}
    assert listed == want | {(j, i) for i, j in want} and len(want) == 2 * 2 * 6 * 5  # the structural springs
    assert all((np.diff(excluded[start[i]:start[i + 1]]) > 0).all() for i in range(mesh.num_points))
    # A grid at the shipped spacing: its springs are longer than the reach, so nothing is left out.
    assert excluded_pairs(mesh_of(scene_of("selfCollision")), 2.0 * 0.0095)[1].size == 0


@pytest.mark.parametrize("differentiable", [False, True], ids=["forward", "differentiable"])
def test_mesh_self_collision_leaves_out_joined_neighbours(differentiable, device):
    reach = 0.02
    scene, mesh = two_sheets(reach)
    solver = Solver(scene, device=device, precision="float64", differentiable=differentiable, mesh=mesh)
    x = mesh.rest_positions
    src, dst = state_of(solver, x, np.zeros_like(x)), solver.new_state()
    solver.run_stage("self_collision", solver.material(), src, src, dst)
    want = numpy_pushes(scene, mesh, x)
    assert np.abs(want - x)[:, 1].min() > 1e-5  # every vertex is pushed away from the other sheet
    np.testing.assert_allclose(dst.x.numpy(), want, rtol=0.0, atol=1e-12)
    # One sheet alone, at rest, is not pushed at all: its neighbours in reach are joined by springs.
    single = dataclasses.replace(mesh, rest_positions=np.where((np.arange(len(x)) >= 36)[:, None], x + 1.0, x))
    solver = Solver(scene, device=device, precision="float64", differentiable=differentiable, mesh=single)
    src, dst = state_of(solver, single.rest_positions, np.zeros_like(x)), solver.new_state()
    solver.run_stage("self_collision", solver.material(), src, src, dst)
    np.testing.assert_array_equal(dst.x.numpy(), single.rest_positions)


def test_sequential_provot_is_refused_on_a_mesh():
    scene = scene_of("pinned2").with_simulation(provot="sequential")
    with pytest.raises(ValueError, match="mesh cloth"):
        Solver(scene, mesh=mesh_of(scene))
