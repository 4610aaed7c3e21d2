"""warpcloth's mesh cloth against Newton's cloth solvers (XPBD and VBD) on the same triangle meshes, in one run.

Run from the repository root: ``python -m benchmarks.newton_mesh --device cuda:0 [--points 1024] [--json OUT.json]``
(``--device cpu``: 64 x 64 by default). Newton is an optional peer: without it the script says so and exits 0.
``--meshes`` and ``--solvers`` choose a part of the run; Newton's ModelBuilder builds a cloth in Python loops, so at
1024 x 1024 building takes minutes (each build's time is printed).

Meshes, each given to both simulators as the same vertices, triangles and fixed vertices, above a ground plane:

- ``grid``: a 1 m square of ``--points`` x ``--points`` vertices at 1 m height, each cell split into two triangles
  (CS184's split, :func:`warpcloth.model.grid_triangles`), its x = 0 edge fixed (Newton's cloth_hanging example
  fixes one side) so that it swings down onto the ground.
- ``tablecloth``: the round tablecloth of scenes/examples (rings of near-equilateral triangles, 0.75 m radius) at
  the height of its example scene, its centre vertex fixed, so that it drapes round that point.

warpcloth: the mesh written as an OBJ file and loaded as the scene's ``cloth.mesh`` (springs, area masses and pins
by warpcloth.mesh_model's rules), CS184's material (ks 5000 N/m per spring, 150 kg per square unit, damping 0.2),
plane friction 0.5, float32, captured frames; self-collision off (Newton's particle self-contact is off too).
Its explicit Verlet needs a substep within its stability limit: the scene's substeps per 1/60 s frame are the
fewest whose substep is within 90% of :func:`warpcloth.stable_timestep` (the rule of the accuracy sweep), and ks per
spring is kept at every resolution (the same material), so that count grows with the number of points
(benchmarks/gpu_speed.py and mesh_speed.py scale ks down instead, to keep CS184's 30 substeps stable).

Newton: ``ModelBuilder.add_cloth_mesh`` with the settings of Newton's cloth_hanging example (benchmarks/
newton_cloth.py): 10 substeps per 1/60 s frame, 10 solver iterations, edge bending ke 10; XPBD with springs on the
edges and across them (spring ke 1e3, kd 1), VBD with triangle (StVK) membranes (tri ke = ka = 1e3, kd 1e2) and
graph colouring; the same mass per area as warpcloth's, particle radius half the median edge length, a ground plane,
soft contact ke 1e2 (kd 1e2 for VBD, 1 for XPBD), mu 1; CUDA graph capture of whole frames on CUDA.

The models differ: warpcloth's is CS184's explicit mass-spring step, many small substeps; XPBD solves spring
constraints implicitly and VBD minimises an implicit-Euler energy per vertex block, both taking few large substeps.
So ms per substep compares the cost of one step, and simulated seconds per wall second (the substep's length over
its cost) the cost of the motion; neither says the motions agree. Each model is timed in rounds taken in turn
(``--repeats``, median reported), so that a change in the machine's load meets all alike; on the CPU the time is
the simulating thread's CPU time (Warp's CPU kernels run in the calling thread), on CUDA synchronised wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import tempfile
import time
from importlib.resources import files

import numpy as np
import warp as wp

from warpcloth import Simulator, parse_scene, stable_timestep
from warpcloth.mesh_io import PolygonMesh, edge_faces, polygon_mesh, read_mesh, write_obj
from warpcloth.model import grid_triangles

from . import newton_cloth
from .common import commit, cpu_name, gpu_name

MESHES = ("grid", "tablecloth")
SOLVERS = ("xpbd", "vbd")
FPS = 60.0  # Newton's example's frame rate; warpcloth's scenes here use it too
STABILITY_SAFETY = 0.9  # the accuracy sweep's margin below the predicted stability limit
MATERIAL = {"ks": 5000.0, "density": 150.0, "damping": 0.2, "thickness": 0.0095}  # CS184's shipped scenes
PLANE = {"point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0], "friction": 0.5}
GRID_HEIGHT = 1.0  # m, CS184's horizontal cloth height
TABLECLOTH_HEIGHT = 0.85  # m, scenes/examples/tablecloth.json's translate


# -- the meshes ---------------------------------------------------------------------------------------------------


def grid_mesh(points: int) -> tuple[PolygonMesh, list[int]]:
    """A 1 m square of points x points vertices in the plane y = GRID_HEIGHT, two triangles per cell, and its fixed
    vertices (the x = 0 column)."""
    if points < 2:
        raise ValueError(f"--points must be at least 2, got {points}")
    s = np.linspace(0.0, 1.0, points)
    x, z = np.meshgrid(s, s)  # index y * points + x, as the grid's points
    pos = np.stack([x.ravel(), np.full(points * points, GRID_HEIGHT), z.ravel()], axis=1)
    tris = grid_triangles(points, points).astype(np.int64)
    mesh = polygon_mesh(pos, np.full(len(tris), 3), tris.ravel(), source=f"grid {points} x {points}")
    return mesh, [row * points for row in range(points)]


def tablecloth_mesh() -> tuple[PolygonMesh, list[int]]:
    """The shipped round tablecloth at its example's height, and its fixed vertex (vertex 0, the centre)."""
    path = files("warpcloth.scenes") / "examples" / "tablecloth.obj"
    mesh = read_mesh(str(path))
    if not np.allclose(mesh.points[0], 0.0):
        raise RuntimeError(f"{path}: vertex 0 is not the disc's centre; scenes/examples/make_meshes.py changed")
    matrix = np.eye(4)
    matrix[1, 3] = TABLECLOTH_HEIGHT
    return mesh.transformed(matrix), [0]


