"""Scenes, probes and step helpers that the kernel tests share: variants of the shipped scenes, inputs that give
each stage work to do, the oracle's stage and rollout, and states in and out of a solver.

Tolerances. float64 kernels and the oracle evaluate the same formulas in a different order, so they agree to a few
ulp of the positions (|x| < 2): 1e-10 leaves a wide margin and still catches any real error (a wrong push or
correction is at least ~1e-6). float32: see ``F32_ATOL`` and ``f32_reliable``.
"""

from __future__ import annotations

import functools
import zlib
from pathlib import Path

import numpy as np
import oracle
import warp as wp

from warpcloth.grid_passes import GridPasses
from warpcloth.options import SolverOptions
from warpcloth.scene import Scene, load_scene, parse_scene
from warpcloth.solver import Solver, State

SCENES = Path(__file__).resolve().parent.parent / "scenes"
SCENE_NAMES = sorted(p.stem for p in SCENES.glob("*.json"))

# The gather passes of CUDA, run on the CPU.
GATHER = SolverOptions(grid_passes=True)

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


def pass_names(solver: Solver) -> list[str]:
    """Each pass of the solver's step as ``stage+stage...``, the form ``oracle_stage`` takes."""
    return ["+".join(p.stages) for p in solver.passes]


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
    if change == "friction-ramp":  # friction ramping in over 2 cm of penetration instead of CS184's at entry
        return scene.with_simulation(friction_ramp=0.02)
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
    "sphere+plane:small20:no-self-collision:friction-ramp",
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
    if stage == "provot":  # where the scene has a sphere, Provot's pass also keeps its inside empty
        x = oracle.provot(scene, x, springs)
        return oracle.hold_outside_sphere(scene, x) if scene.sphere is not None else x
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
        if scene.sphere is not None:  # the sphere's hold after the corrections
            after = oracle.provot(scene, x, springs_of(scene))
            near |= np.abs(np.linalg.norm(after - np.asarray(scene.sphere.origin), axis=1) - scene.sphere.radius) < band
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
    solver = Solver(scene, device="cpu", precision=precision, copies=copies, options=GATHER)
    mat = material_for(solver, copy_scenes(scene, copies)) if copies > 1 else solver.material()
    x, x_last = perturbed_start(scene)
    return scene, solver, mat, x, state_of(solver, np.tile(x, (copies, 1)), np.tile(x - x_last, (copies, 1)))


def grid_passes_of(solver: Solver, collide: bool = True, **layout) -> GridPasses:
    """The solver's grid passes in a layout (``GridPasses`` keywords), by default the colliders in the Verlet pass."""
    return GridPasses(solver.model, collide=collide, **layout)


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


def warp_rollout(case: str, steps: int, precision: str, copies: int = 1, options: SolverOptions | None = None,
                 device: str = "cpu") -> np.ndarray:
    scene = variant(case)
    solver = Solver(scene, device=device, precision=precision, copies=copies, options=options)
    mat = material_for(solver, copy_scenes(scene, copies)) if copies > 1 else solver.material()
    x, x_last = perturbed_start(scene)
    state = state_of(solver, np.tile(x, (copies, 1)), np.tile(x - x_last, (copies, 1)))
    traj = [state.x.numpy().copy()]
    for _ in range(steps):
        solver.step(mat, state, state)
        traj.append(state.x.numpy().copy())  # numpy() of a CPU array is a view
    return np.stack(traj).astype(np.float64)


def small(name: str, n: int = 12) -> Scene:
    """A shipped scene on an ``n`` x ``n`` grid with the shipped spacing, arranged so that its non-smooth stage is
    active within a short horizon (the gradient tests): Provot on the pinned cloths, the sphere and the plane just
    below the cloth, self-collision in contact from the first step."""
    size = (n - 1) / 49.0
    data = load_scene(SCENES / f"{name}.json").to_dict()
    c = data["cloth"]
    c.update(num_width_points=n, num_height_points=n, width=size, height=size)
    c["pinned"] = {"pinned2": [[0, 0], [n - 1, 0]], "pinned4": [[0, 0], [n - 1, 0], [0, n - 1], [n - 1, n - 1]]}.get(
        name, [])
    if "sphere" in data:  # its top 1 cm below the cloth: contact from frame 5
        data["sphere"].update(origin=[size / 2, 1.0 - 0.01 - 0.08, size / 2], radius=0.08)
    if name == "plane":  # 1 cm below the cloth: contact from frame 7
        data["plane"]["point"] = [0.0, 0.99, 0.0]
    if name == "selfCollision":
        # Reach 0.025: structural neighbours (0.0204 apart) push each other from the first step, diagonal ones
        # (0.0289) stay out of reach, so pairs are in contact all along without entering and leaving it.
        c["thickness"] = 0.0125
    return parse_scene(data, source=f"{name} {n}x{n}")


def render_scene(n: int = 12, orientation: int = 1, sphere: bool = False, plane: bool = False) -> Scene:
    """A 1 x 1 cloth of n x n points (vertical: orientation 1), with a sphere and a plane where asked: what the
    rendering tests draw."""
    cloth = {
        "damping": 0.2,
        "density": 150.0,
        "ks": 5000.0,
        "enable_structural": True,
        "enable_shearing": True,
        "enable_bending": True,
        "orientation": orientation,
        "width": 1,
        "height": 1,
        "num_width_points": n,
        "num_height_points": n,
        "thickness": 0.0095,
    }
    data = {"cloth": cloth}
    if sphere:
        data["sphere"] = {"origin": [0.5, 0.2, 0.5], "radius": 0.2, "friction": 0.3}
    if plane:
        data["plane"] = {"point": [0, 0, 0], "normal": [0, 1, 0], "friction": 0.5}
    return parse_scene(data)


def flat_positions(n: int, vertical: bool, level: float = 0.0) -> np.ndarray:
    """A flat n x n cloth spanning [0, 1]^2: in the xy-plane at z = level, or the xz-plane at y = level."""
    u, v = np.meshgrid(np.linspace(0.0, 1.0, n), np.linspace(0.0, 1.0, n))
    u, v, c = u.ravel(), v.ravel(), np.full(n * n, level)
    return np.stack([u, v, c], 1) if vertical else np.stack([u, c, v], 1)
