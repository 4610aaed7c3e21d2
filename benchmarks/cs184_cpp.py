"""The single-threaded C++ CS184 baseline, compiled and timed on this machine (``benchmarks/cs184_cpp/cs184_step.cpp``).

The speed target is stated against a single-threaded C++ CS184 ClothSim solution. Instead of quoting figures
measured elsewhere, this module builds one: ``cs184_step.cpp`` reimplements the homework's ``Cloth::simulate`` step
with the skeleton's data structures (``Vector3D`` of doubles, vectors of point masses and springs, an
``unordered_map`` spatial hash rebuilt every step) and nothing faster than a student solution has. It is compiled
with ``g++ -O2 -std=c++17`` (no ``-march``) into a cache folder under the system temp folder, keyed by the hash of
the source and the flags, so a benchmark compiles it once.

A scene is parsed here (warpcloth's own loader) and passed to the program as a small "key value" text file, so the
C++ needs no JSON library. The program runs one untimed frame, then times each of ``frames`` frames on its own
(thread CPU time, ``CLOCK_THREAD_CPUTIME_ID``, so other processes on a shared machine do not count) and reports ms
per step as the median over frames, as ``benchmarks/cpu_speed.py``'s ``frame_ms`` does for warpcloth.

``python -m benchmarks.cs184_cpp [--frames 90] [--repeats 2] [--compare]`` prints the baseline per shipped scene;
``--compare`` also prints how far its final state is from :class:`warpcloth.cs184.CS184Reference` (float64).
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from warpcloth.model import grid_positions
from warpcloth.scene import Scene

SOURCE = Path(__file__).resolve().parent / "cs184_cpp" / "cs184_step.cpp"
COMPILER = "g++"
FLAGS = ("-O2", "-std=c++17")
SCENES = ("pinned2", "pinned4", "plane", "selfCollision", "sphere")


@dataclass(frozen=True)
class BaselineRun:
    """What one run of the C++ program reports.

    Attributes:
        ms_median, ms_mean, ms_min, ms_max: over the timed frames, of a frame's thread CPU time / substeps, ms.
        mean_position: (3,) scene units: mean position of the final state.
        lowest_y: scene units: lowest y of the final state.
        positions: (N, 3) float64 final positions, when asked for.
    """

    ms_median: float
    ms_mean: float
    ms_min: float
    ms_max: float
    mean_position: np.ndarray
    lowest_y: float
    positions: np.ndarray | None = None


def compile_baseline() -> Path | None:
    """The compiled baseline program (compiled now unless cached), or None with a printed reason."""
    return _compiled()


@functools.cache
def _compiled() -> Path | None:
    compiler = shutil.which(COMPILER)
    if compiler is None:
        print(f"C++ CS184 baseline: no {COMPILER} on PATH, not timed")
        return None
    source = SOURCE.read_bytes()
    key = hashlib.sha256(source + " ".join(FLAGS).encode()).hexdigest()[:16]
    cache = Path(tempfile.gettempdir()) / "warpcloth-cs184-cpp"
    cache.mkdir(exist_ok=True)
    exe = cache / f"cs184_step-{key}"
    if exe.exists():
        return exe
    # Compiled under a private name and renamed, so that concurrent benchmarks never run a half-written file.
    partial = cache / f"cs184_step-{key}.{os.getpid()}.tmp"
    done = subprocess.run([compiler, *FLAGS, "-o", str(partial), str(SOURCE)], capture_output=True, text=True)
    if done.returncode != 0:
        print(f"C++ CS184 baseline: {COMPILER} failed, not timed:\n{done.stderr}")
        partial.unlink(missing_ok=True)
        return None
    os.replace(partial, exe)
    return exe


def scene_parameters(scene: Scene) -> str:
    """The scene as the program's "key value" lines."""
    c, s = scene.cloth, scene.simulation
    # The program takes CS184's damping in percent per step; "per_second" scenes pass their per-step equivalent.
    damping = c.damping if s.damping_mode == "per_step" else s.step_damping(c.damping) * 100.0
    lines = [
        f"width {c.width!r}", f"height {c.height!r}",
        f"num_width_points {c.num_width_points}", f"num_height_points {c.num_height_points}",
        f"thickness {c.thickness!r}", f"orientation {c.orientation}",
        f"enable_structural {int(c.enable_structural)}", f"enable_shearing {int(c.enable_shearing)}",
        f"enable_bending {int(c.enable_bending)}",
        f"damping {damping!r}", f"density {c.density!r}", f"ks {c.ks!r}",
        "pinned " + " ".join(f"{x} {y}" for x, y in c.pinned),
        f"frames_per_sec {s.frames_per_sec!r}", f"simulation_steps {s.simulation_steps}",
        "gravity " + " ".join(repr(float(g)) for g in s.gravity),
        f"self_collision {int(scene.self_collision_active)}", f"seed {s.seed}",
    ]
    if scene.sphere is not None:
        sp = scene.sphere
        lines.append("sphere " + " ".join(repr(float(v)) for v in (*sp.origin, sp.radius, sp.friction)))
    if scene.plane is not None:
        pl = scene.plane
        lines.append("plane " + " ".join(repr(float(v)) for v in (*pl.point, *pl.normal, pl.friction)))
    return "\n".join(lines) + "\n"


