"""Speed and memory of gradients, on the five shipped scenes (50 x 50, float32), against the forward step.

Reports, per scene, in one process and on one device:
  * forward ms/substep: the production forward (``Simulator``, its frames replayed as graphs);
  * forward + backward ms/substep of a rollout's loss gradient (``Objective``, one segment): the recorded forward,
    the backward, both together, and the ratio of both together to the forward. By default with the hand-written
    adjoint (``Rollout(adjoint="hand")``, the CPU's default); ``--tape`` adds the same for Warp's generated adjoints
    on the tape (CUDA's default);
    each measurement is repeated (``--repeats``) alternating with the forward, and the best of each is kept, so
    that other jobs on a shared machine inflate neither side of the ratio more than the other;
  * peak memory of a forward + backward over about 1,000 and 10,000 substeps (34 and 334 frames), with and without
    checkpointing (``checkpoint="sqrt"`` / ``None``), each in a fresh process: on the CPU the growth of its peak
    resident set (VmHWM) over what it held before the rollout, on CUDA the peak of the device's memory pool;
  * with ``--long``: the 10-second pinned2 rollout (900 frames, 27,000 substeps) backward with checkpointing.

    python -m benchmarks.grad_speed [--device cpu|cuda:0] [--scenes pinned2,...] [--tape] [--long] [--json out.json]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time

from benchmarks.common import commit, cpu_name, gpu_name

SCENES = ("pinned2", "pinned4", "sphere", "plane", "selfCollision")
MEMORY_SCENES = ("pinned2", "sphere")
LENGTHS = (34, 334)  # frames: 1,020 and 10,020 substeps at 30 substeps per frame


def machine(device: str) -> str:
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            mem = f"{int(f.readline().split()[1]) / 1024**2:.0f} GiB RAM, "
    except OSError:
        pass
    host = f"{cpu_name()}, {os.cpu_count()} logical CPUs, {mem}{platform.system()} {platform.release()}"
    return f"{gpu_name()} on {host}" if device.startswith("cuda") else host


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


def _rest_target(scene, frames: int) -> dict:
    from warpcloth.model import grid_positions

    x0 = grid_positions(scene)
    return {f: x0 for f in range(1, frames + 1)}  # the rest shape at every frame: any target will do


def child(name: str, frames: int, checkpoint: str, device: str) -> dict:
    """One rollout's forward + backward in this (fresh) process: time and peak memory growth."""
    import warp as wp

    from benchmarks.common import shipped_scene
    from warpcloth.diff import Objective

    wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines
    scene = shipped_scene(name)
    objective = Objective(scene, _rest_target(scene, frames), ["ks", "damping"], frames=frames, device=device,
                          checkpoint=None if checkpoint == "none" else checkpoint)
    objective(frames=1)  # compile and allocate what every run needs
    cuda = wp.get_device(device).is_cuda
    if cuda:
        wp.synchronize_device(device)
        base = wp.get_mempool_used_mem_current(device)
    else:
        # Reset the peak to the current resident set where the kernel allows it, else measure from the baseline.
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            pass
        base = _rss_kib("VmRSS:") * 1024
    start = time.perf_counter()
    objective()
    if cuda:
        wp.synchronize_device(device)
    elapsed = time.perf_counter() - start
    peak = wp.get_mempool_used_mem_high(device) if cuda else _rss_kib("VmHWM:") * 1024  # since the process began
    ev = objective.last
    return {"scene": name, "frames": frames, "steps": ev.steps, "checkpoint": checkpoint, "segment": ev.segment,
            "seconds": elapsed, "ms_per_step": elapsed / ev.steps * 1e3, "peak_growth_mib": (peak - base) / 1024**2,
            "estimate_mib": objective.rollout.memory_estimate(ev.steps) / 1024**2}


