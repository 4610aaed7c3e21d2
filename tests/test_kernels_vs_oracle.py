"""The Warp kernels against the NumPy oracle (tests/oracle.py), stage by stage and for whole steps, on the CPU.

Every stage alone (``Solver.run_stage``) gets inputs built so that the stage has work to do (masses crossing the
plane, inside the sphere, within self-collision reach, springs beyond 110%), and its output is compared with the
oracle's on the same inputs. Short rollouts compare whole steps. Scenes: the five shipped ones and variants of them
(spring types disabled, extra pins, a sphere and a plane together, a batch of copies with different materials).

On the CPU the forward solver runs its own kernels (each spring and pair once, with atomics) and keeps a
self-collision neighbour list across steps; the tests at the end check that list's bookkeeping (reuse, staleness,
overflow) and run the gather kernels and per-step hash grid that CUDA uses, on the CPU.

Tolerances. float64 kernels and the oracle evaluate the same formulas in a different order, so they agree to a few
ulp of the positions (|x| < 2): 1e-10 leaves a wide margin and still catches any real error (a wrong push or
correction is at least ~1e-6). float32: see ``F32_ATOL`` and ``f32_reliable``.
"""

from __future__ import annotations

import functools
import zlib
from pathlib import Path

import numpy as np
import pytest
import warp as wp

import oracle
from warpcloth.grid_passes import GridPasses
from warpcloth.scene import Scene, load_scene, parse_scene
from warpcloth.simulator import Simulator
from warpcloth.solver import Solver, State

SCENES = Path(__file__).resolve().parent.parent / "scenes"
SCENE_NAMES = sorted(p.stem for p in SCENES.glob("*.json"))

F64_ATOL = 1e-10
# float32: a stage computes a small correction (a push, a spring force times dt^2 / m, a Provot share; < 0.02) from
# differences of float32 positions, adds it to x and rounds once: the output is off by about half an ulp of x
# (|x| < 2, ulp(1) = 1.2e-7; measured 6e-8 at most). 3e-7 allows 2.5 ulp of x.
F32_ATOL = 3e-7
# Within this distance of a threshold (a spring at exactly 1.1 * rest, a pair at exactly the self-collision reach,
# a mass on the sphere or the plane) float32 rounding may decide the other way than float64. The correction itself
# is then ~0, but a Provot or self-collision mean changes its count, so such masses are left out of the float32
# stage comparison (about one in a thousand). The inputs are float32 numbers, so the float32 lengths and distances
# that are compared with thresholds are off by ~1e-9 (a rounding of a difference ~0.02) and 1e-6 is a wide margin.
F32_THRESHOLD_BAND = 1e-6


@functools.cache
def shipped(name: str) -> Scene:
    return load_scene(SCENES / f"{name}.json")


def _sphere_and_plane() -> Scene:
    # The sphere cuts the plane, so masses near the plane can be inside both (the plane acts first).
    data = shipped("sphere").to_dict()
    data["plane"] = {"point": [0.0, 0.15, 0.0], "normal": [0.0, 1.0, 0.0], "friction": 0.4}
    return parse_scene(data, source="sphere+plane")


def _small(scene: Scene, n: int) -> Scene:
    # A smaller cloth with the shipped grid spacing (1/49), so the self-collision reach keeps its meaning.
    size = (n - 1) / 49.0
    return scene.with_cloth(num_width_points=n, num_height_points=n, width=size, height=size, pinned=[[0, 0]])


@functools.cache
def variant(name: str) -> Scene:
    """Shipped scenes by name, and variants ``base:change:change...``, changes applied left to right."""
    base, *changes = name.split(":")
    scene = _sphere_and_plane() if base == "sphere+plane" else shipped(base)
    for change in changes:
        scene = _changed(scene, change)
    return scene


