"""Tape gradients against central finite differences on the five CS184 scenes (50 x 50), float64.

For each scene the target is the scene simulated with another material (ks x 0.8, damping x 1.5, density x 1.2,
friction + 0.1), and the gradient is taken at the scene's own values over a horizon where the scene's contacts are
active. Runs with ``wp.config.verify_autograd_array_access`` on. Prints one row per (scene, parameter, step).

    python benchmarks/grad_fd_check.py [--scenes sphere,plane] [--steps 1e-4,1e-6]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from importlib.resources import files

import warp as wp

import warpcloth
from warpcloth.diff import Objective, scene_with
from warpcloth.diff.check import finite_difference_check

# Horizons (frames), measured: pinned2/pinned4 have springs beyond 110% (Provot) from frame 10 and a few
# self-collision pairs from frame 30; the sphere is reached at frame ~48 and the plane at frame 66 (landing; the
# masses bounce after it); selfCollision stands on the plane from frame 0 and has self-contact pairs from frame 5.
# Each scene at a horizon where its stages are active but the motion is still smooth, and at a longer one.
HORIZONS = {"pinned2": (10, 30), "pinned4": (12, 30), "sphere": (55,), "plane": (66, 70), "selfCollision": (2, 20)}


def scene_params(scene) -> list[str]:
    params = ["ks", "damping", "density"]
    if scene.sphere is not None:
        params.append("sphere_friction")
    if scene.plane is not None:
        params.append("plane_friction")
    return params


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default=",".join(HORIZONS))
    ap.add_argument("--steps", default="1e-3,1e-4,1e-5,1e-6,1e-7", help="relative FD steps")
    ap.add_argument("--frames", type=int, default=None, help="one horizon for every scene instead of the table's")
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args()
    wp.config.verify_autograd_array_access = True
    wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines
    wp.init()
    print(f"machine: {platform.processor() or platform.machine()}, {platform.system()}, warp {wp.__version__}")
    steps = [float(s) for s in args.steps.split(",")]
    rows = []
    runs = [(name, f) for name in args.scenes.split(",") for f in ([args.frames] if args.frames else HORIZONS[name])]
    for name, frames in runs:
        scene = warpcloth.load_scene(files("warpcloth.scenes") / f"{name}.json")
        params = scene_params(scene)
        c = scene.cloth
        truth = {"ks": 0.8 * c.ks, "damping": 1.5 * c.damping, "density": 1.2 * c.density}
        for key in params[3:]:
            truth[key] = min(1.0, getattr(scene.sphere if key == "sphere_friction" else scene.plane, "friction") + 0.1)
        target = warpcloth.Simulator(scene_with(scene, truth), precision="float64").rollout(frames)
        objective = Objective(scene, target, params, frames=frames, precision="float64")
        t = time.perf_counter()
        checks = finite_difference_check(objective, rel_steps=steps)
        elapsed = time.perf_counter() - t
        loss, _ = objective(grad=False)
        print(f"\n{name}: {frames} frames, loss {loss:.4e}, {elapsed:.1f} s")
        print(f"  {'param':16s} {'rel step':>9s} {'tape':>14s} {'fd':>14s} {'rel err':>9s}")
        for ch in checks:
            rel = ch.step / abs(ch.value) if ch.value else ch.step
            print(f"  {ch.name:16s} {rel:9.0e} {ch.tape:14.6e} {ch.fd:14.6e} {ch.rel_error:9.2e}")
            rows.append({"scene": name, "frames": frames, "param": ch.name, "rel_step": rel, "tape": ch.tape,
                         "fd": ch.fd, "rel_error": ch.rel_error})
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
