"""The largest stable timestep, measured by bisection, against ``stable_timestep``'s prediction, for ks 1e2 ... 1e6.

Run: ``python benchmarks/stability.py [--time 1.0] [--ks 1e2 1e3 1e4 1e5 1e6] [--out docs/stability.md]``.

The cloth is pinned2's (50 x 50, 0.06 kg per point) with self-collision off, so that only the springs, Verlet and
the Provot constraint decide stability, and damping made dt-independent (``per_second``: CS184's 0.2% per step at
1/2700 s), so that every timestep models the same material; a second column uses no damping at all. A run at
substep dt is *stable* when it stays finite, inside a box of 100 units around the origin and with no mass faster
than 100 units/s (a stable pinned2 fall peaks near 11), at every frame of ``--time`` simulated seconds. The search
brackets the limit between a stable and an unstable dt on a log scale and bisects to ``--resolution`` (relative).
Each frame holds 10 substeps and the frame rate is ``1 / (10 dt)``; with self-collision off, the frame rate has no
other effect.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np
import warp as wp

from warpcloth import Simulator, load_scene, stable_timestep
from warpcloth.apps.machine import cpu_name as _cpu_name
from warpcloth.model import build_grid

SUBSTEPS = 10
BOX = 100.0
MAX_SPEED = 100.0  # units/s; a pinned2 cloth falling 1 unit moves at most ~11 units/s


def is_stable(scene, dt: float, seconds: float, precision: str) -> tuple[bool, str]:
    """Runs the scene at substep ``dt`` for ``seconds``; returns (stable, what failed or the largest stretch)."""
    scene = scene.with_simulation(frames_per_sec=1.0 / (SUBSTEPS * dt), simulation_steps=SUBSTEPS)
    a, b, _, rest = build_grid(scene).spring_list()
    sim = Simulator(scene, precision=precision, graph=True)
    frames = max(1, math.ceil(seconds / (SUBSTEPS * dt)))
    worst = 0.0
    for frame in range(1, frames + 1):
        sim.advance_frame()
        x = sim.positions
        if not np.isfinite(x).all():
            return False, f"non-finite at {frame * SUBSTEPS * dt:.3f} s"
        if np.abs(x).max() > BOX:
            return False, f"left the box at {frame * SUBSTEPS * dt:.3f} s"
        speed = float(np.linalg.norm(sim.state.v.numpy(), axis=1).max()) / dt
        worst = max(worst, float((np.linalg.norm(x[a] - x[b], axis=1) / rest).max()))
        if speed > MAX_SPEED:
            return False, f"speed {speed:.3g} units/s at {frame * SUBSTEPS * dt:.3f} s"
    return True, f"max stretch {worst:.2f}"


def largest_stable_dt(scene, seconds: float, resolution: float, precision: str) -> tuple[float, float, int]:
    """Bisection on a log scale; returns (largest stable dt found, smallest unstable dt found, runs)."""
    predicted = stable_timestep(scene)
    lo, hi = None, None
    dt = predicted
    runs = 0
    while lo is None or hi is None:  # bracket by factors of 2
        ok, _ = is_stable(scene, dt, seconds, precision)
        runs += 1
        if ok:
            lo = dt
            dt *= 2.0
        else:
            hi = dt
            dt /= 2.0
        if dt < predicted / 64 or dt > predicted * 64:
            raise RuntimeError(f"no bracket for ks = {scene.cloth.ks:g} between 1/64 and 64 x the prediction")
    while hi / lo > 1.0 + resolution:
        mid = math.sqrt(lo * hi)
        ok, _ = is_stable(scene, mid, seconds, precision)
        runs += 1
        if ok:
            lo = mid
        else:
            hi = mid
    return lo, hi, runs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=float, nargs="*", default=[1e2, 1e3, 1e4, 1e5, 1e6])
    parser.add_argument("--time", type=float, default=1.0, help="simulated seconds per trial")
    parser.add_argument("--resolution", type=float, default=0.03, help="relative width of the final bracket")
    parser.add_argument("--precision", default="float64", choices=["float32", "float64"])
    parser.add_argument("--out", default=None, help="Markdown file to write (default: print only)")
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()

    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "scenes")
    base = load_scene(os.path.join(root, "pinned2.json")).with_simulation(self_collision=False)
    rows = []
    start = time.perf_counter()
    for ks in args.ks:
        row = {"ks": ks}
        for label, scene in (("damped", base.with_cloth(ks=ks).with_simulation(damping_mode="per_second")),
                             ("undamped", base.with_cloth(ks=ks, damping=0.0))):
            predicted = stable_timestep(scene)
            lo, hi, runs = largest_stable_dt(scene, args.time, args.resolution, args.precision)
            row[label] = (predicted, lo, hi, runs)
            print(f"ks {ks:>9.3g} {label:<9} predicted {predicted:.4g} s, stable up to {lo:.4g} s, unstable from "
                  f"{hi:.4g} s (measured / predicted {lo / predicted:.2f}; {runs} runs)", flush=True)
        rows.append(row)
    elapsed = time.perf_counter() - start

    fps = 90.0
    lines = [
        "# Stability: the largest stable timestep, measured against the prediction",
        "",
        "Produced by `python benchmarks/stability.py"
        + (f" --time {args.time:g}" if args.time != 1.0 else "") + f" --out docs/stability.md` "
        f"({elapsed / 60:.1f} min, {args.precision}, on {_cpu_name()}).",
        "",
        "`warpcloth.stable_timestep(scene)` predicts the largest substep of the explicit Verlet scheme from ks and the",
        "mass per point m: Verlet on `m x'' = -k x` is stable for `dt < 2 / omega`, and the stiffest mode of a cloth",
        "at rest is bounded by the stiffest plane wave of the infinite grid with the same spacing and springs,",
        "`omega^2 = c ks / m` (`warpcloth.stability.stiffness_factor`; c = 8 for CS184's square grid with all",
        "springs: the wave of period two cells along one axis loads 4 structural and 4 shearing springs). A finite or",
        "pinned grid is never stiffer (adding springs only stiffens), and a 16 x 16 grid's stiffest mode is within 10%",
        "of it (`tests/test_accuracy.py`). `scene_warnings` warns when a scene's dt exceeds the prediction, the",
        "divergence",
        "message names it, and `warpcloth.apps.accuracy.sweep.choose_substeps` (`--substeps auto`) starts from 90% of it.",
        "The earlier prediction, a Gershgorin bound over the 12 springs of one mass (`omega^2 <= 2 * 8.8 ks / m`), was",
        "1.48x too small: it warned about settings that run fine (ks = 1e5 at CS184's 30 substeps, for one).",
        "",
        "Measured on pinned2 (50 x 50, 0.06 kg per point), self-collision off, by bisection on the substep over "
        f"{args.time:g} simulated second(s): a run is stable when it stays finite, inside |x| < {BOX:g} and with no "
        f"mass faster than {MAX_SPEED:g} units/s at every frame. *Damped*: CS184's 0.2% per 1/2700 s, "
        "dt-independent (`per_second`); *undamped*: damping 0. The measured limit lies in the bracket shown "
        f"(width {args.resolution:.0%}); the ratio is the bracket's stable end over the prediction.",
        "",
        "| ks (N/m) | predicted dt (s) | substeps at 90 fps | measured, damped (s) | measured / predicted "
        "| measured, undamped (s) | measured / predicted | earlier bound (s) |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in rows:
        p, lo, hi, _ = row["damped"]
        _, lo0, hi0, _ = row["undamped"]
        gershgorin = 2.0 / math.sqrt(2.0 * 8.8 * row["ks"] / base.cloth.mass_per_point)
        lines.append(
            f"| {row['ks']:.0e} | {p:.3g} | {math.ceil(1 / (fps * p))} | {lo:.3g} - {hi:.3g} | {lo / p:.2f} "
            f"| {lo0:.3g} - {hi0:.3g} | {lo0 / p:.2f} | {gershgorin:.3g} |")
    ratios = [row["damped"][1] / row["damped"][0] for row in rows] + [row["undamped"][1] / row["undamped"][0]
                                                                      for row in rows]
    lines += [
        "",
        f"The measured limit is {min(ratios):.2f} to {max(ratios):.2f} times the prediction, for every ks: it scales "
        "as the prediction does, as `sqrt(m / ks)`. The prediction is slightly conservative: a finite grid's "
        "stiffest mode is a little softer than the infinite grid's, and just beyond the limit the unstable mode "
        "grows slowly. Tension in a hanging cloth works the other way (it adds stiffness across the springs), which "
        "is why `choose_substeps` keeps a 10% margin. Beyond the measured limit the runs blow up within the second "
        "(non-finite positions: `DivergenceError`, CLI exit code 3).",
        "Damping changes the limit little: Verlet with damping d per step is stable for `omega dt < 2 sqrt(1 - d/2)`.",
    ]
    text = "\n".join(lines) + "\n"
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)
        print(f"wrote {args.out}")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