def triangles_of(mesh: PolygonMesh) -> np.ndarray:
    if not (mesh.face_counts == 3).all():
        raise ValueError(f"{mesh.where()}: the benchmark's meshes are triangle meshes")
    return np.asarray(mesh.face_indices, dtype=np.int64).reshape(-1, 3)


def median_edge(mesh: PolygonMesh) -> float:
    a, b = np.divmod(edge_faces(mesh)[0], mesh.num_points)
    return float(np.median(np.linalg.norm(mesh.points[a] - mesh.points[b], axis=1)))


# -- warpcloth ----------------------------------------------------------------------------------------------------


class WarpclothRun:
    """warpcloth's Simulator on the mesh as a scene's ``cloth.mesh``."""

    name = "warpcloth"

    def __init__(self, mesh: PolygonMesh, pinned: list[int], device: str, folder: str):
        path = os.path.join(folder, "cloth.obj")
        write_obj(path, mesh)
        data = {"cloth": {"mesh": path, **MATERIAL, "pinned_vertices": pinned}, "plane": PLANE,
                "simulation": {"frames_per_sec": FPS, "simulation_steps": 1, "self_collision": False}}
        scene = parse_scene(data, source=f"{mesh.where()} (warpcloth)")
        limit = stable_timestep(scene)
        self.substeps = max(1, math.ceil(1.0 / (FPS * STABILITY_SAFETY * limit) - 1e-9))
        self.scene = scene.with_simulation(simulation_steps=self.substeps)
        self.sim = Simulator(self.scene, device=device, precision="float32", graph=True)
        self.device = self.sim.device

    def frame(self) -> None:
        self.sim.advance_frame()

    def positions(self) -> np.ndarray:
        return self.sim.state.x.numpy()


# -- Newton -------------------------------------------------------------------------------------------------------


class NewtonRun:
    """One of Newton's cloth solvers on the mesh, with the settings of its cloth_hanging example
    (benchmarks/newton_cloth.py)."""

    substeps = newton_cloth.SUBSTEPS

    def __init__(self, newton, solver_name: str, mesh: PolygonMesh, pinned: list[int], device: str):
        self.name = f"newton {solver_name}"
        # warpcloth's frame and gravity: y up, 9.8 m/s^2.
        builder = newton.ModelBuilder(up_axis=newton.Axis.Y, gravity=(0.0, -9.8, 0.0))
        builder.add_ground_plane()
        params = {
            "pos": wp.vec3(0.0, 0.0, 0.0),
            "rot": wp.quat_identity(),
            "scale": 1.0,
            "vel": wp.vec3(0.0, 0.0, 0.0),
            "vertices": np.asarray(mesh.points, dtype=np.float64),
            "indices": triangles_of(mesh).ravel().tolist(),
            "density": MATERIAL["density"],
            "particle_radius": 0.5 * median_edge(mesh),  # the example's: half its 0.1 m cell
            **newton_cloth.EDGE,
            **newton_cloth.CLOTH[solver_name],
        }
        start = len(builder.particle_q)
        builder.add_cloth_mesh(**params)
        for i in pinned:  # as add_cloth_grid's fix_left: inactive and massless
            builder.particle_flags[start + i] = builder.particle_flags[start + i] & ~newton.ParticleFlags.ACTIVE
            builder.particle_mass[start + i] = 0.0
        self.model, solver = newton_cloth.make_solver(newton, builder, solver_name, device)
        self.device = wp.get_device(device)
        self.frame = newton_cloth.Frames(newton, self.model, solver, device)

    def positions(self) -> np.ndarray:
        return self.frame.state.particle_q.numpy()


