"""Forward step speed on the CPU device: ms per step for each shipped scene and larger grids, and what each stage costs.

Run from the repository root: ``python -m benchmarks.cpu_speed [--frames 90] [--precision float32] [--sizes 100 200]``.

Each case simulates ``--frames`` frames from the scene's initial state (what ``warpcloth simulate`` does; 90 frames
= 1 s) through :class:`warpcloth.Simulator`, launching the stages one by one (``graph=False``, the CPU default) and
replaying a captured graph (``graph=True``); each simulator first runs one frame that is not timed (compiling or
loading the kernels, capturing the graph), then the frames that are.
Times are CPU time of the simulating thread (``time.thread_time``; Warp's CPU kernels run in the calling thread),
so that other processes on a shared machine do not count; every frame is timed on its own and the median
reported. Next to them, the tests' NumPy oracle (tests/oracle.py: float64, brute-force self-collision) is timed
over a few steps (process CPU time, so that its BLAS threads count). Two baselines are timed the same way in the
same run: a single-threaded C++ CS184 solution compiled here (benchmarks/cs184_cpp: the homework's data structures
and algorithm, ``g++ -O2``; NaN without a compiler), and :class:`warpcloth.cs184.CS184Reference`, CS184's
sequential in-place step as one single-threaded Warp kernel. The figures quoted for a single-threaded C++ CS184
solution (``CPP_MS_PER_STEP``, docs/benchmarks.md) are printed beside them.

The per-stage table times each stage while stepping without a graph (CPU launches run synchronously), so it
includes each stage's share of the Python launch overhead that graph replay removes. The
larger grids are the shipped pinned2 cloth with more points (``benchmarks/common.py``: ks scaled to keep the
substep stable, thickness kept in proportion to the spacing).
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import os
import platform
import time
from pathlib import Path

import numpy as np
import warp as wp

from warpcloth import Simulator
from warpcloth.cs184 import CS184Reference

from .common import cpu_name, grid_scene, shipped_scene
from .cs184_cpp import time_baseline

SCENES = ("pinned2", "pinned4", "plane", "selfCollision", "sphere")
CPP_MS_PER_STEP = (0.51, 0.66)  # quoted for a single-threaded C++ CS184 solution on the five 50 x 50 scenes
TARGET_SPEEDUP = 3.0


def frame_ms(sim, frames: int) -> np.ndarray:
    """Thread CPU time of each of ``frames`` frames, ms per step."""
    steps = sim.scene.simulation.simulation_steps
    out = np.empty(frames)
    for k in range(frames):
        t0 = time.thread_time()
        sim.advance_frame()
        out[k] = (time.thread_time() - t0) * 1e3 / steps
    return out


@functools.cache
def _oracle():
    # The NumPy oracle of the tests (tests/oracle.py), loaded by path: tests/ is not a package.
    spec = importlib.util.spec_from_file_location("_oracle", Path(__file__).resolve().parent.parent / "tests" / "oracle.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def oracle_ms(scene, steps: int) -> float:
    """ms per step of the NumPy oracle (float64, brute-force self-collision), process CPU time (its BLAS threads
    count), over ``steps`` steps after one untimed step."""
    oracle = _oracle()
    x = oracle.grid_positions(scene)
    springs = oracle.build_springs(scene, x)
    x, x_last = oracle.step(scene, x, x.copy(), springs)
    t0 = time.process_time()
    for _ in range(steps):
        x, x_last = oracle.step(scene, x, x_last, springs)
    return (time.process_time() - t0) * 1e3 / steps


def warmed(make, scene):
    """A simulator after one untimed frame (kernels compiled or loaded, graph captured)."""
    sim = make(scene)
    sim.advance_frame()
    return sim


def stage_ms(scene, precision: str, frames: int) -> tuple[dict[str, float], int | None]:
    """Median over frames of each stage's thread CPU time per step, stepping without a graph; and list rebuilds."""
    sim = warmed(lambda s: Simulator(s, device="cpu", precision=precision, graph=False), scene)
    solver, mat = sim.solver, sim.material
    names = ["+".join(p.stages) for p in solver.passes]  # "self_collision+plane" where it resolves the colliders
    steps = scene.simulation.simulation_steps
    per_frame = {name: np.zeros(frames) for name in names}
    state, scratch = sim.state, solver.new_intermediates()
    for f in range(frames):
        for _ in range(steps):
            chain = [state, *scratch, state]
            for k, name in enumerate(names):
                t0 = time.thread_time()
                solver.run_pass(k, mat, state, chain[k], chain[k + 1])
                per_frame[name][f] += time.thread_time() - t0
    # The neighbour-list stage counts its builds.
    rebuilds = getattr(solver.self_collision, "rebuilds", None)
    return {name: float(np.median(t)) * 1e3 / steps for name, t in per_frame.items()}, rebuilds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=90, help="frames per case (50 x 50; fewer on larger grids)")
    parser.add_argument("--precision", default="float32", choices=["float32", "float64"])
    parser.add_argument("--sizes", type=int, nargs="*", default=[100, 200], help="larger n x n grids to time")
    parser.add_argument("--scenes", nargs="*", default=list(SCENES), help="shipped scenes to time")
    args = parser.parse_args()

    wp.config.log_level = wp.LOG_WARNING  # no module-load lines between the rows
    wp.init()
    print(f"machine: {cpu_name()}, {os.cpu_count()} logical CPUs (Warp CPU kernels run on one thread)")
    print(f"warp {wp.__version__}, numpy {np.__version__}, python {platform.python_version()}, {args.precision}")
    print(f"quoted single-threaded C++ CS184: {CPP_MS_PER_STEP[0]}-{CPP_MS_PER_STEP[1]} ms/step at 50x50; "
          f"{TARGET_SPEEDUP:g}x faster = {CPP_MS_PER_STEP[0] / TARGET_SPEEDUP:.3f}-"
          f"{CPP_MS_PER_STEP[1] / TARGET_SPEEDUP:.3f} ms/step")
    print("ms/step: median over frames of a frame's thread CPU time / substeps; CS184 ref: the single-threaded "
          "sequential kernel (float64) in this run")
    print()

    cases = [(name, shipped_scene(name), args.frames) for name in args.scenes]
    base = shipped_scene("pinned2")
    for n in args.sizes:
        cases.append((f"pinned2 {n}x{n}", grid_scene(base, n, self_collision=True),
                      max(3, args.frames * 2500 // (n * n))))

    header = (f"{'scene':<16} {'points':>6} {'frames':>6} {'NumPy':>8} {'C++':>7} {'CS184 ref':>9} {'no graph':>9} "
              f"{'graph':>9} {'x NumPy':>7} {'x C++':>6} {'x ref':>6} {'x 0.51':>6}  stages, ms/step (no graph); "
              f"list rebuilds")
    print(header)
    for name, scene, frames in cases:
        numpy_ms = oracle_ms(scene, max(1, 25000 // scene.cloth.num_points))
        cpp_ms = time_baseline(scene, frames)  # NaN without a C++ compiler
        ref = float(np.median(frame_ms(warmed(CS184Reference, scene), frames)))
        no_graph = float(np.median(frame_ms(
            warmed(lambda s: Simulator(s, device="cpu", precision=args.precision, graph=False), scene), frames)))
        graph = float(np.median(frame_ms(
            warmed(lambda s: Simulator(s, device="cpu", precision=args.precision, graph=True), scene), frames)))
        stages, rebuilds = stage_ms(scene, args.precision, frames)
        best = min(no_graph, graph)
        quoted = f"{CPP_MS_PER_STEP[0] / best:5.1f}x" if scene.cloth.num_points == 2500 else f"{'':>6}"
        per_stage = "  ".join(f"{k} {v:.3f}" for k, v in stages.items())
        steps = frames * scene.simulation.simulation_steps
        rb = f"; {rebuilds} in {steps} steps" if rebuilds is not None else ""
        print(f"{name:<16} {scene.cloth.num_points:>6} {frames:>6} {numpy_ms:>8.2f} {cpp_ms:>7.3f} {ref:>9.3f} "
              f"{no_graph:>9.3f} {graph:>9.3f} {numpy_ms / best:6.0f}x {cpp_ms / best:5.1f}x {ref / best:5.1f}x "
              f"{quoted}  {per_stage}{rb}", flush=True)
    print()
    print("NumPy: the tests' NumPy oracle (tests/oracle.py), process CPU time; x NumPy: NumPy / the faster of ours.")
    print("x C++: the C++ CS184 baseline timed in this run (benchmarks/cs184_cpp) / the faster of ours; x ref: CS184 "
          "ref / the faster of ours; x 0.51: the fastest quoted single-threaded C++ figure / the faster of ours.")


if __name__ == "__main__":
    main()
