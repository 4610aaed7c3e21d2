"""Is the loss continuous in the material? Central differences of shrinking step against the tape, float64.

The sphere drape (50 x 50, no self-collision) over 60 frames, so that Provot's limit is active and the cloth has
reached the sphere (first contact at frame ~48), its loss against a target made with ks 4000, differentiated in ks
at 5000. Where the step is continuous in ks the differences converge as the step shrinks and meet the tape; where
the loss has jumps, the small steps' differences are dominated by the jumps they straddle and do not converge.
Cases: sphere friction 0 (Provot's mean and the sphere's contact), the scene's friction 0.3 as CS184 applies it
(all of it on the step a mass enters), and the same friction ramped in over ``--ramp`` of penetration
(``simulation.friction_ramp``).

    python -m benchmarks.grad_continuity [--frames 60] [--steps 5,0.5,0.05,0.005,0.0005] [--ramp 0.005]
"""

from __future__ import annotations

import argparse
import platform
import time
from importlib.resources import files

import warp as wp

import warpcloth
from benchmarks.common import commit
from warpcloth.diff import Objective


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--steps", default="5,0.5,0.05,0.005,0.0005", help="absolute steps in ks")
    ap.add_argument("--ramp", type=float, default=0.005, help="friction ramp depth of the third case, scene units")
    ap.add_argument("--cases", default="frictionless,cs184-friction,ramped-friction")
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    print(f"machine: {platform.processor() or platform.machine()}, warp {wp.__version__}, commit {commit()}, "
          f"{time.strftime('%Y-%m-%d')}")
    base = warpcloth.load_scene(files("warpcloth.scenes") / "sphere.json").with_simulation(self_collision=False)
    cases = {
        "frictionless": lambda: _sphere(base, 0.0),
        "cs184-friction": lambda: base,
        "ramped-friction": lambda: base.with_simulation(friction_ramp=args.ramp),
    }
    steps = [float(s) for s in args.steps.split(",")]
    for name in args.cases.split(","):
        scene = cases[name]()
        target = warpcloth.Simulator(scene.with_cloth(ks=4000.0), precision="float64").rollout(args.frames)
        objective = Objective(scene, target, ["ks"], frames=args.frames, precision="float64")
        t = time.perf_counter()
        loss, grad = objective({"ks": 5000.0})
        print(f"\n{name}: loss {loss:.6e}, tape d/dks {grad['ks']:.6e}")
        print(f"  {'step':>8s} {'central difference':>19s} {'vs tape':>9s}")
        for h in steps:
            plus, _ = objective({"ks": 5000.0 + h}, grad=False)
            minus, _ = objective({"ks": 5000.0 - h}, grad=False)
            fd = (plus - minus) / (2.0 * h)
            scale = max(abs(fd), abs(grad["ks"])) or 1.0  # both 0: ks has no effect over so short a horizon
            print(f"  {h:8.0e} {fd:19.6e} {abs(fd - grad['ks']) / scale:9.1e}")
        print(f"  ({time.perf_counter() - t:.0f} s)")


def _sphere(scene, friction: float):
    data = scene.to_dict()
    data["sphere"]["friction"] = friction
    return warpcloth.parse_scene(data, source=scene.source)


if __name__ == "__main__":
    main()
