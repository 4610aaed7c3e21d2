"""The two forms of Provot's constraint (and of self-collision), ``"provot": "mean"`` (the default) and
``"sequential"`` (CS184's in-place loops), measured against each other and against CS184's own step.

Run from the repository root, one part at a time:

``python -m benchmarks.provot_modes speed [--frames 90] [--precision float32]``
    CPU cost of a step in each mode on the five shipped scenes. Each scene runs as two
    :class:`warpcloth.Simulator`\\ s, the default mode (the baseline) and the sequential one, both replaying a captured
    graph per frame (the default), after one untimed frame. Their frames alternate, so that a change in the
    machine's load falls on both; each frame's thread CPU time (``time.thread_time``: Warp's CPU kernels run in
    the calling thread) is divided by its substeps, and the median over frames is reported with the ratio
    sequential / mean. The per-stage columns time each stage launched on its own, without a graph
    (``benchmarks/cpu_speed.py``'s ``stage_ms``).

``python -m benchmarks.provot_modes agreement [--frames 60]``
    float64 positions of each mode against :class:`warpcloth.cs184.CS184Reference` (max and RMS over the masses,
    the largest over the frames), beside two yardsticks: the reference against itself started from positions moved
    by 1e-14 (random, free masses), which is how far rounding alone carries, and the C++ CS184 baseline
    (benchmarks/cs184_cpp) against the reference. Then on pinned2 and pinned4: the springs' largest stretch after a
    step over the first second, and the resting shape after 3 s, in both modes and CS184's.

``python -m benchmarks.provot_modes gradients [--frames 30] [--points 16]``
    The tape's gradient of ``loss_and_grad`` in the sequential mode against central differences, float64, on
    pinned2 and pinned4 with ``--points`` x ``--points`` masses at the shipped spacing (tests/cases.py's small
    scenes) against a target made by CS184's own step with ks 4000 and damping 0.3, for steps of 1e-4 to 1e-7 of
    each parameter; with the count of Provot's corrections over the horizon.

``python -m benchmarks.provot_modes fits [--frames 60] [--precision float32]``
    ``fit`` of ks and damping, in each mode, to motion made by CS184's own step (``CS184Reference``, float64) with
    ks 3000 and damping 0.3 (the scenes ship 5000 and 0.2), on the 50 x 50 pinned2 and pinned4, from the scenes'
    values; and once to a target made by the C++ CS184 baseline (frames 1 to 20 of pinned2, a run per frame).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import warp as wp

from warpcloth import Simulator
from warpcloth.cs184 import CS184Reference
from warpcloth.diff import fit, scene_with
from warpcloth.model import build_grid

from .common import commit, cpu_name, shipped_scene
from .cpu_speed import stage_ms

SCENES = ("pinned2", "pinned4", "plane", "selfCollision", "sphere")
MODES = ("mean", "sequential")
TARGET_RATIO = 1.5  # the sequential step may cost at most this many default steps
TRUTH = {"ks": 3000.0, "damping": 0.3}  # the fits' target material (the scenes ship 5000 and 0.2)
NUDGE = 1e-14  # the yardstick's change of the reference's start, scene units


def header(precision: str) -> None:
    print(f"machine: {cpu_name()}, {os.cpu_count()} logical CPUs (Warp CPU kernels run on one thread)")
    print(f"warp {wp.__version__}, numpy {np.__version__}, python {platform.python_version()}, {precision}, "
          f"commit {commit()}, {time.strftime('%Y-%m-%d')}")
    print()


def load_average() -> str:
    """The machine's load averages over 1, 5 and 15 minutes: others' work on a shared machine moves the timings."""
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def timed_frame(sim) -> float:
    """ms per step of one frame (thread CPU time)."""
    t0 = time.thread_time()
    sim.advance_frame()
    return (time.thread_time() - t0) * 1e3 / sim.scene.simulation.simulation_steps


def speed(args) -> None:
    print(f"{args.frames} frames, graph replay; ms/step: median over frames of a frame's thread CPU time / substeps, "
          "the two modes' frames alternating")
    print(f"load average at the start: {load_average()}")
    print()
    print(f"{'scene':<14} {'mean':>7} {'sequential':>10} {'ratio':>6}  stages, ms/step (launched one by one): "
          "mean | sequential")
    ratios = []
    for name in args.scenes:
        scene = shipped_scene(name)
        sims = {mode: Simulator(scene.with_simulation(provot=mode), precision=args.precision) for mode in MODES}
        for sim in sims.values():
            sim.advance_frame()  # compile or load the kernels, capture the graph
        times = {mode: np.empty(args.frames) for mode in sims}
        for f in range(args.frames):
            for mode, sim in sims.items():
                times[mode][f] = timed_frame(sim)
        mean, sequential = (float(np.median(times[m])) for m in MODES)
        ratios.append(sequential / mean)
        stages = {mode: stage_ms(sim.scene, args.precision, args.frames)[0] for mode, sim in sims.items()}
        columns = " | ".join("  ".join(f"{k} {v:.3f}" for k, v in stages[m].items()) for m in MODES)
        print(f"{name:<14} {mean:>7.3f} {sequential:>10.3f} {sequential / mean:>5.2f}x  {columns}", flush=True)
    print()
    print(f"ratio sequential / mean: {min(ratios):.2f}-{max(ratios):.2f}x (target at most {TARGET_RATIO}x)")
    print(f"load average at the end: {load_average()}")


def distances(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Largest over the frames of the max and of the RMS over the masses of ``|a - b|``."""
    d = np.linalg.norm(a - b, axis=-1)
    return float(d.max()), float(np.sqrt((d**2).mean(axis=-1)).max())