def speed(name: str, device: str, frames: int, repeats: int, adjoints: tuple[str, ...]) -> dict:
    """The forward substep and the gradient's substep of one scene, best of ``repeats`` alternating runs."""
    import warpcloth
    from benchmarks.common import shipped_scene
    from warpcloth.diff.loss import load_target
    from warpcloth.diff.params import material_values
    from warpcloth.diff.rollout import Rollout

    scene = shipped_scene(name)
    steps = frames * scene.simulation.simulation_steps
    target = load_target(_rest_target(scene, frames), scene.cloth.num_points)
    values = material_values(scene)
    rollouts = {}
    for adjoint in adjoints:
        rollouts[adjoint] = Rollout(scene, device=device, checkpoint=None, adjoint=adjoint)
        rollouts[adjoint].evaluate(values, target, frames)  # compile, allocate, capture
    best = {"forward": float("inf")}
    for _ in range(repeats):
        sim = warpcloth.Simulator(scene, device=device)  # from the initial state each time, as the gradient's
        sim.rollout(1)  # compiles, and captures a frame's graph
        start = time.perf_counter()
        sim.rollout(frames)
        best["forward"] = min(best["forward"], (time.perf_counter() - start) / steps * 1e3)
        for adjoint, rollout in rollouts.items():
            start = time.perf_counter()
            ev = rollout.evaluate(values, target, frames)
            both = (time.perf_counter() - start) / steps * 1e3
            if both < best.get(adjoint, (float("inf"),))[0]:
                best[adjoint] = (both, ev.taped_s / steps * 1e3, ev.backward_s / steps * 1e3)
    out = {"scene": name, "steps": steps, "forward_ms": best["forward"],
           "stages": next(iter(rollouts.values())).solver.stage_names}
    for adjoint in adjoints:
        both, taped, backward = best[adjoint]
        out[adjoint] = {"forward_backward_ms": both, "recorded_forward_ms": taped, "backward_ms": backward,
                        "ratio": both / best["forward"]}
    return out


def run_child(name: str, frames: int, checkpoint: str, device: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "benchmarks.grad_speed", "--child", name, str(frames), checkpoint,
                          "--device", device], capture_output=True, text=True, check=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma-separated shipped scenes (default: all five)")
    ap.add_argument("--frames", type=int, default=34, help="frames of each timed rollout (default 34: 1,020 substeps)")
    ap.add_argument("--repeats", type=int, default=5, help="alternating runs of each, the best kept (default 5)")
    ap.add_argument("--tape", action="store_true", help="also time Warp's generated adjoints on the tape")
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
    host = machine(args.device)
    print(f"machine: {host}\nwarp {wp.__version__}, device {args.device}, float32, commit {commit()}, "
          f"{datetime.date.today()}, load average {os.getloadavg()[0]:.2f} at start")
    report = {"machine": host, "device": args.device, "commit": commit(), "speed": [], "memory": []}
    adjoints = ("hand", "tape") if args.tape else ("hand",)
    print(f"\nms per substep ({args.frames * 30:,} substeps, best of {args.repeats}); ratio: forward + backward over "
          "the forward")
    print(f"{'scene':14s} {'forward':>8s}" + "".join(f" | {a + ':':6s}{'rec.fwd':>8s} {'bwd':>7s} {'fwd+bwd':>8s} "
                                                     f"{'ratio':>6s}" for a in adjoints))
    for name in args.scenes.split(","):
        r = speed(name, args.device, args.frames, args.repeats, adjoints)
        report["speed"].append(r)
        print(f"{name:14s} {r['forward_ms']:8.3f}" + "".join(
            f" | {'':6s}{r[a]['recorded_forward_ms']:8.3f} {r[a]['backward_ms']:7.3f} "
            f"{r[a]['forward_backward_ms']:8.3f} {r[a]['ratio']:6.2f}" for a in adjoints), flush=True)
    print("  forward: Simulator; hand: the hand-written adjoints; tape: Warp's generated adjoints "
          "on the tape; rec.fwd: the forward that records what the backward reads")

    names = [n for n in MEMORY_SCENES if n in args.scenes.split(",")]
    runs = [] if args.skip_memory else [(n, f, c) for n in names for f in LENGTHS for c in ("none", "sqrt")]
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
        where = "the device's memory pool" if args.device.startswith("cuda") else "the resident set"
        print(f"  peak MiB: growth of the peak of {where} during the rollout; estimate: the recorded segment's arrays")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
