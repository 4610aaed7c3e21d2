"""Speed and memory of the differentiable rollout, for pinned2 and sphere (50 x 50, float32).

Reports, per scene:
  * forward ms/substep: the production forward (``Simulator``) and the differentiable solver without the tape;
  * forward + backward ms/substep of a taped rollout (``Objective``, one segment), and its ratio to the forward;
  * peak memory of a forward + backward over about 1,000 and 10,000 substeps (34 and 334 frames), with and without
    checkpointing (``checkpoint="sqrt"`` / ``None``); each measured in a fresh process as the growth of its peak
    resident set (VmHWM) over what it held before the rollout;
  * with ``--long``: the 10-second pinned2 rollout (900 frames, 27,000 substeps) backward with checkpointing.

    python benchmarks/grad_speed.py [--device cpu] [--long] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from importlib.resources import files

SCENES = ("pinned2", "sphere")
LENGTHS = (34, 334)  # frames: 1,020 and 10,020 substeps at 30 substeps per frame


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            mem = f"{int(f.readline().split()[1]) / 1024**2:.0f} GiB RAM, "
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} logical CPUs, {mem}{platform.system()} {platform.release()}"


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


def _load(name: str):
    import warpcloth

    return warpcloth.load_scene(files("warpcloth.scenes") / f"{name}.json")


def child(name: str, frames: int, checkpoint: str, device: str) -> dict:
    """One rollout's forward + backward in this (fresh) process: time and peak memory growth."""
    import warp as wp

    from warpcloth.diff import Objective
    from warpcloth.model import grid_positions

    wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines
    scene = _load(name)
    x0 = grid_positions(scene)
    target = {f: x0 for f in range(1, frames + 1)}  # the rest shape at every frame: any target will do
    objective = Objective(scene, target, ["ks", "damping"], frames=frames, device=device,
                          checkpoint=None if checkpoint == "none" else checkpoint)
    objective(frames=1)  # compile and allocate what every run needs
    # Reset the peak to the current resident set where the kernel allows it, else measure from the baseline.
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    base = _rss_kib("VmRSS:")
    start = time.perf_counter()
    objective()
    elapsed = time.perf_counter() - start
    ev = objective.last
    return {"scene": name, "frames": frames, "steps": ev.steps, "checkpoint": checkpoint, "segment": ev.segment,
            "seconds": elapsed, "ms_per_step": elapsed / ev.steps * 1e3,
            "peak_growth_mib": (_rss_kib("VmHWM:") - base) / 1024.0,
            "estimate_mib": objective.rollout.memory_estimate(ev.steps) / 1024**2}


def speed(name: str, device: str, frames: int = 34) -> dict:
    import numpy as np

    import warpcloth
    from warpcloth.diff import Objective
    from warpcloth.model import grid_positions

    scene = _load(name)
    steps = frames * scene.simulation.simulation_steps
    sim = warpcloth.Simulator(scene, device=device)
    sim.rollout(2)
    start = time.perf_counter()
    sim.rollout(frames)
    forward = (time.perf_counter() - start) / steps * 1e3
    x0 = grid_positions(scene)
    objective = Objective(scene, {f: x0 for f in range(1, frames + 1)}, ["ks", "damping"], frames=frames,
                          device=device, checkpoint=None)
    objective.trajectory(frames=2)
    start = time.perf_counter()
    objective.trajectory()
    forward_diff = (time.perf_counter() - start) / steps * 1e3
    objective()
    start = time.perf_counter()
    objective()
    both = (time.perf_counter() - start) / steps * 1e3
    ev = objective.last
    return {"scene": name, "steps": steps, "forward_ms": forward, "forward_diff_solver_ms": forward_diff,
            "taped_forward_ms": ev.taped_s / steps * 1e3, "backward_ms": ev.backward_s / steps * 1e3,
            "forward_backward_ms": both, "ratio": both / forward, "stages": objective.rollout.solver.stage_names,
            "points": int(np.prod(x0.shape[:1]))}


def run_child(name: str, frames: int, checkpoint: str, device: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", name, str(frames), checkpoint, "--device", device],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--long", action="store_true", help="also the 27,000-substep pinned2 backward (checkpointed)")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--child", nargs=3, metavar=("SCENE", "FRAMES", "CHECKPOINT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child[0], int(args.child[1]), args.child[2], args.device)))
        return

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines
    wp.init()
    print(f"machine: {machine()}; warp {wp.__version__}, device {args.device}, float32")
    report = {"machine": machine(), "device": args.device, "speed": [], "memory": []}
    print(f"\n{'scene':9s} {'forward':>9s} {'fwd diff':>9s} {'taped fwd':>9s} {'backward':>9s} {'fwd+bwd':>9s} "
          f"{'ratio':>6s}   (ms per substep, 1,020 substeps)")
    for name in SCENES:
        r = speed(name, args.device)
        report["speed"].append(r)
        print(f"{name:9s} {r['forward_ms']:9.3f} {r['forward_diff_solver_ms']:9.3f} {r['taped_forward_ms']:9.3f} "
              f"{r['backward_ms']:9.3f} {r['forward_backward_ms']:9.3f} {r['ratio']:6.2f}")
    print("  forward: Simulator; fwd diff: the differentiable solver without the tape; ratio: fwd+bwd / forward")

    runs = [] if args.skip_memory else [(n, f, c) for n in SCENES for f in LENGTHS for c in ("none", "sqrt")]
    if args.long:
        runs.append(("pinned2", 900, "sqrt"))
    if runs:
        print(f"\n{'scene':9s} {'substeps':>9s} {'checkpoint':>10s} {'segment':>8s} {'peak MiB':>9s} "
              f"{'estimate':>9s} {'seconds':>8s} {'ms/step':>8s}")
    for name, frames, checkpoint in runs:
        r = run_child(name, frames, checkpoint, args.device)
        report["memory"].append(r)
        print(f"{name:9s} {r['steps']:9d} {checkpoint:>10s} {r['segment']:8d} {r['peak_growth_mib']:9.1f} "
              f"{r['estimate_mib']:9.1f} {r['seconds']:8.1f} {r['ms_per_step']:8.3f}", flush=True)
    if runs:
        print("  peak MiB: growth of the peak resident set during the rollout; estimate: the taped segment's arrays")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
