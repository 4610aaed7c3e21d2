"""GPU: what each pass of a step costs, against the copy bandwidth, at a few CUDA block sizes.

Run on a CUDA machine: ``python -m benchmarks.gpu_passes [--sizes 1024,2048] [--cloth plane]``. For each grid and
each stage of the step (two fused passes by default, see kernels/grid_step.py; ``--staged`` also times one kernel
per stage) it replays 200 launches of that stage alone in a CUDA graph and prints the time per launch, the bytes
the stage must move (read x and v, write x and v: 48 per mass) and the bandwidth that makes, next to the device's
copy bandwidth measured in the same run.
"""

from __future__ import annotations

import argparse
import time

import warp as wp

from .common import gpu_name, grid_scene, shipped_scene
from .gpu_speed import FLOOR_BYTES_PER_MASS, copy_bandwidth

REPEATS = 200


def stage_times(solver, block_dim: int) -> dict[str, float]:
    """Seconds per launch of each stage alone, replayed from a graph of ``REPEATS`` launches."""
    for _, run in solver._stages:
        launch = getattr(run, "__self__", None)
        for attr in ("_verlet", "_provot"):  # the two passes' launches
            if launch is not None and hasattr(launch, attr):
                getattr(launch, attr).block_dim = block_dim
    mat, state = solver.material(), solver.initial_state()
    out = solver.new_state()
    times = {}
    for name in solver.stage_names:
        solver.run_stage(name, mat, state, state, out)  # compile / load
        wp.synchronize_device(solver.device)
        with wp.ScopedCapture(device=solver.device) as capture:
            for _ in range(REPEATS):
                solver.run_stage(name, mat, state, state, out)
        wp.capture_launch(capture.graph)
        wp.synchronize_device(solver.device)
        t = time.perf_counter()
        wp.capture_launch(capture.graph)
        wp.synchronize_device(solver.device)
        times[name] = (time.perf_counter() - t) / REPEATS
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1024,2048")
    parser.add_argument("--cloth", default="plane")
    parser.add_argument("--block-dims", default="128,256,512")
    parser.add_argument("--staged", action="store_true", help="also time one kernel per stage")
    parser.add_argument("--device", default="cuda:0")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    from warpcloth.solver import Solver

    bandwidth = copy_bandwidth(args.device)
    print(f"device: {gpu_name()} ({args.device}), warp {wp.__version__}; copy bandwidth {bandwidth:.0f} GB/s")
    for points in (int(s) for s in args.sizes.split(",")):
        scene = grid_scene(shipped_scene(args.cloth), points, self_collision=False)
        nbytes = points * points * FLOOR_BYTES_PER_MASS
        for grid_passes in (True, False) if args.staged else (True,):
            for block_dim in (int(b) for b in args.block_dims.split(",")) if grid_passes else (256,):
                solver = Solver(scene, device=args.device, grid_passes=grid_passes)
                times = stage_times(solver, block_dim)
                cells = "  ".join(f"{k} {t * 1e3:.4f} ms ({nbytes / t / 1e9:.0f} GB/s)" for k, t in times.items())
                print(f"  {args.cloth} {points}x{points} {'two passes' if grid_passes else 'staged'} "
                      f"block {block_dim}: {cells}; sum {sum(times.values()) * 1e3:.4f} ms", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
