"""The mesh cloth's step against the grid's, at the same number of masses, in one run.

Run from the repository root: ``python -m benchmarks.mesh_speed [--frames 30] [--cuda-points 1024] [--skip-cuda]
[--examples]``.

Each case is a grid scene stepped twice: by the grid path (the stencil's passes) and by the mesh path on
``cloth_mesh_from_grid(build_grid(scene))`` (the same springs, masses and pins as a general mesh: a gather over each
vertex's springs, kernels/mesh_step.py), both through :class:`warpcloth.Simulator` replaying captured frames
(float32). The ratio is mesh over grid; the targets are at most 1.5 on the CPU at 50 x 50 and at most 2 on CUDA at
1024 x 1024.

- CPU: the five shipped scenes at 50 x 50, with their self-collision and without it. Times are CPU time of the
  simulating thread (``time.thread_time``: Warp's CPU kernels run in the calling thread), so that other processes
  on a shared machine do not count; each frame is timed on its own, the grid's and the mesh's in turn, and the
  medians reported.
- ``--examples``: the shipped mesh examples (scenes/examples/, a mesh cloth on mesh colliders) on the CPU, each
  pass of the step timed alone (thread CPU time of the pass captured as a graph of its own, replayed in the step's
  order on the simulated state; medians over frames), and the whole step as the benchmark times it.
- CUDA (where present, unless ``--skip-cuda``): the flat cloth of benchmarks/gpu_speed.py (the plane scene, ks scaled to keep the substep
  stable, benchmarks/common.py) at ``--cuda-points`` squared, without and with self-collision; wall time of
  whole frames after a warm-up frame, synchronised.
"""

from __future__ import annotations

import argparse
import platform
import time
from importlib.resources import files

import numpy as np
import warp as wp

from warpcloth import Simulator, load_scene
from warpcloth.cloth_mesh import cloth_mesh_from_grid
from warpcloth.model import build_grid

from .common import commit, cpu_name, gpu_name, grid_scene, shipped_scene
from .gpu_speed import time_simulator

SCENES = ("pinned2", "pinned4", "plane", "selfCollision", "sphere")
EXAMPLES = ("skirt", "tablecloth", "torus_drape")
CPU_TARGET, CUDA_TARGET = 1.5, 2.0


def cpu_pair(scene, frames: int) -> tuple[float, float]:
    """(grid, mesh) ms per substep on the CPU: the median thread CPU time of a frame, the two simulators' frames
    taken in turn after a warm-up frame each, so that a change in the machine's load meets both alike."""
    sims = simulators(scene, "cpu")
    steps = scene.simulation.simulation_steps
    times = np.empty((frames, 2))
    for sim in sims:
        sim.advance_frame()
    for k in range(frames):
        for j, sim in enumerate(sims):
            t0 = time.thread_time()
            sim.advance_frame()
            times[k, j] = (time.thread_time() - t0) * 1e3 / steps
    check_finite(sims)
    return tuple(float(t) for t in np.median(times, axis=0))


def cuda_pair(scene, frames: int) -> tuple[float, float, float]:
    """(grid, mesh) ms per substep on CUDA: wall time of whole frames (benchmarks/gpu_speed.py); and how far apart
    the two ended, scene units (float32: the grid's fast-math springs round otherwise)."""
    sims = simulators(scene, "cuda:0")
    times = [1e3 * time_simulator(sim, frames) for sim in sims]
    check_finite(sims)
    return times[0], times[1], float(np.abs(sims[0].positions - sims[1].positions).max())


def frame_time(sim: Simulator, frames: int) -> float:
    """ms per substep of ``sim``'s captured frames: the median thread CPU time of a frame, after a warm-up frame."""
    sim.advance_frame()
    times = []
    for _ in range(frames):
        t0 = time.thread_time()
        sim.advance_frame()
        times.append((time.thread_time() - t0) * 1e3 / sim.scene.simulation.simulation_steps)
    return float(np.median(times))


def pass_times(sim: Simulator, frames: int) -> list[tuple[str, float]]:
    """``(stages, ms per substep)`` of each pass of ``sim``'s step on the CPU: each pass captured as a graph of its
    own and the graphs replayed in the step's order, a frame's substeps at a time, from ``sim``'s state on; the
    thread CPU time of each pass summed over a frame, medians over ``frames`` frames."""
    solver, state = sim.solver, sim.state
    chain = [state, *solver.new_intermediates(), state]
    graphs = []
    for k in range(len(solver.passes)):
        with wp.ScopedCapture(device=sim.device) as capture:
            solver.run_pass(k, sim.material, state, chain[k], chain[k + 1])
        graphs.append(capture.graph)
    steps = sim.scene.simulation.simulation_steps
    times = np.zeros((frames, len(graphs)))
    for f in range(frames):
        for _ in range(steps):
            for k, graph in enumerate(graphs):
                t0 = time.thread_time()
                wp.capture_launch(graph)
                times[f, k] += time.thread_time() - t0
    check_finite([sim])
    medians = np.median(times, axis=0) * 1e3 / steps
    return [("+".join(p.stages), float(t)) for p, t in zip(solver.passes, medians, strict=True)]