def run_baseline(scene: Scene, frames: int, warmup: int = 1, dump: bool = False,
                 warpcloth_start: bool = False) -> BaselineRun:
    """Runs the program on ``scene``: ``warmup`` untimed frames, then ``frames`` timed ones.

    Args:
        scene: the scene to simulate.
        frames: timed frames (the final state is after ``warmup + frames`` frames).
        warmup: untimed frames first.
        dump: return the final positions too.
        warpcloth_start: start from warpcloth's ``grid_positions`` instead of the program's own grid; they differ
            only in a vertical cloth's random z offsets (another RNG), which matters for comparing states.
    """
    exe = compile_baseline()
    if exe is None:
        raise RuntimeError(f"no {COMPILER}: the C++ CS184 baseline cannot run")
    with tempfile.TemporaryDirectory(prefix="cs184_cpp_") as tmp:
        params = Path(tmp) / "scene.txt"
        params.write_text(scene_parameters(scene))
        cmd = [str(exe), str(params), str(frames), "--warmup", str(warmup)]
        if warpcloth_start:
            start = Path(tmp) / "start.txt"
            np.savetxt(start, grid_positions(scene), fmt="%.17g")
            cmd += ["--positions-in", str(start)]
        out_path = Path(tmp) / "final.txt"
        if dump:
            cmd += ["--dump", str(out_path)]
        done = subprocess.run(cmd, capture_output=True, text=True, check=True)
        values = dict(line.split(" ", 1) for line in done.stdout.splitlines())
        positions = np.loadtxt(out_path).reshape(-1, 3) if dump else None
    ms = {k: float(values.get(f"ms_per_step_{k}", "nan")) for k in ("median", "mean", "min", "max")}
    return BaselineRun(ms["median"], ms["mean"], ms["min"], ms["max"],
                       np.array([float(v) for v in values["mean_position"].split()]), float(values["lowest_y"]),
                       positions)


def time_baseline(scene: Scene, frames: int) -> float:
    """The C++ baseline's ms per step on ``scene`` (median over ``frames`` frames); NaN where it cannot compile."""
    if compile_baseline() is None:
        return math.nan
    return run_baseline(scene, frames).ms_median


def main() -> None:
    from warpcloth.cs184 import CS184Reference

    from .common import cpu_name, shipped_scene

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=90, help="timed frames per run (after one untimed frame)")
    parser.add_argument("--repeats", type=int, default=2, help="runs per scene")
    parser.add_argument("--scenes", nargs="*", default=list(SCENES))
    parser.add_argument("--compare", action="store_true",
                        help="compare the final state with CS184Reference after 1 + frames frames")
    args = parser.parse_args()
    if compile_baseline() is None:
        return
    print(f"machine: {cpu_name()}; {COMPILER} {' '.join(FLAGS)}; ms/step: median over {args.frames} frames of a "
          f"frame's thread CPU time / substeps, per run")
    for name in args.scenes:
        scene = shipped_scene(name)
        runs = [run_baseline(scene, args.frames, dump=args.compare, warpcloth_start=args.compare)
                for _ in range(args.repeats)]
        row = "  ".join(f"{r.ms_median:.3f} (mean {r.ms_mean:.3f})" for r in runs)
        print(f"{name:<14} {row}", flush=True)
        if args.compare:
            ref = CS184Reference(scene)
            for _ in range(1 + args.frames):
                ref.advance_frame()
            p, q = runs[-1].positions, ref.positions
            d = np.linalg.norm(p - q, axis=1)
            print(f"{'':<14} vs CS184Reference: max |dx| {d.max():.3g}, rms {np.sqrt((d**2).mean()):.3g}; mean y "
                  f"{p[:, 1].mean():.6f} vs {q[:, 1].mean():.6f}; lowest y {p[:, 1].min():.6f} vs {q[:, 1].min():.6f}",
                  flush=True)


if __name__ == "__main__":
    main()