# -- timing -------------------------------------------------------------------------------------------------------


def time_round(run, frames: int) -> float:
    """Seconds per substep of ``frames`` frames of ``run``: the thread's CPU time on the CPU, synchronised wall
    time on CUDA."""
    clock = time.perf_counter if run.device.is_cuda else time.thread_time
    wp.synchronize_device(run.device)
    t = clock()
    for _ in range(frames):
        run.frame()
    wp.synchronize_device(run.device)
    return (clock() - t) / (frames * run.substeps)


def failed(failures: dict, name: str, what: str, error: Exception) -> None:
    failures[name] = f"{what} failed ({type(error).__name__}: {error})"
    print(f"  {name}: {failures[name]}", flush=True)


def build_runs(mesh: PolygonMesh, pinned: list[int], device: str, solvers, folder: str):
    """warpcloth's run and each Newton solver's; one that cannot be built here is reported, not raised."""
    import newton

    makers = [("warpcloth", lambda: WarpclothRun(mesh, pinned, device, folder))]
    makers += [(f"newton {s}", lambda s=s: NewtonRun(newton, s, mesh, pinned, device)) for s in solvers]
    runs, failures = [], {}
    for name, make in makers:
        t = time.perf_counter()
        try:
            runs.append(make())
        except Exception as e:  # noqa: BLE001 (a model that cannot run this mesh here is a result too)
            failed(failures, name, "build", e)
            continue
        print(f"  {name} built in {time.perf_counter() - t:.1f} s", flush=True)
    return runs, failures


def time_runs(runs, frames: int, repeats: int, failures: dict) -> dict:
    """Median seconds per substep of each run, from ``repeats`` rounds of ``frames`` frames taken in turn after a
    warm-up frame each (a run that fails or diverges is dropped with its reason)."""
    times = {run.name: [] for run in runs}
    live = []
    for run in runs:
        try:
            run.frame()  # warm-up: compiles kernels and captures warpcloth's graph
            wp.synchronize_device(run.device)
            live.append(run)
        except Exception as e:  # noqa: BLE001 (as in build_runs)
            failed(failures, run.name, "step", e)
    for _ in range(repeats):
        for run in list(live):
            try:
                times[run.name].append(time_round(run, frames))
            except Exception as e:  # noqa: BLE001 (as in build_runs)
                failed(failures, run.name, "step", e)
                live.remove(run)
    out = {}
    for run in live:
        if not np.isfinite(run.positions()).all():
            failures[run.name] = "the state diverged (non-finite positions)"
            print(f"  {run.name}: the state diverged", flush=True)
            continue
        out[run.name] = float(np.median(times[run.name]))
    return out


def rows_of(mesh_name: str, mesh: PolygonMesh, runs, per_substep: dict, failures: dict) -> list[dict]:
    """One row per model: its substeps, ms per substep and simulated seconds per wall second, with ratios against
    warpcloth's (where it ran), or the reason it did not run."""
    base = next((r for r in runs if r.name == "warpcloth" and r.name in per_substep), None)
    base_speed = None if base is None else 1.0 / (FPS * base.substeps * per_substep["warpcloth"])
    rows = []
    for run in runs:
        row = {"mesh": mesh_name, "model": run.name, "vertices": mesh.num_points, "triangles": mesh.num_faces,
               "substeps_per_frame": run.substeps, "substeps_per_sim_s": run.substeps * FPS}
        if run.name in per_substep:
            s = per_substep[run.name]
            row.update(ms_per_substep=s * 1e3, sim_s_per_wall_s=1.0 / (FPS * run.substeps * s))
            if base is not None:
                row.update(ms_per_substep_over_warpcloth=s / per_substep["warpcloth"],
                           warpcloth_sim_speed_over_this=base_speed / row["sim_s_per_wall_s"])
        else:
            row["error"] = failures.get(run.name, "not timed")
        rows.append(row)
    built = {run.name for run in runs}
    rows += [{"mesh": mesh_name, "model": name, "vertices": mesh.num_points, "triangles": mesh.num_faces,
              "error": why} for name, why in failures.items() if name not in built]
    return rows


