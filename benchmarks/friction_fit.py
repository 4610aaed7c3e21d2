"""A fit of the sphere's friction with CS184's contact and with the friction ramped in, on the same drape.

The sphere drape (50 x 50, no self-collision, float32) over ``--frames`` frames (first contact at frame ~48);
target: the scene with sphere friction 0.3 (ks and damping as shipped); the fit of ``sphere_friction`` and ks
starts from friction 0.1 and ks 3000. Once with CS184's friction (all of it on the step a mass enters) and once
with ``simulation.friction_ramp`` (each fit's target made with its own model, so both can be recovered exactly).

    python -m benchmarks.friction_fit [--frames 70] [--ramp 1e-4] [--ramped-only]
"""

from __future__ import annotations

import argparse
import platform
import time
from importlib.resources import files

import warp as wp

import warpcloth
from warpcloth.diff import fit, scene_with


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=70)
    ap.add_argument("--ramp", type=float, default=1e-4, help="friction ramp depth, scene units")
    ap.add_argument("--ramped-only", action="store_true", help="only the fit with the friction ramped in")
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    print(f"machine: {platform.processor() or platform.machine()}, warp {wp.__version__}, {time.strftime('%Y-%m-%d')}")
    base = warpcloth.load_scene(files("warpcloth.scenes") / "sphere.json").with_simulation(self_collision=False)
    truth = {"sphere_friction": 0.3, "ks": 5000.0}
    start = {"sphere_friction": 0.1, "ks": 3000.0}
    cases = [] if args.ramped_only else [("CS184 friction", base)]
    cases.append((f"ramped over {args.ramp}", base.with_simulation(friction_ramp=args.ramp)))
    for name, scene in cases:
        target = warpcloth.Simulator(scene_with(scene, truth)).rollout(args.frames)
        result = fit(scene, target, list(truth), frames=args.frames, initial=start)
        errors = ", ".join(f"{k} {result.params[k]:.5g} ({result.params[k] / v - 1:+.1e})" for k, v in truth.items())
        print(f"{name}: {errors}; loss {result.loss:.3e}; {result.wall_time:.1f} s, {result.evaluations} gradient "
              f"rollouts, {result.probe_rollouts} probes; stop: {result.stop_reason}", flush=True)


if __name__ == "__main__":
    main()
