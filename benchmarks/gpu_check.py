"""The same scenes on cuda:0 and on the CPU: trajectories must agree (float64: to rounding, up to chaotic growth).

Run on a CUDA machine: ``python -m benchmarks.gpu_check [tile_rows,fast_math]`` (default: the shipped
``SolverOptions``). Prints the largest position difference per scene and
precision after each of a few frame counts, with and without CUDA graph capture.
"""

from __future__ import annotations

import sys

import numpy as np
import warp as wp

from warpcloth import Simulator

from .common import gpu_name, layout_of, parse_layout, shipped_scene
from warpcloth.options import SolverOptions

SCENES = ("pinned2", "pinned4", "plane", "selfCollision", "sphere")


def main(argv=None) -> int:
    argv = sys.argv if argv is None else argv
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    options = parse_layout(argv[1]) if len(argv) > 1 else SolverOptions()
    print(f"device: {gpu_name()}, warp {wp.__version__}; layout: {layout_of(options)}")
    worst = 0.0
    # The shipped scenes (self-collision on: two passes and the hash grid on CUDA) and the same without
    # self-collision (the fused passes).
    for name, self_collision in [(n, True) for n in SCENES] + [(n, False) for n in SCENES if n != "selfCollision"]:
        scene = shipped_scene(name).with_simulation(self_collision=self_collision)
        for precision in ("float64", "float32"):
            cpu = Simulator(scene, device="cpu", precision=precision).rollout(20)
            for graph in (True, False):
                sim = Simulator(scene, device="cuda:0", precision=precision, graph=graph, options=options)
                gpu = sim.rollout(20)
                diffs = [np.abs(gpu[k] - cpu[k]).max() for k in (1, 5, 20)]
                print(f"  {name:14s} {'|'.join('+'.join(p.stages) for p in sim.solver.passes):34s} {precision} graph={graph!s:5s} "
                      "max |cuda - cpu| at frames 1/5/20: " + " / ".join(f"{d:.2e}" for d in diffs), flush=True)
                if precision == "float64":
                    worst = max(worst, diffs[0])
    batched = Simulator(shipped_scene("sphere"), device="cuda:0", variants={"ks": [500.0, 5000.0]}).rollout(5)
    single = Simulator(shipped_scene("sphere").with_cloth(ks=500.0), device="cuda:0").rollout(5)
    print(f"  batched copy 0 vs single run on cuda: {np.abs(batched[:, 0] - single).max():.2e}")
    print(f"worst float64 difference after one frame: {worst:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
