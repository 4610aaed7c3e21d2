"""GPU: what each pass of a step costs, against the copy bandwidth, per thread layout and with or without fast math.

Run on a CUDA machine: ``python -m benchmarks.gpu_passes [--sizes 1024,2048] [--cloths plane,selfCollision]``. For
each grid and layout (``SolverOptions`` tile_rows and fast_math: kernels/grid_step.py, warpcloth/grid_passes.py)
it replays 200 launches of each pass alone in a CUDA graph and prints the time per launch, the bytes the step must
move (read x and v, write x and v: 48 per mass) and the bandwidth that makes, next to the device's copy bandwidth
measured in the same run; ``--staged`` also times one kernel per stage.
"""

from __future__ import annotations

import argparse
import json
import time

import warp as wp

from .common import gpu_name, grid_scene, layout_label, layout_of, parse_layout, shipped_scene
from .gpu_speed import FLOOR_BYTES_PER_MASS, copy_bandwidth

REPEATS = 200
# The shipped layout first (the in-run baseline), then tiles of 4 rows, row-major threads, and exact math.
DEFAULT_LAYOUTS = "8,true;4,true;0,true;8,false"


def stage_times(solver) -> dict[str, float]:
    """Seconds per launch of each pass alone, replayed from a graph of ``REPEATS`` launches."""
    mat, state = solver.material(), solver.initial_state()
    out = solver.new_state()
    times = {}
    for k, p in enumerate(solver.passes):
        name = "+".join(p.stages)
        solver.run_pass(k, mat, state, state, out)  # compile / load
        wp.synchronize_device(solver.device)
        with wp.ScopedCapture(device=solver.device) as capture:
            for _ in range(REPEATS):
                solver.run_pass(k, mat, state, state, out)
        wp.capture_launch(capture.graph)
        wp.synchronize_device(solver.device)
        t = time.perf_counter()
        wp.capture_launch(capture.graph)
        wp.synchronize_device(solver.device)
        times[name] = (time.perf_counter() - t) / REPEATS
    return times


def profile_launches(args) -> int:
    """Each pass of each layout launched twice, outside graphs, on the first cloth at the first size."""
    from warpcloth.solver import Solver

    points = int(args.sizes.split(",")[0])
    scene = grid_scene(shipped_scene(args.cloths.split(",")[0]), points, self_collision=False)
    for text in args.layouts.split(";"):
        solver = Solver(scene, device=args.device, options=parse_layout(text))
        mat, state = solver.material(), solver.initial_state()
        out = solver.new_state()
        for _ in range(2):
            for k in range(len(solver.passes)):
                solver.run_pass(k, mat, state, state, out)
        wp.synchronize_device(solver.device)
        print(f"  launched {' | '.join('+'.join(p.stages) for p in solver.passes)} twice: "
              f"{layout_label(parse_layout(text))}", flush=True)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1024,2048")
    parser.add_argument("--cloths", default="plane")
    parser.add_argument("--layouts", default=DEFAULT_LAYOUTS,
                        help="';'-separated layouts to time: tile_rows,fast_math (tile_rows 0: row-major), the "
                             "first the baseline")
    parser.add_argument("--staged", action="store_true", help="also time one kernel per stage")
    parser.add_argument("--self-collision", action="store_true",
                        help="also time the stages of the step with self-collision (first layout only)")
    parser.add_argument("--profile", action="store_true",
                        help="only launch each pass of each layout twice at the first size, outside graphs, for a "
                             "profiler (e.g. ncu -k regex:grid_ --set detailed python -m benchmarks.gpu_passes "
                             "--profile); times nothing")
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--best", default=None, help="write the fastest layout at the first size as JSON here")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    from warpcloth.options import SolverOptions
    from warpcloth.solver import Solver

    if args.profile:
        return profile_launches(args)
    bandwidth = copy_bandwidth(args.device)
    print(f"device: {gpu_name()} ({args.device}), warp {wp.__version__}; copy bandwidth {bandwidth:.0f} GB/s")
    layouts = [parse_layout(c) for c in args.layouts.split(";")]
    sums = {}
    for cloth in args.cloths.split(","):
        for points in (int(s) for s in args.sizes.split(",")):
            scene = grid_scene(shipped_scene(cloth), points, self_collision=False)
            nbytes = points * points * FLOOR_BYTES_PER_MASS
            configs = [(True, layout, False) for layout in layouts]
            configs += [(False, layouts[0], False)] if args.staged else []
            configs += [(True, layouts[0], True)] if args.self_collision else []
            for two_passes, layout, self_collision in configs:
                try:
                    stepped = scene.with_simulation(self_collision=self_collision)
                    options = SolverOptions(**{**layout.__dict__, "grid_passes": two_passes})
                    times = stage_times(Solver(stepped, device=args.device, options=options))
                except Exception as e:  # e.g. a block shape the kernel's registers do not allow
                    print(f"  {cloth} {points}x{points} {layout_label(layout)}: failed: {e}", flush=True)
                    continue
                total = sum(times.values())
                if cloth == args.cloths.split(",")[0] and two_passes and not self_collision:
                    sums.setdefault(points, {})[layout] = total
                cells = "  ".join(f"{k} {t * 1e3:.4f} ms ({nbytes / t / 1e9:.0f} GB/s)" for k, t in times.items())
                label = (layout_label(layout) if two_passes else "staged") + (", self-collision" if self_collision else "")
                print(f"  {cloth} {points}x{points} {label}: {cells}; sum {total * 1e3:.4f} ms "
                      f"({total / (nbytes / (bandwidth * 1e9)):.2f}x the floor)", flush=True)
    if args.best and sums:
        first = sums[min(sums)]
        best = min(first, key=first.get)
        with open(args.best, "w") as f:
            json.dump({**layout_of(best), "sum_ms": first[best] * 1e3}, f)
        print(f"fastest at {min(sums)}x{min(sums)}: {layout_label(best)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
