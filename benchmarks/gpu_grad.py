"""Gradients and fits on a CUDA device: memory with and without checkpointing, and a GPU user's fits.

* memory: the peak of the device's memory pool during one loss + gradient of pinned2 and sphere (50 x 50, float32)
  over about 1,000 and 10,000 substeps, the whole rollout taped against square-root checkpointing, each in a fresh
  process (``wp.get_mempool_used_mem_high`` less what the process held before the rollout);
* fits: ks + damping of a pinned2-like cloth (1 x 1, pinned at its two far corners, no self-collision) of
  ``--sizes`` masses a side, from ks 2000 / damping 0.5 to a target the same scene made with ks 5000 / damping 0.2,
  float32, with the time per gradient rollout and in all. The substeps per frame are the explicit stability limit
  with a 10% margin (or CS184's 30 where that is enough): a finer grid is stiffer.

    python -m benchmarks.gpu_grad [--device cuda:0] [--sizes 256,1024] [--frames 60,20] [--skip-memory]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from importlib.resources import files

from benchmarks.common import commit

SCENES = ("pinned2", "sphere")
LENGTHS = (34, 334)  # frames: 1,020 and 10,020 substeps at 30 substeps per frame


def card(device: str) -> str:
    import warp as wp

    return wp.get_device(device).name


def load(name: str):
    import warpcloth

    return warpcloth.load_scene(files("warpcloth.scenes") / f"{name}.json")


def memory_child(name: str, frames: int, checkpoint: str, device: str) -> dict:
    import warp as wp

    from warpcloth.diff import Objective
    from warpcloth.model import grid_positions

    wp.config.log_level = wp.LOG_WARNING
    scene = load(name)
    x0 = grid_positions(scene)
    objective = Objective(scene, {f: x0 for f in range(1, frames + 1)}, ["ks", "damping"], frames=frames,
                          device=device, checkpoint=None if checkpoint == "none" else checkpoint)
    objective(frames=1)
    wp.synchronize_device(device)
    base = wp.get_mempool_used_mem_current(device)
    high_before = wp.get_mempool_used_mem_high(device)
    start = time.perf_counter()
    objective()
    wp.synchronize_device(device)
    elapsed = time.perf_counter() - start
    ev = objective.last
    peak = wp.get_mempool_used_mem_high(device)
    return {"scene": name, "frames": frames, "steps": ev.steps, "checkpoint": checkpoint, "segment": ev.segment,
            "seconds": elapsed, "peak_mib": (max(peak, high_before) - base) / 1024**2,
            "estimate_mib": objective.rollout.memory_estimate(ev.steps) / 1024**2}


def pinned2_like(n: int):
    from warpcloth import stable_timestep

    scene = load("pinned2").with_cloth(num_width_points=n, num_height_points=n, pinned=[[0, 0], [n - 1, 0]])
    scene = scene.with_simulation(self_collision=False)
    fps = scene.simulation.frames_per_sec
    substeps = max(30, math.ceil(1.0 / (fps * 0.9 * stable_timestep(scene))))
    return scene.with_simulation(simulation_steps=substeps)


def fit_case(n: int, frames: int, device: str, time_limit: float, adjoint: str = "auto") -> dict:
    import numpy as np

    import warpcloth
    from warpcloth.diff import fit, loss_and_grad, scene_with

    scene = pinned2_like(n)
    start = time.perf_counter()
    target = warpcloth.Simulator(scene_with(scene, {"ks": 5000.0, "damping": 0.2}), device=device).rollout(frames)
    target_s = time.perf_counter() - start
    if not np.isfinite(target).all():
        raise RuntimeError(f"the target of {n}x{n} diverged")
    initial = {"ks": 2000.0, "damping": 0.5}
    # The first gradient by each adjoint: both must be finite and agree before the fit's figures mean anything.
    first = {}
    for way in ("hand", "tape"):
        t0 = time.perf_counter()
        loss, grads = loss_and_grad(scene_with(scene, initial), target, frames=frames, device=device, adjoint=way)
        first[way] = {"loss": loss, "grads": grads, "seconds": time.perf_counter() - t0}
        print(f"  {n}x{n} first gradient, {way}: loss {loss:.6e}, d/dks {grads['ks']:.6e}, "
              f"d/ddamping {grads['damping']:.6e} ({first[way]['seconds']:.2f} s, compile included)", flush=True)

    def show(ev):
        print(f"  stage {ev['stage']}/{ev['stages']} frames {ev['frames']:3d} it {ev['iteration']:3d} loss "
              f"{ev['loss']:.6e} ks {ev['params']['ks']:.3f} damping {ev['params']['damping']:.6f} "
              f"{ev['elapsed_s']:.1f} s", flush=True)

    result = fit(scene, target, ["ks", "damping"], frames=frames, device=device, initial=initial,
                 time_limit=time_limit, adjoint=adjoint, progress=show)
    return {"size": n, "frames": frames, "substeps": scene.simulation.simulation_steps, "target_s": target_s,
            "adjoint": adjoint, "first_gradient": first,
            "ks": result.params["ks"], "damping": result.params["damping"],
            "ks_error": result.params["ks"] / 5000.0 - 1.0, "damping_error": result.params["damping"] / 0.2 - 1.0,
            "uncertainty": result.uncertainty, "determined": result.determined,
            "wall_s": result.wall_time, "evaluations": result.evaluations, "probe_rollouts": result.probe_rollouts,
            "s_per_evaluation": result.wall_time / max(result.evaluations, 1), "stop": result.stop_reason}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--sizes", default="256,1024")
    ap.add_argument("--frames", default="60,20", help="horizon of each size's fit")
    ap.add_argument("--time-limit", type=float, default=240.0, help="seconds each fit may take")
    ap.add_argument("--adjoint", default="auto", choices=["auto", "hand", "tape"], help="the fits' adjoint")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--skip-fits", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--child", nargs=3, metavar=("SCENE", "FRAMES", "CHECKPOINT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(memory_child(args.child[0], int(args.child[1]), args.child[2], args.device)))
        return

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    print(f"card: {card(args.device)}; warp {wp.__version__}; commit {commit()}; {time.strftime('%Y-%m-%d')}")
    report = {"card": card(args.device), "memory": [], "fits": []}
    if not args.skip_memory:
        print(f"\n{'scene':9s} {'substeps':>9s} {'checkpoint':>10s} {'segment':>8s} {'peak MiB':>9s} "
              f"{'estimate':>9s} {'seconds':>8s}")
        for name in SCENES:
            for frames in LENGTHS:
                for checkpoint in ("none", "sqrt"):
                    out = subprocess.run([sys.executable, "-m", "benchmarks.gpu_grad", "--child", name, str(frames),
                                          checkpoint, "--device", args.device], check=False, capture_output=True,
                                         text=True)
                    if out.returncode != 0:
                        print(f"{name:9s} {frames:9d} {checkpoint:>10s}: failed: {out.stderr.strip()[-300:]}")
                        continue
                    r = json.loads(out.stdout.strip().splitlines()[-1])
                    report["memory"].append(r)
                    print(f"{name:9s} {r['steps']:9d} {checkpoint:>10s} {r['segment']:8d} {r['peak_mib']:9.1f} "
                          f"{r['estimate_mib']:9.1f} {r['seconds']:8.2f}", flush=True)
        print("  peak MiB: the memory pool's high-water mark during the rollout, less what was held before")
    if not args.skip_fits:
        sizes = [int(s) for s in args.sizes.split(",")]
        horizons = [int(f) for f in args.frames.split(",")]
        for n, frames in zip(sizes, horizons + horizons[-1:] * len(sizes)):
            try:
                r = fit_case(n, frames, args.device, args.time_limit, args.adjoint)
            except Exception as e:  # noqa: BLE001 (a size that does not fit the card is a result too)
                print(f"\nfit {n}x{n}: {type(e).__name__}: {e}")
                continue
            report["fits"].append(r)
            print(f"\nfit {n}x{n} ({r['adjoint']} adjoint), {frames} frames of {r['substeps']} substeps: ks {r['ks']:.2f} "
                  f"({r['ks_error']:+.2e}), damping {r['damping']:.5f} ({r['damping_error']:+.2e}); "
                  f"{r['wall_s']:.1f} s, {r['evaluations']} gradient rollouts ({r['s_per_evaluation']:.2f} s each "
                  f"on average, probes included), {r['probe_rollouts']} probe rollouts; target {r['target_s']:.1f} s; "
                  f"stop: {r['stop']}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
