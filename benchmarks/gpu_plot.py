"""Plots of the GPU results (docs/gpu/*.json from ``benchmarks.gpu_speed --out``) for docs/benchmarks.md.

Run: ``python -m benchmarks.gpu_plot [--speed docs/gpu/h100.json] [--peers docs/gpu/h100-newton.json]
[--out docs/gpu/h100.png]``. Left: ms per step against the number of masses for each step form, with the bandwidth
floor measured in that run and 3x the floor (the target). Right: simulated seconds per wall second of warpcloth and
Newton's solvers on the same grids (from the run that timed both).
"""

from __future__ import annotations

import argparse
import json


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", default="docs/gpu/h100.json")
    parser.add_argument("--peers", default="docs/gpu/h100-newton.json")
    parser.add_argument("--out", default="docs/gpu/h100.png")
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(args.speed) as f:
        speed = json.load(f)
    with open(args.peers) as f:
        peers = json.load(f)
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.6))
    series = {}
    for row in speed["grids"]:
        kind = ("with self-collision" if row["self_collision"]
                else "two passes" if row["grid_passes"] else "one kernel per stage")
        series.setdefault((row["cloth"], kind), []).append((row["grid"] ** 2, row["ms_per_step"], row["floor_ms"]))
    for (cloth, kind), points in sorted(series.items()):
        points.sort()
        left.plot([p[0] for p in points], [p[1] for p in points], "o-" if cloth == "plane" else "s--",
                  label=f"{'flat' if cloth == 'plane' else 'vertical'} cloth, {kind}")
    floor = sorted({(p[0], p[2]) for pts in series.values() for p in pts})
    left.plot([p[0] for p in floor], [p[1] for p in floor], "k:", label="bandwidth floor (48 B/mass)")
    left.plot([p[0] for p in floor], [3 * p[1] for p in floor], "k-.", label="3x the floor (target)")
    left.set(xscale="log", yscale="log", xlabel="masses", ylabel="ms per step",
             title=f"{speed['gpu']}, copy bandwidth {speed['copy_bandwidth_gbs']:.0f} GB/s")
    left.legend(fontsize=7)
    ours = {}  # the fastest of our forms on each grid, with and without self-collision
    for r in peers["grids"]:
        if r["cloth"] == "plane" and (r["grid_passes"] or r["self_collision"]):
            key = (r["grid"], r["self_collision"])
            ours[key] = max(ours.get(key, 0.0), r["sim_s_per_wall_s"])
    labels, values, colours = [], [], []
    for r in peers["newton"]:
        if "error" in r:
            continue
        name = f"{r['grid']}^2 {r['solver'].upper()}{' +contact' if r['self_contact'] else ''}"
        labels += [f"{name}\nNewton", f"{name}\nwarpcloth"]
        values += [r["sim_s_per_wall_s"], ours[(r["grid"], r["self_contact"])]]
        colours += ["tab:grey", "tab:blue"]
    right.bar(range(len(values)), values, color=colours)
    right.set_xticks(range(len(values)), labels, fontsize=6, rotation=90)
    right.set(yscale="log", ylabel="simulated s per wall s", title="against Newton 1.8 on the same card")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