def nudged_reference(scene, frames: int) -> np.ndarray:
    ref = CS184Reference(scene)
    x = ref.position.numpy()
    free = ~build_grid(scene).pinned
    x[free] += np.random.default_rng(0).normal(scale=NUDGE, size=x[free].shape)
    ref.position.assign(x)
    ref.last_position.assign(x)
    return ref.rollout(frames)


def cpp_final(scene, frames: int) -> np.ndarray | None:
    from . import cs184_cpp

    if cs184_cpp.compile_baseline() is None:
        return None
    return cs184_cpp.run_baseline(scene, frames, warmup=0, dump=True, warpcloth_start=True).positions


def stretch_and_rest(scene, frames: int) -> dict[str, tuple[float, np.ndarray]]:
    """Each mode's and CS184's largest spring stretch after a frame over ``frames`` frames, and final positions."""
    a, b, _, rest = build_grid(scene).spring_list()
    runs = {"CS184": CS184Reference(scene).rollout(frames)}
    for mode in MODES:
        runs[mode] = Simulator(scene.with_simulation(provot=mode), precision="float64").rollout(frames)
    return {k: (float((np.linalg.norm(x[:, a] - x[:, b], axis=-1) / rest).max()), x[-1]) for k, x in runs.items()}


def agreement(args) -> None:
    print(f"float64, {args.frames} frames; distances in scene units (m), the largest over the frames of the max and "
          "the RMS over the masses")
    print()
    print(f"{'scene':<14} {'sequential max':>14} {'rms':>9} {'mean max':>9} {'rms':>9}  {'yardstick max':>13} "
          f"{'rms':>9}  last frame: {'sequential max':>14} {'C++ max':>9} {'rms':>9}")
    for name in args.scenes:
        scene = shipped_scene(name)
        ref = CS184Reference(scene).rollout(args.frames)
        seq = Simulator(scene.with_simulation(provot="sequential"), precision="float64").rollout(args.frames)
        mean = Simulator(scene, precision="float64").rollout(args.frames)
        nudged = nudged_reference(scene, args.frames)
        cpp = cpp_final(scene, args.frames)
        cpp_d = distances(cpp, ref[-1]) if cpp is not None else (float("nan"),) * 2
        print(f"{name:<14} {distances(seq, ref)[0]:>14.2e} {distances(seq, ref)[1]:>9.2e} "
              f"{distances(mean, ref)[0]:>9.2e} {distances(mean, ref)[1]:>9.2e}  {distances(nudged, ref)[0]:>13.2e} "
              f"{distances(nudged, ref)[1]:>9.2e}              {distances(seq[-1], ref[-1])[0]:>14.2e} "
              f"{cpp_d[0]:>9.2e} {cpp_d[1]:>9.2e}", flush=True)
    print()
    print("yardstick: the reference from a start moved by 1e-14 against the reference; C++: benchmarks/cs184_cpp's "
          "final state (from warpcloth's start) against the reference's")
    print()
    print("stretch reached (largest spring length / rest after a frame, first 90 frames) and resting shape after "
          "270 frames (RMS and max distance to CS184's, lowest point):")
    for name in ("pinned2", "pinned4"):
        scene = shipped_scene(name)
        stretch = stretch_and_rest(scene, 90)
        rest = stretch_and_rest(scene, 270)
        for k in ("CS184", *MODES):
            d = np.linalg.norm(rest[k][1] - rest["CS184"][1], axis=1)
            print(f"  {name:<8} {k:<10} stretch {stretch[k][0]:.4f}  at rest: RMS {np.sqrt((d**2).mean()):.2e} max "
                  f"{d.max():.2e}  lowest y {rest[k][1][:, 1].min():.4f}", flush=True)


