"""Wall time and accuracy of ``fit`` on the 50 x 50 scenes, CPU device, float32.

Each target is simulated by ``Simulator`` with another material and the fit starts at the scene's own values
(ks 5000, damping 0.2), 2.5 or 2 times away:

  * pinned2: target ks 2000, damping 0.5, 20 frames;
  * sphere: target ks 2000, damping 0.1, 45 frames (the cloth reaches the sphere at frame 38: ks only matters after);
  * plane: plane.json, damping only (a flat cloth landing flat on a plane never stretches a spring, so ks has no
    effect), target damping 0.1, 56 frames (landing at frame 51);
  * tilted plane: plane.json with the plane tilted 15 degrees about z through (0, 0.5, 0), target ks 2000, damping
    0.1, 40 frames (first contact at frame 34);
  * pinned2_60: the other way round and longer, from ks 2000 / damping 0.5 to a target made with the scene's own
    5000 / 0.2, 60 frames.

With ``--noise`` also pinned2 with noisy and sparse targets.

    python benchmarks/fit_speed.py [--only pinned2,sphere] [--noise] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from importlib.resources import files

import numpy as np

import warpcloth
from warpcloth.diff import fit, scene_with


def tilted_plane():
    data = warpcloth.load_scene(files("warpcloth.scenes") / "plane.json").to_dict()
    a = math.radians(15.0)
    data["plane"].update(normal=[math.sin(a), math.cos(a), 0.0], point=[0.0, 0.5, 0.0])
    return warpcloth.parse_scene(data, source="plane.json tilted 15 degrees")


def shipped(name: str):
    return warpcloth.load_scene(files("warpcloth.scenes") / f"{name}.json")


CASES = {
    "pinned2": (lambda: shipped("pinned2"), {"ks": 2000.0, "damping": 0.5}, 20),
    "sphere": (lambda: shipped("sphere"), {"ks": 2000.0, "damping": 0.1}, 45),
    "plane": (lambda: shipped("plane"), {"damping": 0.1}, 56),
    "tilted_plane": (tilted_plane, {"ks": 2000.0, "damping": 0.1}, 40),
    "pinned2_60": (lambda: scene_with(shipped("pinned2"), {"ks": 2000.0, "damping": 0.5}),
                   {"ks": 5000.0, "damping": 0.2}, 60),
}


def run(label, scene, truth, frames, target=None, **kwargs):
    if target is None:
        target = warpcloth.Simulator(scene_with(scene, truth)).rollout(frames)
    cpu = time.process_time()
    result = fit(scene, target, list(truth), frames=frames, **kwargs)
    cpu = time.process_time() - cpu  # on a machine that other jobs share, the process's own share of it
    errors = {k: result.params[k] / v - 1.0 for k, v in truth.items()}
    values = "  ".join(f"{k} {result.params[k]:.6g} ({errors[k]:+.2e})" for k in truth)
    print(f"{label:22s} {result.wall_time:6.1f} s ({cpu:5.1f} s CPU)  {result.evaluations:3d} rollouts, "
          f"{result.probe_rollouts:3d} probes  {values}  [{result.stop_reason}]", flush=True)
    return {"case": label, "frames": frames, "truth": truth, "params": result.params, "relative_error": errors,
            "wall_time_s": result.wall_time, "cpu_time_s": cpu, "evaluations": result.evaluations,
            "probe_rollouts": result.probe_rollouts, "stop_reason": result.stop_reason,
            "stages": result.stages, "settings": result.settings}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default=",".join(CASES))
    ap.add_argument("--noise", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines
    wp.init()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{os.cpu_count()} logical CPUs, load average {load:.2f} at start; warp {wp.__version__}, cpu, float32")
    rows = []
    for name in args.only.split(","):
        make, truth, frames = CASES[name]
        rows.append(run(name, make(), truth, frames))
    if args.noise:
        scene, truth, frames = shipped("pinned2"), CASES["pinned2"][1], CASES["pinned2"][2]
        target = warpcloth.Simulator(scene_with(scene, truth)).rollout(frames)
        rng = np.random.default_rng(0)
        for sigma in (1e-3, 5e-3, 2e-2):
            noisy = target + rng.normal(scale=sigma, size=target.shape)
            rows.append(run(f"pinned2 noise {sigma * 1e3:g} mm", scene, truth, frames, target=noisy))
        for kept in ([frames], [5, 10, 20], [1, 2, 3]):
            sparse = {f: target[f] for f in kept}
            rows.append(run(f"pinned2 frames {kept}", scene, truth, max(kept), target=sparse))
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