def print_rows(rows: list[dict]) -> None:
    print("\n| mesh | model | vertices | substeps per sim s | ms/substep | sim s per wall s | ms/substep vs warpcloth "
          "| warpcloth's sim s per wall s over this |\n| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        if "error" in r:
            print(f"| {r['mesh']} | {r['model']} | {r['vertices']} | | {r['error']} | | | |")
            continue
        ratio = r.get("ms_per_substep_over_warpcloth")
        speed = r.get("warpcloth_sim_speed_over_this")
        print(f"| {r['mesh']} | {r['model']} | {r['vertices']} | {r['substeps_per_sim_s']:.0f} | "
              f"{r['ms_per_substep']:.4f} | {r['sim_s_per_wall_s']:.4g} | "
              f"{'' if ratio is None else f'{ratio:.3g}'} | {'' if speed is None else f'{speed:.3g}'} |", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0", help="Warp device, e.g. cuda:0 or cpu (default cuda:0)")
    parser.add_argument("--points", type=int, default=None,
                        help="grid vertices along each side (default 1024 on CUDA, 64 on the CPU)")
    parser.add_argument("--frames", type=int, default=None, help="frames per timed round (default 10 CUDA, 2 CPU)")
    parser.add_argument("--repeats", type=int, default=3, help="timed rounds per model, taken in turn (default 3)")
    parser.add_argument("--meshes", default=",".join(MESHES), help=f"meshes to time among {', '.join(MESHES)}")
    parser.add_argument("--solvers", default=",".join(SOLVERS), help=f"Newton solvers among {', '.join(SOLVERS)}")
    parser.add_argument("--json", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    meshes = [m for m in args.meshes.split(",") if m]
    solvers = [s for s in args.solvers.split(",") if s]
    for value, known, what in ((meshes, MESHES, "--meshes"), (solvers, SOLVERS, "--solvers")):
        unknown = sorted(set(value) - set(known))
        if unknown:
            parser.error(f"{what}: unknown {', '.join(unknown)} (known: {', '.join(known)})")
    if args.repeats < 1 or (args.frames is not None and args.frames < 1):
        parser.error("--frames and --repeats must be at least 1")
    try:
        import newton
    except ImportError as e:
        print(f"newton is not importable ({e}): no comparison to run (pip install newton)")
        return 0
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device)
    cuda = device.is_cuda
    points = args.points or (1024 if cuda else 64)
    frames = args.frames or (10 if cuda else 2)
    machine = gpu_name() if cuda else f"{cpu_name()} ({platform.machine()})"
    print(f"device: {machine} ({device.alias}), warp {wp.__version__}, newton {newton.__version__}, "
          f"commit {commit()}, float32", flush=True)
    if not cuda:
        print(f"load average: {', '.join(f'{v:.2f}' for v in os.getloadavg())}", flush=True)
    results = {"device": str(device.alias), "machine": machine, "cpu": cpu_name(), "warp": wp.__version__,
               "newton": newton.__version__, "commit": commit(), "frames": frames, "repeats": args.repeats,
               "fps": FPS, "rows": []}
    for mesh_name in meshes:
        mesh, pinned = grid_mesh(points) if mesh_name == "grid" else tablecloth_mesh()
        print(f"\n{mesh_name}: {mesh.num_points} vertices, {mesh.num_faces} triangles, {len(pinned)} fixed", flush=True)
        with tempfile.TemporaryDirectory() as folder:
            runs, failures = build_runs(mesh, pinned, device.alias, solvers, folder)
            per_substep = time_runs(runs, frames, args.repeats, failures)
        rows = rows_of(mesh_name, mesh, runs, per_substep, failures)
        print_rows(rows)
        results["rows"] += rows
        del runs
        if args.json:  # after each mesh: a run stopped later keeps what it measured
            with open(args.json, "w") as f:
                json.dump(results, f, indent=2)
    if not cuda:
        print(f"\nload average: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