def small_scene(name: str, points: int):
    """A shipped pinned scene on ``points`` x ``points`` masses with the shipped spacing, its two or four corners
    pinned (as tests/cases.py's ``small``)."""
    size = (points - 1) / 49.0
    last = points - 1
    pins = {"pinned2": [[0, 0], [last, 0]], "pinned4": [[0, 0], [last, 0], [0, last], [last, last]]}[name]
    return shipped_scene(name).with_cloth(num_width_points=points, num_height_points=points, width=size,
                                          height=size, pinned=pins)


def provot_corrections(scene, frames: int) -> int:
    """Springs over 110% at the Provot stage's input, summed over the substeps of ``frames`` frames."""
    from warpcloth.solver import Solver

    solver = Solver(scene, precision="float64")
    mat, state, between = solver.material(), solver.initial_state(), solver.new_intermediates()
    a, b, _, rest = build_grid(scene).spring_list()
    total = 0
    for _ in range(frames * scene.simulation.simulation_steps):
        solver.step(mat, state, state, between)
        x = between[-1].x.numpy()
        total += int((np.linalg.norm(x[a] - x[b], axis=1) > 1.1 * rest).sum())
    return total


def gradients(args) -> None:
    from warpcloth.diff import Objective, finite_difference_check

    steps = (1e-4, 1e-5, 1e-6, 1e-7)
    print(f"float64, {args.points} x {args.points}, {args.frames} frames, target by CS184's own step with ks 4000 / "
          "damping 0.3; relative error |tape - fd| / max(|tape|, |fd|) of central differences of relative step:")
    print()
    print(f"{'scene':<9} {'corrections':>11} {'parameter':<9} {'tape':>13}  " + "  ".join(f"{h:>8.0e}" for h in steps))
    for name in ("pinned2", "pinned4"):
        scene = small_scene(name, args.points).with_simulation(provot="sequential")
        target = CS184Reference(scene_with(scene, {"ks": 4000.0, "damping": 0.3})).rollout(args.frames)
        objective = Objective(scene, target, ["ks", "damping"], frames=args.frames, precision="float64")
        checks = finite_difference_check(objective, rel_steps=steps)
        corrections = provot_corrections(scene, args.frames)
        for p in ("ks", "damping"):
            rows = [c for c in checks if c.name == p]
            print(f"{name:<9} {corrections:>11} {p:<9} {rows[0].tape:>13.6e}  "
                  + "  ".join(f"{c.rel_error:>8.1e}" for c in rows), flush=True)


def fits(args) -> None:
    print(f"{args.precision}, 50 x 50, {args.frames} target frames, target ks {TRUTH['ks']:g} / damping "
          f"{TRUTH['damping']:g} by CS184's own step, fit from the scene's ks 5000 / damping 0.2")
    print()
    for name in ("pinned2", "pinned4"):
        scene = shipped_scene(name)
        target = CS184Reference(scene_with(scene, TRUTH)).rollout(args.frames)
        for mode in MODES:
            report(f"{name} {mode}", fit(scene.with_simulation(provot=mode), target, list(TRUTH), frames=args.frames,
                                         precision=args.precision))
    from . import cs184_cpp

    if cs184_cpp.compile_baseline() is None:
        print("no C++ compiler: the fit to the C++ CS184 baseline's motion is left out")
        return
    scene = shipped_scene("pinned2")
    frames = min(args.frames, 20)
    truth_scene = scene_with(scene, TRUTH)
    target = {k: cs184_cpp.run_baseline(truth_scene, k, warmup=0, dump=True, warpcloth_start=True).positions
              for k in range(1, frames + 1)}
    report(f"pinned2 sequential, C++ target (frames 1-{frames})",
           fit(scene.with_simulation(provot="sequential"), target, list(TRUTH), frames=frames, precision=args.precision))


def report(label: str, result) -> None:
    errors = "  ".join(f"{k} {result.params[k]:.6g} ({result.params[k] / v - 1.0:+.2e})" for k, v in TRUTH.items())
    print(f"{label:<44} {errors}  {result.wall_time:6.1f} s  {result.evaluations} rollouts  [{result.stop_reason}]",
          flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("part", choices=["speed", "agreement", "gradients", "fits"])
    parser.add_argument("--frames", type=int, default=None,
                        help="frames (speed: 90, agreement: 60, gradients: 30, fits: 60)")
    parser.add_argument("--points", type=int, default=16, help="gradients: masses along each side")
    parser.add_argument("--precision", default="float32", choices=["float32", "float64"],
                        help="speed and fits (agreement runs float64)")
    parser.add_argument("--scenes", nargs="*", default=list(SCENES), help="shipped scenes (speed, agreement)")
    args = parser.parse_args()
    args.frames = args.frames or {"speed": 90, "agreement": 60, "gradients": 30, "fits": 60}[args.part]
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    header("float64" if args.part in ("agreement", "gradients") else args.precision)
    {"speed": speed, "agreement": agreement, "gradients": gradients, "fits": fits}[args.part](args)


if __name__ == "__main__":
    main()
