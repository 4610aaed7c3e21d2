"""GPU speed: ms per step on large grids against the device's copy bandwidth, batches, and Newton's cloth solvers.

Run on a CUDA machine: ``python -m benchmarks.gpu_speed [--sizes 64,256,512,1024] [--out results.md]``.
Every figure comes from this run: the copy bandwidth is measured first, and each step time is also given as a
multiple of the bandwidth floor, the time to move the bytes one step must move at that bandwidth (read x and v,
write x and v: 48 bytes per mass in float32). All timings use CUDA graph capture of whole frames.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

from warpcloth import Simulator
from warpcloth.options import SolverOptions

from .common import gpu_name, grid_scene, layout_of, parse_layout, shipped_scene

FLOOR_BYTES_PER_MASS = 48  # float32 x and v, read once and written once


def copy_bandwidth(device: str, nbytes: int = 1 << 30, repeats: int = 20) -> float:
    """Device-to-device copy bandwidth in GB/s, counting bytes read and written."""
    a = wp.zeros(nbytes // 4, dtype=wp.float32, device=device)
    b = wp.zeros_like(a)
    wp.copy(b, a)
    wp.synchronize_device(device)
    t = time.perf_counter()
    for _ in range(repeats):
        wp.copy(b, a)
    wp.synchronize_device(device)
    return 2 * nbytes * repeats / (time.perf_counter() - t) / 1e9


def time_simulator(sim: Simulator, frames: int) -> float:
    """Seconds per substep, from whole captured frames after a warm-up frame."""
    sim.advance_frame()
    wp.synchronize_device(sim.device)
    t = time.perf_counter()
    for _ in range(frames):
        sim.advance_frame()
    wp.synchronize_device(sim.device)
    elapsed = time.perf_counter() - t
    if not np.isfinite(sim.state.x.numpy()).all():
        raise RuntimeError("benchmark state diverged")
    return elapsed / (frames * sim.scene.simulation.simulation_steps)


def frames_for(points: int) -> int:
    return max(2, min(60, int(3e7 / (points * points * 30))))


def our_grids(sizes, device, bandwidth, modes=(False, True), cloths=("plane",), options=None):
    """Each grid size with and without self-collision; without it, also one kernel per stage (the in-run baseline).

    ``options``: the :class:`~warpcloth.SolverOptions` to time (default: the shipped ones).

    ``cloths``: shipped scenes whose cloth to scale; ``plane`` is a flat cloth (uniform rest lengths, no pins),
    ``selfCollision`` a vertical one (rest lengths read per spring, see kernels/grid_step.py).
    """
    rows = []
    for cloth in cloths:
        base = shipped_scene(cloth)
        for points in sizes:
            for self_collision in modes:
                scene = grid_scene(base, points, self_collision)
                # Without self-collision: the shipped step and one kernel per stage (the in-run baseline).
                for grid_passes in ((True, False) if not self_collision else (True,)):
                    try:
                        chosen = SolverOptions(**{**(options or SolverOptions()).__dict__, "grid_passes": grid_passes})
                        sim = Simulator(scene, device=device, graph=True, options=chosen)
                        per_step = time_simulator(sim, frames_for(points))
                    except Exception as e:  # a form that cannot run here is a result too
                        print(f"  warpcloth {cloth} {points}x{points} self_collision={self_collision} "
                              f"grid_passes={grid_passes}: failed ({type(e).__name__}: {e})", flush=True)
                        continue
                    floor = points * points * FLOOR_BYTES_PER_MASS / (bandwidth * 1e9)
                    passes = ["+".join(p.stages) for p in sim.solver.passes]
                    rows.append({"cloth": cloth, "grid": points, "self_collision": self_collision,
                                 "grid_passes": grid_passes, "passes": passes,
                                 "ms_per_step": per_step * 1e3, "floor_ms": floor * 1e3, "x_floor": per_step / floor,
                                 "sim_s_per_wall_s": scene.simulation.dt / per_step})
                    print(f"  warpcloth {cloth} {points}x{points} self_collision={self_collision} "
                          f"{' | '.join(passes)}: {per_step * 1e3:.4f} ms/step, "
                          f"{per_step / floor:.1f}x the bandwidth floor", flush=True)
    return rows


def batches(device, points=64, ks=(200.0, 500.0, 1000.0, 2000.0, 5000.0, 10000.0, 20000.0, 50000.0)):
    """K copies with different ks in one launch against K separate simulators run one after the other."""
    scene = grid_scene(shipped_scene("plane"), points, self_collision=False)
    rows = []
    for k in (1, 4, len(ks)):
        values = list(ks[:k])
        batched = time_simulator(Simulator(scene, device=device, graph=True, variants={"ks": values}), 20)
        separate = sum(time_simulator(Simulator(scene.with_cloth(ks=v), device=device, graph=True), 20)
                       for v in values)
        rows.append({"grid": points, "copies": k, "batched_ms_per_step": batched * 1e3,
                     "separate_ms_per_step": separate * 1e3, "speedup": separate / batched})
        print(f"  batch of {k} at {points}x{points}: {batched * 1e3:.4f} ms/step vs {separate * 1e3:.4f} separately "
              f"({separate / batched:.1f}x)", flush=True)
    return rows


def newton_rows(sizes, device):
    try:
        import newton  # noqa: F401
    except ImportError:
        print("  newton is not installed: no peer comparison", flush=True)
        return []
    from .newton_cloth import time_newton

    rows = []
    for points in sizes:
        for solver, self_contact in (("xpbd", False), ("vbd", False), ("vbd", True)):
            try:
                per_substep, substeps = time_newton(solver, points, device, self_contact)
            except Exception as e:  # a peer that cannot launch at this size is a result too
                print(f"  newton {solver} {points}x{points}: failed ({type(e).__name__}: {e})", flush=True)
                rows.append({"grid": points, "solver": solver, "self_contact": self_contact, "error": str(e)})
                continue
            frame_dt = 1.0 / 60.0
            rows.append({"grid": points, "solver": solver, "self_contact": self_contact,
                         "ms_per_substep": per_substep * 1e3,
                         "sim_s_per_wall_s": frame_dt / (per_substep * substeps)})
            print(f"  newton {solver} self_contact={self_contact} {points}x{points}: {per_substep * 1e3:.3f} ms per "
                  f"substep", flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="64,256,512,1024")
    parser.add_argument("--newton-sizes", default="256,512")
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    parser.add_argument("--self-collision-only", action="store_true", help="time only the self-collision grids")
    parser.add_argument("--no-peers", action="store_true", help="skip the batches and Newton")
    parser.add_argument("--cloths", default="plane", help="shipped scenes whose cloth to scale, e.g. plane,selfCollision")
    parser.add_argument("--layout", default=None,
                        help="the forward passes' layout as tile_rows,fast_math (default: the shipped SolverOptions)")
    parser.add_argument("--hash-cells", type=int, default=None,
                        help="a fixed number of cells along each axis of the self-collision hash grid, in place of "
                             "its rule (SolverOptions.hash_grid_cells)")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    options = parse_layout(args.layout) if args.layout else SolverOptions()
    try:
        options = SolverOptions(**{**options.__dict__, "hash_grid_cells": args.hash_cells})
    except ValueError as e:
        parser.error(str(e))
    sizes = [int(s) for s in args.sizes.split(",") if s]
    layout = layout_of(options)
    print(f"layout: {layout}", flush=True)
    device = args.device
    print(f"device: {gpu_name()} ({device}), warp {wp.__version__}", flush=True)
    bandwidth = copy_bandwidth(device)
    print(f"copy bandwidth: {bandwidth:.0f} GB/s (read + write)", flush=True)
    results = {"gpu": gpu_name(), "warp": wp.__version__, "copy_bandwidth_gbs": bandwidth,
               "layout": layout,
               "grids": our_grids(sizes, device, bandwidth, (True,) if args.self_collision_only else (False, True),
                                  tuple(args.cloths.split(",")), options=options)}
    if not args.no_peers:
        results["batches"] = batches(device)
        results["newton"] = newton_rows([int(s) for s in args.newton_sizes.split(",") if s], device)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