def print_examples(frames: int) -> None:
    """The mesh examples' step on the CPU, pass by pass (:func:`pass_times`), after ``frames`` frames of it."""
    print("\n| CPU, example | pass | ms/substep | share |\n| --- | --- | --- | --- |")
    for name in EXAMPLES:
        scene = load_scene(files("warpcloth.scenes").joinpath("examples", f"{name}.json"))
        sim = Simulator(scene, device="cpu", graph=True)
        step = frame_time(sim, frames)  # also brings the cloth into its contacts before the passes are timed
        passes = pass_times(sim, frames)
        total = sum(t for _, t in passes)
        for stages, t in passes:
            print(f"| {name} | {stages} | {t:.4f} | {100.0 * t / total:.0f}% |")
        print(f"| {name} | all passes (the whole step: {step:.4f}) | {total:.4f} | 100% |")


def simulators(scene, device: str) -> list[Simulator]:
    """The grid's simulator of ``scene`` and the mesh's, of the same grid as a mesh."""
    return [Simulator(scene, device=device, graph=True),
            Simulator(scene, device=device, graph=True, mesh=cloth_mesh_from_grid(build_grid(scene)))]


def check_finite(sims) -> None:
    for sim in sims:
        if not np.isfinite(sim.state.x.numpy()).all():
            raise RuntimeError(f"{sim.scene.source}: the benchmark state diverged")


def print_row(label: str, grid: float, mesh: float, target: float) -> None:
    ratio = mesh / grid
    verdict = "within" if ratio <= target else "beyond"
    print(f"| {label} | {grid:.4f} | {mesh:.4f} | {ratio:.2f} ({verdict} {target}) |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="timed frames per CPU case (default 30)")
    parser.add_argument("--cuda-points", type=int, default=1024, help="CUDA cloth points along each side")
    parser.add_argument("--skip-cpu", action="store_true", help="time CUDA alone")
    parser.add_argument("--skip-cuda", action="store_true", help="time the CPU alone")
    parser.add_argument("--examples", action="store_true",
                        help="also time the mesh examples' step on the CPU, pass by pass")
    args = parser.parse_args(argv)
    if args.skip_cpu and args.skip_cuda:
        parser.error("--skip-cpu and --skip-cuda leave nothing to time")
    wp.init()
    if not args.skip_cpu:
        print(f"CPU: {cpu_name()} ({platform.machine()}), warp {wp.__version__}, float32, graph replay, "
              f"commit {commit()}")
        print("\n| CPU, 50 x 50 | grid (ms/substep) | mesh (ms/substep) | mesh / grid |\n| --- | --- | --- | --- |")
        for self_collision in (False, True):
            for name in SCENES:
                scene = shipped_scene(name).with_simulation(self_collision=self_collision)
                label = f"{name}, {'with' if self_collision else 'no'} self-collision"
                print_row(label, *cpu_pair(scene, args.frames), CPU_TARGET)
        if args.examples:
            print_examples(max(3, args.frames // 6))
    if args.skip_cuda:
        return 0
    if wp.get_cuda_device_count() == 0:
        print("\nno CUDA device: CUDA rows skipped")
        return 0
    n = args.cuda_points
    print(f"\nGPU: {gpu_name()}, float32, CUDA graphs")
    print(f"\n| CUDA, {n} x {n} | grid (ms/substep) | mesh (ms/substep) | mesh / grid |\n| --- | --- | --- | --- |")
    frames = max(2, min(60, int(3e7 / (n * n * 30))))
    apart = []
    for self_collision in (False, True):
        scene = grid_scene(shipped_scene("plane"), n, self_collision)
        grid, mesh, distance = cuda_pair(scene, frames)
        label = f"flat cloth, {'with' if self_collision else 'no'} self-collision"
        print_row(label, grid, mesh, CUDA_TARGET)
        apart.append(f"{label}: {distance:.2e}")
    print(f"\ngrid and mesh apart after {frames + 1} frames (scene units): " + "; ".join(apart))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