def _changed(scene: Scene, change: str) -> Scene:
    if change == "no-structural":
        return scene.with_cloth(enable_structural=False)
    if change == "no-shearing-bending":
        return scene.with_cloth(enable_shearing=False, enable_bending=False)
    if change == "pins":  # a pinned row, a pinned column and a corner
        nw, nh = scene.cloth.num_width_points, scene.cloth.num_height_points
        pins = [[x, nh // 2] for x in range(0, nw, 3)] + [[nw // 3, y] for y in range(nh)] + [[nw - 1, nh - 1]]
        return scene.with_cloth(pinned=pins)
    if change == "no-self-collision":
        return scene.with_simulation(self_collision=False)
    if change == "damped-substeps":  # other damping and substep count, so dt and 1 / substeps differ
        return scene.with_cloth(damping=3.0).with_simulation(simulation_steps=45)
    if change.startswith("small"):
        return _small(scene, int(change[len("small"):]))
    if change.startswith("wide"):  # "wide70x9": a 70 x 9 grid with the shipped spacing
        nw, nh = (int(k) for k in change[len("wide"):].split("x"))
        return scene.with_cloth(num_width_points=nw, num_height_points=nh, width=(nw - 1) / 49.0,
                                height=(nh - 1) / 49.0, pinned=[[0, 0], [nw - 1, 0]])
    raise ValueError(change)


# The shipped 50 x 50 scenes, and variants on smaller grids (the oracle's brute-force self-collision is slow).
STAGE_CASES = [
    *SCENE_NAMES,
    "pinned2:small20:no-structural",
    "pinned4:small20:no-shearing-bending",
    "plane:small24:pins",
    "selfCollision:small20:damped-substeps",
    "sphere+plane",
    "sphere+plane:small20:no-self-collision",
]


# --- copies: one scene per copy, each with its own material --------------------------------------------------


def copy_scenes(scene: Scene, copies: int) -> list[Scene]:
    """Per-copy scenes whose material differs (ks, damping, density, frictions), as the solver's Material does."""
    out = []
    for k in range(copies):
        data = scene.with_cloth(ks=scene.cloth.ks * (1.0 + 0.3 * k), damping=min(100.0, scene.cloth.damping + k),
                                density=scene.cloth.density * (1.0 + 0.5 * k)).to_dict()
        for collider in ("sphere", "plane"):
            if collider in data:
                data[collider]["friction"] = (data[collider]["friction"] + 0.2 * k) % 1.0
        out.append(parse_scene(data, source=f"{scene.source} copy {k}"))
    return out


def material_for(solver: Solver, scenes: list[Scene]):
    return solver.material(
        ks=[s.cloth.ks for s in scenes],
        damping=[s.cloth.damping / 100.0 for s in scenes],  # the oracle's (and CS184's) per-step damping
        mass=[s.cloth.mass_per_point for s in scenes],
        sphere_friction=[s.sphere.friction if s.sphere else 0.0 for s in scenes],
        plane_friction=[s.plane.friction if s.plane else 0.0 for s in scenes],
    )


# --- inputs that give every stage work to do ---------------------------------------------------------------------


def probe(scene: Scene, stage: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(x_last, x)`` for one cloth: the positions before the step and the input of ``stage``."""
    c = scene.cloth
    spacing = min(c.width / (c.num_width_points - 1), c.height / (c.num_height_points - 1))
    n = c.num_points
    rest = oracle.grid_positions(scene)
    # Noise of a third of the spacing stretches many springs beyond 110% and brings many pairs within reach.
    last = rest + rng.normal(scale=spacing / 3.0, size=(n, 3))
    x = last + rng.normal(scale=spacing / 10.0, size=(n, 3))
    stage = stage.split("+")[-1]  # fused stages: the inputs their last part needs (the noise serves the others)
    if stage == "plane":
        # Masses within +-0.01 of the plane, moving by up to 0.02 along its normal: many cross it; 1% end exactly
        # on it (no collision) and 1% come from exactly on it.
        p, nrm = np.asarray(scene.plane.point), np.asarray(scene.plane.normal)
        last = last - np.outer((last - p) @ nrm, nrm) + np.outer(rng.uniform(-0.01, 0.01, n), nrm)
        x = last + np.outer(rng.uniform(-0.02, 0.02, n), nrm)
        k = n // 100
        x[:k] -= np.outer((x[:k] - p) @ nrm, nrm)
        last[k:2 * k] -= np.outer((last[k:2 * k] - p) @ nrm, nrm)
    elif stage == "sphere":
        # Masses on a shell from 0.8 to 1.1 radii around the centre, and one exactly at the centre.
        s = scene.sphere
        o = np.asarray(s.origin)
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        x = o + u * (s.radius * rng.uniform(0.8, 1.1, n))[:, None]
        last = x + rng.normal(scale=0.01, size=(n, 3))
        x[n // 2] = o
    # float32 numbers, so that float32 and float64 runs start from the same inputs and share the oracle's output.
    return last.astype(np.float32).astype(np.float64), x.astype(np.float32).astype(np.float64)


def state_of(solver: Solver, x: np.ndarray, v: np.ndarray) -> State:
    return State(x=wp.array(x, dtype=solver.vec3, device=solver.device),
                 v=wp.array(v, dtype=solver.vec3, device=solver.device))


@functools.cache
def springs_of(scene: Scene):
    return oracle.build_springs(scene, oracle.grid_positions(scene))


def oracle_stage(scene: Scene, stage: str, last: np.ndarray, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    if "+" in stage:  # stages a kernel fuses, e.g. "self_collision+plane": one after the other
        for part in stage.split("+"):
            x, v = oracle_stage(scene, part, last, x, v), None
        return x
    springs = springs_of(scene)
    if stage == "verlet":
        return oracle.verlet(scene, x, x - v, oracle.spring_forces(scene, x, springs))
    if stage == "self_collision":
        return oracle.self_collision(scene, x)
    if stage == "plane":
        return oracle.collide_plane(scene, x, last)
    if stage == "sphere":
        return oracle.collide_sphere(scene, x, last)
    if stage == "provot":
        return oracle.provot(scene, x, springs)
    raise KeyError(stage)


def f32_reliable(scene: Scene, stage: str, last: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Masses whose ``stage`` output float32 must reproduce: none of their tests is within rounding of a threshold."""
    if "+" in stage:  # fused stages: reliable in every part, each part's test made on its own input
        ok = np.ones(len(x), dtype=bool)
        for part in stage.split("+"):
            ok &= f32_reliable(scene, part, last, x)
            x = oracle_stage(scene, part, last, x, x - last)
        return ok
    band = F32_THRESHOLD_BAND
    near = np.zeros(len(x), dtype=bool)
    if stage == "provot":
        a, b, _, rest = springs_of(scene)
        length = np.linalg.norm(x[b] - x[a], axis=1)
        bad = np.abs(length - oracle.PROVOT_MAX_STRETCH * rest) < band
        near[a[bad]] = near[b[bad]] = True
    elif stage == "self_collision":
        reach = 2.0 * scene.cloth.thickness
        lo, hi = (reach - band) ** 2, (reach + band) ** 2
        sq = np.einsum("ij,ij->i", x, x)
        for start in range(0, len(x), 512):
            # Squared distances through BLAS: their error (~1e-15) is far below the band's (~4e-8).
            d2 = sq[start:start + 512, None] + sq[None, :] - 2.0 * x[start:start + 512] @ x.T
            near[start:start + 512] = ((d2 > lo) & (d2 < hi)).any(axis=1)
    elif stage == "sphere":
        dist = np.linalg.norm(x - np.asarray(scene.sphere.origin), axis=1)
        near = (np.abs(dist - scene.sphere.radius) < band) | (dist < band)  # at the centre: no direction
    elif stage == "plane":
        p, nrm = np.asarray(scene.plane.point), np.asarray(scene.plane.normal)
        near = (np.abs((x - p) @ nrm) < band) | (np.abs((last - p) @ nrm) < band)
    return ~near


@functools.cache
def stage_case(case: str, stage: str, copies: int = 1):
    """Inputs ``(last, x, v)`` of ``stage`` for ``copies`` copies, the oracle's output and the float32-reliable mask."""
    scene = variant(case)
    rng = np.random.default_rng(zlib.crc32(f"{case} {stage}".encode()))
    inputs = [probe(scene, stage, rng) for _ in range(copies)]
    last, x = np.concatenate([p[0] for p in inputs]), np.concatenate([p[1] for p in inputs])
    v = x - last  # exact: a difference of float32 numbers
    n = scene.cloth.num_points
    want, ok = [], []
    for k, s in enumerate(copy_scenes(scene, copies) if copies > 1 else [scene]):
        sl = slice(k * n, (k + 1) * n)
        want.append(oracle_stage(s, stage, last[sl], x[sl], v[sl]))
        ok.append(f32_reliable(s, stage, last[sl], x[sl]))
    return last, x, v, np.concatenate(want), np.concatenate(ok)


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("case", STAGE_CASES)
def test_each_stage_alone(case, precision):
    scene = variant(case)
    solver = Solver(scene, device="cpu", precision=precision)
    mat = solver.material()
    for stage in solver.stage_names:
        last, x, v, want, ok = stage_case(case, stage)
        dst = solver.new_state()
        solver.run_stage(stage, mat, state_of(solver, last, np.zeros_like(last)), state_of(solver, x, v), dst)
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
    for stage in solver.stage_names:
        last, x, v, want, ok = stage_case(case, stage, copies)
        dst = solver.new_state()
        solver.run_stage(stage, mat, state_of(solver, last, v), state_of(solver, x, v), dst)
        got = dst.x.numpy().astype(np.float64)
        if precision == "float64":
            np.testing.assert_allclose(got, want, rtol=0, atol=F64_ATOL, err_msg=stage)
        else:
            np.testing.assert_allclose(got[ok], want[ok], rtol=0, atol=F32_ATOL, err_msg=stage)


# --- whole steps -------------------------------------------------------------------------------------------------


def perturbed_start(scene: Scene, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A crumpled start ``(x, x_last)``: many springs over-stretched and many pairs in reach from the first step."""
    rng = np.random.default_rng(seed)
    c = scene.cloth
    spacing = min(c.width / (c.num_width_points - 1), c.height / (c.num_height_points - 1))
    x = oracle.grid_positions(scene) + rng.normal(scale=spacing / 4.0, size=(c.num_points, 3))
    pins = list(c.pinned_indices)
    x[pins] = oracle.grid_positions(scene)[pins]
    x_last = x - rng.normal(scale=spacing / 20.0, size=x.shape)
    x_last[pins] = x[pins]
    return x, x_last


def grid_passes_start(case: str, copies: int, precision: str = "float64"):
    """``(scene, solver, material, x, start)`` for comparing grid-pass layouts on a case: a CPU solver over
    ``copies`` copies of it (materials differing per copy), and its perturbed start tiled over the copies."""
    scene = variant(case)
    solver = Solver(scene, device="cpu", precision=precision, copies=copies, grid_passes=True)
    mat = material_for(solver, copy_scenes(scene, copies)) if copies > 1 else solver.material()
    x, x_last = perturbed_start(scene)
    return scene, solver, mat, x, state_of(solver, np.tile(x, (copies, 1)), np.tile(x - x_last, (copies, 1)))


def grid_passes_of(solver: Solver, scene: Scene, **layout) -> GridPasses:
    """The solver's grid passes in a layout (``GridPasses`` keywords), the colliders in the Verlet pass."""
    c = scene.cloth
    return GridPasses(solver, c.enable_structural, c.enable_shearing, c.enable_bending, collide=True, **layout)


def unwritten_state(solver: Solver) -> State:
    """A state of NaNs, so that a comparison fails for any mass a kernel leaves unwritten."""
    state = solver.new_state()
    state.x.fill_(np.nan)
    state.v.fill_(np.nan)
    return state


def separate_passes(passes: GridPasses, mat, start: State, solver: Solver) -> tuple[State, State]:
    """``(after Verlet, after Provot)``: one step of ``passes`` as its two stages, from ``start``."""
    mid, end = unwritten_state(solver), unwritten_state(solver)
    passes.run_verlet(mat, start, start, mid)
    passes.run_provot(mat, start, mid, end)
    return mid, end


@functools.cache
def oracle_rollout(case: str, steps: int, copies: int = 1) -> np.ndarray:
    """(steps + 1, copies * N, 3) oracle positions from the perturbed start (the same start for every copy)."""
    scene = variant(case)
    out = []
    for s in copy_scenes(scene, copies) if copies > 1 else [scene]:
        x, x_last = perturbed_start(scene)
        springs = springs_of(s)
        traj = [x]
        for _ in range(steps):
            x, x_last = oracle.step(s, x, x_last, springs)
            traj.append(x)
        out.append(np.stack(traj))
    return np.concatenate(out, axis=1)


def warp_rollout(case: str, steps: int, precision: str, copies: int = 1, grid_passes: bool | None = None
                 ) -> np.ndarray:
    scene = variant(case)
    solver = Solver(scene, device="cpu", precision=precision, copies=copies, grid_passes=grid_passes)
    mat = material_for(solver, copy_scenes(scene, copies)) if copies > 1 else solver.material()
    x, x_last = perturbed_start(scene)
    state = state_of(solver, np.tile(x, (copies, 1)), np.tile(x - x_last, (copies, 1)))
    scratch = solver.scratch()
    traj = [state.x.numpy().copy()]
    for _ in range(steps):
        solver.step(mat, state, state, scratch)
        traj.append(state.x.numpy().copy())  # numpy() of a CPU array is a view
    return np.stack(traj).astype(np.float64)


# 50 x 50 scenes for a few steps (the oracle's brute-force self-collision is the cost), small ones for longer.
ROLLOUT_CASES = [(name, 2) for name in SCENE_NAMES] + [
    ("sphere+plane:small12", 40),
    ("pinned4:small16", 40),
    ("selfCollision:small14", 40),
    ("pinned2:no-self-collision", 10),
]


@pytest.mark.parametrize("case,steps", ROLLOUT_CASES)
def test_rollout_float64(case, steps):
    got = warp_rollout(case, steps, "float64")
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
]


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("case,steps,copies", GRID_PASS_CASES)
def test_grid_passes_rollout(case, steps, copies, precision):
    steps = steps if precision == "float64" else min(steps, 10)  # float32: see F32_ROLLOUT_ATOL
    got = warp_rollout(case, steps, precision, copies=copies, grid_passes=True)
    want = oracle_rollout(case, steps, copies=copies)
    np.testing.assert_allclose(got, want, rtol=0, atol=F64_ATOL if precision == "float64" else F32_ROLLOUT_ATOL)


def test_grid_passes_fuse_only_what_the_scene_allows():
    names = {case: Solver(variant(case), device="cpu", grid_passes=True).stage_names
             for case in ("sphere+plane:small12:no-self-collision", "sphere+plane:small12", "pinned2:no-self-collision")}
    assert names == {
        "sphere+plane:small12:no-self-collision": ["verlet+plane+sphere", "provot"],
        "sphere+plane:small12": ["verlet", "self_collision", "plane", "sphere", "provot"],
        "pinned2:no-self-collision": ["verlet", "provot"],
    }


def test_rollout_float64_batched():
    got = warp_rollout("sphere+plane:small12", 20, "float64", copies=3)
    np.testing.assert_allclose(got, oracle_rollout("sphere+plane:small12", 20, copies=3), rtol=0, atol=F64_ATOL)


# float32 rollouts from the crumpled start: each step adds about half an ulp per mass and the springs, Provot and
# the self-collision spread it to neighbours; measured 4e-7 at most over these few steps. Longer float32 runs part
# from float64 by much more as soon as rounding decides one threshold differently (a plane crossing, a Provot
# count: 1e-3 after 40 steps on sphere+plane:small12), so these rollouts stay short. A wrong kernel is off by far
# more than 5e-6 (a dropped push or spring moves masses by >= 1e-4 within one step here).
F32_ROLLOUT_ATOL = 5e-6


@pytest.mark.parametrize("case,steps", [(name, 2) for name in SCENE_NAMES] + [("sphere+plane:small12", 10)])
def test_rollout_float32(case, steps):
    got = warp_rollout(case, steps, "float32")
    want = oracle_rollout(case, steps)
    np.testing.assert_allclose(got, want, rtol=0, atol=F32_ROLLOUT_ATOL)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_simulator_frames_with_and_without_graph(precision):
    # Whole frames through the user-facing Simulator, replayed from a captured graph or launched one by one, from
    # the crumpled start: both give the same bits, and they follow the oracle.
    case = "sphere+plane:small12"
    scene = variant(case)
    x, x_last = perturbed_start(scene)
    frames = []
    for graph in (False, True):
        sim = Simulator(scene, device="cpu", precision=precision, graph=graph)
        sim.state.x.assign(x)
        sim.state.v.assign(x - x_last)
        frames.append(sim.rollout(2))
        if not graph:  # the list went stale within these frames, so the graph must have rebuilt it in its replays
            assert _self_collision_stage(sim.solver).rebuilds > 2
    np.testing.assert_array_equal(frames[0], frames[1])
    steps = scene.simulation.simulation_steps
    want = oracle_rollout(case, 2 * steps)[::steps]
    if precision == "float64":
        np.testing.assert_allclose(frames[0], want, rtol=0, atol=F64_ATOL)
    else:  # 60 steps: loose, see F32_ROLLOUT_ATOL; this checks that the float32 frames are the right frames
        np.testing.assert_allclose(frames[0], want, rtol=0, atol=1e-2)


# --- the CPU self-collision's neighbour list ------------------------------------------------------------------


def _self_collision_stage(solver):
    return next(run for name, run in solver._stages if name.startswith("self_collision"))


def test_neighbour_list_overflow_looks_in_the_cells(monkeypatch):
    # With room for one listed pair per mass, most masses of the crumpled start have more: they must find them in
    # the cells of the build instead, and the rollout must still match the oracle.
    from warpcloth import self_collision

    monkeypatch.setattr(self_collision, "LIST_CAPACITY", 1)
    case, steps = "selfCollision:small14", 20
    scene = variant(case)
    solver = Solver(scene, device="cpu", precision="float64")
    x, x_last = perturbed_start(scene)
    state = state_of(solver, x, x - x_last)
    mat, scratch = solver.material(), solver.scratch()
    for _ in range(steps):
        solver.step(mat, state, state, scratch)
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
    from warpcloth.self_collision import _hash_grid_stage

    solver = Solver(variant(case), device="cpu", precision="float64", differentiable=True)
    mat = solver.material()
    hash_grid = _hash_grid_stage(solver)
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
    from warpcloth.grid_passes import GridPasses

    flat = Solver(variant("pinned2"), device="cpu", grid_passes=True)
    vertical = Solver(variant("selfCollision"), device="cpu", grid_passes=True)
    per_direction = [GridPasses(s, True, True, True, False) for s in (flat, vertical)]
    assert per_direction[0].uniform_rest and not per_direction[1].uniform_rest
    spacing = 1.0 / 49.0
    np.testing.assert_allclose(np.array(per_direction[0].rest_uniform),
                               spacing * np.array([1, 1, np.sqrt(2), np.sqrt(2), 2, 2]), rtol=1e-6)
    with pytest.raises(ValueError, match="forward-only"):
        Solver(variant("pinned2"), device="cpu", differentiable=True, grid_passes=True)


@pytest.mark.parametrize("tile_rows,column", [(4, 1), (8, 1), (4, 2), (2, 3)])
@pytest.mark.parametrize("case,copies", [("sphere+plane:small12:no-self-collision", 3), ("pinned2:wide70x9", 1)])
def test_grid_passes_tiled_layout_updates_every_mass_as_the_row_major_one(case, copies, tile_rows, column):
    # The tiled layout only changes which thread updates which mass (tiles of 4 x 64 or 8 x 32 masses, or with
    # 2 or 3 masses a thread down its column, 8 x 64 and 6 x 128, here overhanging the grid in x and y): one step
    # of the two passes as separate stages must give the row-major result bit for bit.
    scene, solver, mat, x, start = grid_passes_start(case, copies)
    results = []
    for rows, masses in ((0, 1), (tile_rows, column)):
        mid, end = separate_passes(grid_passes_of(solver, scene, tile_rows=rows, column=masses), mat, start, solver)
        results.append((mid.x.numpy().copy(), end.x.numpy().copy(), end.v.numpy().copy()))
    assert np.isfinite(results[0][1]).all() and not np.array_equal(results[0][1], np.tile(x, (copies, 1)))
    for got, want in zip(results[1], results[0]):
        np.testing.assert_array_equal(got, want)


def test_masses_a_thread_down_its_column_need_tiles_of_rows():
    scene = variant("pinned2")
    solver = Solver(scene, device="cpu", grid_passes=True)
    for layout in (dict(tile_rows=0, column=2), dict(patch=(16, 8), column=2), dict(tile_rows=4, column=0)):
        with pytest.raises(ValueError, match="down its column"):
            grid_passes_of(solver, scene, **layout)
