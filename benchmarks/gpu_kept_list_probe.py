"""GPU: which part of the kept neighbour list's rebuild keeps a CUDA graph with it from instantiating.

The kept list (warpcloth/parallel_list.py) rebuilds inside ``wp.capture_if``, a conditional node when captured. On
the H100 and H200 such a graph failed to instantiate ("invalid argument"), and the failure left the CUDA context
unusable for the rest of the process. This captures a conditional node whose body is one part of the rebuild, or
the rebuild up to that part, replays it and says whether it ran; run each part in its own process:

    for part in to32 build-only build list copy-only copy; do python -m benchmarks.gpu_kept_list_probe $part; done
"""

from __future__ import annotations

import argparse

import warp as wp

PARTS = ("to32", "build-only", "build", "list", "copy-only", "copy")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("part", choices=PARTS, help="what the conditional body holds")
    parser.add_argument("--size", type=int, default=64, help="masses along each side of the cloth")
    parser.add_argument("--device", default="cuda:0")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    from warpcloth.parallel_list import ParallelListStage
    from warpcloth.solver import Solver

    from .common import grid_scene, shipped_scene

    solver = Solver(grid_scene(shipped_scene("plane"), args.size, True), device=args.device)
    stage = ParallelListStage(solver, 0.5)
    state = solver.initial_state()
    dev, part = stage.grid.device, args.part

    def body(x):
        if part in ("to32", "build", "list", "copy"):
            wp.launch(stage._to32, stage.dim, inputs=[x], outputs=[stage.points32], device=dev)
        if part in ("build-only", "build", "list", "copy"):
            stage.grid.build(stage.points32, 2.0 * float(stage.radius))
        if part in ("list", "copy"):
            wp.launch(stage._list, stage.dim, device=dev,
                      inputs=[stage.n, stage.grid.id, stage.pinned, stage.radius, stage.points32, x],
                      outputs=[stage.pairs, stage.found, stage.most_found])
        if part in ("copy-only", "copy"):
            wp.copy(stage.x_built, x)

    try:
        with wp.ScopedCapture(device=dev) as capture:
            wp.capture_if(stage.stale, on_true=body, x=state.x)
        wp.capture_launch(capture.graph)
        wp.synchronize_device(dev)
    except Exception as e:  # the answer this probe is for
        print(f"{part}: failed ({type(e).__name__}: {e})", flush=True)
        return 1
    print(f"{part}: captured, instantiated and replayed", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
