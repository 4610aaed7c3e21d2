"""The accuracy sweep's outputs: a JSON file, a Markdown report with the tables and the advice, and a plot.

All three are written from the dictionary :func:`warpcloth.apps.accuracy.sweep.sweep` returns; matplotlib is imported only
for the plot.
"""

from __future__ import annotations

import json
import math
import os
import platform

from ...atomic import atomic_output
from ...stability import PrecisionError, check_precision
from .sweep import CS184_DEFAULT

__all__ = ["recommend", "write_json", "write_markdown", "write_plot"]

TOLERANCES = (1e-2, 3e-3, 1e-3, 3e-4, 1e-4)  # scene units (metres in the CS184 scenes)


def write_json(path: str, result: dict) -> None:
    # Each report is written whole or not at all (atomic_output): an interrupt never leaves half of one.
    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=1, allow_nan=True)
        f.write("\n")


def chaotic_times(scene: dict) -> list[str]:
    """Sample times at which pointwise errors do not converge: the chaotic part of a scene's motion.

    Converging errors fall in proportion to dt (first order): over the sweep's range of substeps they fall by an
    order of magnitude or more. Where the float64 runs' errors fall by less than 4x from the coarsest stable run
    to the finest, the motion is too sensitive for mass-by-mass comparison: pointwise errors measure which way
    folds fell, not accuracy.
    """
    out = []
    runs = [r for r in scene["runs"] if r["precision"] == "float64" and r["status"] == "ok" and not r.get("forced")]
    for label in scene["reference"]["self"]:
        errs = [r["errors"][label]["rms"] for r in sorted(runs, key=lambda r: r["substeps"]) if label in r["errors"]]
        if len(errs) >= 2 and min(errs[1:]) > 0.25 * errs[0]:
            out.append(label)
    return out


def worst_error(run: dict, measure: str = "rms", times: list[str] | None = None) -> float:
    """The run's largest error over the sample times (all of them by default); inf for a failed or forced run."""
    if run["status"] != "ok" or run.get("forced"):
        return math.inf
    values = [e[measure] for label, e in run["errors"].items() if times is None or label in times]
    return max(values) if values else math.inf


def recommend(result: dict, tolerance: float, times: list[str] | None = None) -> dict[str, dict | None]:
    """Per scene, the cheapest run whose error stays under ``tolerance`` at the given sample times (all by
    default): the RMS error where pointwise errors converge, the chamfer shape error at the times
    :func:`chaotic_times` flags. Cheapest means fewest substeps, float32 before float64: a step costs the same at
    any substep count, and measured wall times differ between the precisions by less than their noise."""
    out: dict[str, dict | None] = {}
    for name, scene in result["scenes"].items():
        chaos = chaotic_times(scene)
        labels = times or result["times"]

        def worst(run: dict) -> float:
            if run["status"] != "ok" or run.get("forced"):
                return math.inf
            values = [run["errors"][t]["chamfer" if t in chaos else "rms"] for t in labels if t in run["errors"]]
            return max(values) if len(values) == len(labels) else math.inf

        ok = [r for r in scene["runs"] if worst(r) <= tolerance]
        out[name] = min(ok, key=lambda r: (r["substeps"], r["precision"] != "float32")) if ok else None
    return out


# Measured beyond the sweep (tests/test_accuracy.py has none of it; rerun with run_samples(..., force=True)).
FLOAT32_NOTE = (
    "Further, with the check skipped (pinned2, 50 x 50, float32 against float64 at the same substeps, RMS at 3 s): "
    "240 substeps 4.0e-4, 480 9.3e-4, 960 2.2e-3. The rounding error grows in proportion to the substep count "
    "while the float64 error falls (1.4e-3 at 240, about 3e-4 at 480), so float32 stops improving between 240 and "
    "480 substeps; the refusal from 202 on keeps float32 where more substeps still pay, and float32 never freezes "
    "or drifts there: below the refusal its error is that of float64 within the sensitivity of the folds."
)

# What the numbers of a scene mean, where the model itself explains them (measured in the sweep and in
# tests/test_hard_cases.py; see the per-scene tables).
SCENE_NOTES = {
    "plane": (
        "The flat cloth falls as one and lands at about 0.75 s (the damping limits the fall to 1.8 m/s). CS184 "
        "puts a crossing mass 1e-4 above the plane, which Verlet turns into an upward speed of (1 - friction) "
        "1e-4 / dt; with that offset fixed in distance the contact bounced harder at more substeps (0.9 m at 960) "
        "and nothing converged after landing. warpcloth scales the offset with dt (CS184's 1e-4 exactly at 30 "
        "substeps), so every run models the same contact and the errors after landing stay at the reference's "
        "own spread (a sub-millimetre hop that is the same at every substep count). Before landing the errors "
        "fall at first order."
    ),
    "selfCollision": (
        "Chaotic from the first contact: the cloth's bottom edge starts on the plane, and the falling cloth "
        "buckles and folds one way or another. Pointwise errors "
        "are at the reference's spread at every time; so is the shape error late in the fall."
    ),
    "sphere": (
        "First order until the cloth drapes; the late errors fall slowly and unevenly: the corners pick a fold "
        "side, and the sphere rule keeps (1 - friction) of a touching mass's step displacement at every substep, "
        "so the friction per second grows with the substep count (as per-step damping would) and the limit is a "
        "cloth that sticks where it touches."
    ),
    "pinned4": (
        "During the first sag (0.5 s) the errors of 30 to 240 substeps are alike, 7 to 11 mm: the middle, held "
        "up by Provot's stretch limit, buckles sensitively. The resting shape converges at first order."
    ),
    "pinned2": (
        "First order at 0.1 s; while Provot's stretch limit holds the swinging cloth (0.5 s on) convergence is "
        "slower, about half order from 60 substeps on."
    ),
}


def _fmt(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}g}" if abs(x) >= 0.01 or x == 0 else f"{x:.{digits - 1}e}"


def _setting(run: dict | None) -> str:
    if run is None:
        return "not reached"
    return f"{run['substeps']} {run['precision']} ({_fmt(run['wall_s_per_simulated_s'])} s/s)"


def _refusal_substeps(scale: float = 1.0, g: float = 9.8, fps: float = 90.0) -> int:
    """Smallest substep count float32 refuses for a cloth with coordinates up to ``scale`` (check_precision)."""
    import numpy as np

    from ...scene import parse_scene

    base = {"cloth": {"width": 1, "height": 1, "num_width_points": 2, "num_height_points": 2, "thickness": 0.01,
                      "orientation": 0, "enable_structural": True, "enable_shearing": True, "enable_bending": True,
                      "damping": 0.2, "density": 150, "ks": 5000},
            "simulation": {"gravity": [0, -g, 0], "frames_per_sec": fps}}
    lo, hi = 1, 1 << 16
    positions = np.array([[scale, 0.0, 0.0]])
    while hi - lo > 1:  # the refusal is monotone in the substep count
        mid = (lo + hi) // 2
        base["simulation"]["simulation_steps"] = mid
        try:
            check_precision(parse_scene(base), "float32", positions)
            lo = mid
        except PrecisionError:
            hi = mid
    return hi


def write_markdown(path: str, result: dict, plot_name: str | None = "accuracy.png", command: str = "") -> None:
    s = result["settings"]
    times = result["times"]
    lines: list[str] = []
    add = lines.append
    add("# Speed against error")
    add("")
    meta = result.get("meta", {})
    add(f"Produced by `{command or 'warpcloth bench accuracy'}` on {meta.get('machine', platform.machine())} "
        f"(device `{s['device']}`, warp {meta.get('warp', '?')}), in {_fmt(meta.get('elapsed_s', math.nan) / 60)} "
        "min. Wall times are of that machine, one process per run.")
    add("")
    add("## What is measured")
    add("")
    add(f"Each CS184 scene is simulated at {', '.join(str(v) for v in s['substeps'])} substeps per frame (90 "
        f"frames per second), in {' and '.join(s['precisions'])}, and compared with a converged reference of the "
        f"same physics: float64 at {s['reference_substeps']} substeps. Every run uses dt-independent damping "
        "(`damping_mode: per_second`: CS184's 0.2% per step at 1/2700 s, rescaled so that the decay per second is "
        "the same at every substep count), so that every run models the same material; in CS184's own `per_step` "
        "mode a change of substeps is also a change of damping. The errors are of the positions (scene units, "
        f"metres in these scenes) at {', '.join(times)}:")
    add("")
    add("- **rms**: root mean square over the masses of the distance of each mass from itself in the reference;")
    add("  **max**: the largest such distance;")
    add("- **chamfer**: the RMS distance from each mass to the nearest mass of the other cloth, both ways; it "
        "ignores which mass is where and compares shapes;")
    add("- **rounding** (float32 only): float32 against float64 at the same substeps, the rounding error alone.")
    add("")
    add(f"How converged the reference is: it is also run at {s['reference_substeps'] // 2} substeps; that "
        "difference (the reference's *spread*) is shown with each scene. Errors far above it are resolved. "
        "The solver's error is first order in dt (Verlet with damping on the backward-difference velocity, and "
        "the per-step Provot, collision and friction corrections), so the spread is about the reference's own "
        "error, and errors of the finest runs are understated by up to "
        f"{_fmt(100 * max(s['substeps']) / s['reference_substeps'], 2)}%.")
    add("")
    add("*Wall s/s* is the wall time per simulated second: the time of the stepping (set-up and compilation "
        "excluded) divided by the simulated time.")
    add("")

    # --- advice ---
    add("## Which setting to pick")
    add("")
    names = list(result["scenes"])
    rest = times[-1]
    for title, labels in ((f"the resting shape (error at {rest})", [rest]),
                          ("the whole motion (worst error over the sample times)", None)):
        add(f"For {title}: the cheapest setting whose error stays under the tolerance (the RMS error; the "
            "chamfer shape error at the times a scene's motion is chaotic), with its wall time per simulated "
            "second:")
        add("")
        add("| tolerance (scene units) | " + " | ".join(names) + " |")
        add("| --- | " + " | ".join("---" for _ in names) + " |")
        for tol in TOLERANCES:
            rec = recommend(result, tol, labels)
            add(f"| {tol:g} | " + " | ".join(_setting(rec[n]) for n in names) + " |")
        add("")
    default = {}
    for name, scene in result["scenes"].items():
        for r in scene["runs"]:
            if (r["substeps"], r["precision"]) == CS184_DEFAULT:
                default[name] = r
    if default:
        add("CS184's default (30 substeps, float32) has, at rest / at worst over the sample times (RMS): " + "; ".join(
            f"{n} {_fmt(r['errors'].get(rest, {}).get('rms'))} / {_fmt(worst_error(r))}"
            for n, r in default.items()) + ".")
        add("")
    add(_advice(result))
    add("")

    # --- float32 ---
    add("## float32: where it stops being trustworthy")
    add("")
    refuse = _refusal_substeps()
    add(f"warpcloth carries each mass's step displacement separately from its position, so float32 keeps the "
        "gravity increment `g dt^2` until the position itself can no longer take it: `check_precision` refuses "
        "float32 when one step of gravity is below a quarter of float32's spacing at the cloth's largest "
        f"coordinate. For the CS184 scenes (coordinates up to 1, g = 9.8, 90 fps) that is from {refuse} substeps "
        "per frame on (`PrecisionError`, CLI exit code 2): the sweep's float32 runs above that are *refused*. "
        "The rounding error (float32 against float64 at the same substeps), RMS / max:")
    add("")
    f32 = {n: {r["substeps"]: r for r in sc["runs"] if r["precision"] == "float32" and not r.get("forced")}
           for n, sc in result["scenes"].items()}
    forced = {n: {r["substeps"]: r for r in sc["runs"] if r.get("forced")} for n, sc in result["scenes"].items()}
    counts = sorted({k for runs in f32.values() for k in runs})
    rest = times[-1]
    add("| substeps | " + " | ".join(f"{n}, at {rest}" for n in f32) + " |")
    add("| ---: | " + " | ".join("---:" for _ in f32) + " |")
    for k in counts:
        cells = []
        for name, runs in f32.items():
            r = runs.get(k)
            if r is None:
                cells.append("")
                continue
            if r["status"] == "refused" and k in forced[name]:
                fr = forced[name][k]
                e = fr["rounding"].get(rest) if fr["status"] == "ok" else None
                cells.append("refused; forced: " + (f"{_fmt(e['rms'])} / {_fmt(e['max'])}" if e else fr["status"]))
            elif r["status"] != "ok":
                cells.append(r["status"])
            else:
                e = r["rounding"].get(rest)
                cells.append(f"{_fmt(e['rms'])} / {_fmt(e['max'])}" if e else "-")
        add(f"| {k} | " + " | ".join(cells) + " |")
    add("")
    if any(forced.values()):
        add("*Forced*: the refused setting run anyway with the check skipped, to show what the refusal prevents "
            "(never recommended).")
        add("")
    add(_float32_advice(result))
    add("")
    add(FLOAT32_NOTE)
    add("")

    # --- plot ---
    if plot_name:
        add("## Plot")
        add("")
        add(f"![Error against wall time per simulated second]({plot_name})")
        add("")
        add("One curve per scene and precision, one point per substep count (more substeps: further right); the "
            "top row is the pointwise RMS error, the bottom row the chamfer shape error, one column per sample "
            "time; stars mark CS184's default, 30 substeps in float32; dotted lines the reference's spread. The "
            "wall time of a point is a straight-line fit `a + b * substeps` to the measured times of its curve "
            "(the measured times, in the tables, scatter with the machine's load).")
        add("")

    # --- per scene ---
    add("## Per scene")
    for name, scene in result["scenes"].items():
        ref = scene["reference"]
        chaos = chaotic_times(scene)
        add("")
        add(f"### {name}")
        add("")
        add(f"{scene['points']} masses; the predicted stability limit needs at least {scene['stable_substeps']} "
            f"substeps per frame. Reference spread (rms) " + ", ".join(
                f"{t} {_fmt(ref['self'].get(t, {}).get('rms'))}" for t in times)
            + "; the reference's fastest mass moves at " + ", ".join(
                f"{_fmt(ref['speed_max'][t])}" for t in times) + " units/s at those times (RMS speed "
            + ", ".join(f"{_fmt(ref['speed_rms'][t])}" for t in times) + ").")
        if chaos:
            add("")
            add(f"*Not converging* at {', '.join(chaos)}: the pointwise errors there fall by less than 4x over the "
                "whole range of substeps.")
        if name in SCENE_NOTES:
            add("")
            add(SCENE_NOTES[name])
        add("")
        add("| substeps | precision | wall s/s | " + " | ".join(f"{t} rms / max" for t in times)
            + " | " + " | ".join(f"{t} chamfer" for t in times) + " |")
        add("| ---: | --- | ---: | " + " | ".join("---:" for _ in times) + " | " + " | ".join("---:" for _ in times)
            + " |")
        for r in sorted(scene["runs"], key=lambda r: (r["precision"], r["substeps"], bool(r.get("forced")))):
            mark = " **(CS184)**" if (r["substeps"], r["precision"]) == CS184_DEFAULT else ""
            if r.get("forced"):
                mark = " (forced)"
            if r["status"] != "ok":
                what = "refused (float32 cannot represent the motion)" if r["status"] == "refused" else (
                    f"diverged at frame {r['diverged_frame']}")
                add(f"| {r['substeps']}{mark} | {r['precision']} | {_fmt(r['wall_s_per_simulated_s'])} | {what} |"
                    + " |" * (2 * len(times) - 1))
                continue
            cells = []
            for t in times:
                e = r["errors"].get(t)
                cells.append(f"{_fmt(e['rms'])} / {_fmt(e['max'])}" if e else "-")
            cells += [_fmt(r["errors"][t]["chamfer"]) if t in r["errors"] else "-" for t in times]
            add(f"| {r['substeps']}{mark} | {r['precision']} | {_fmt(r['wall_s_per_simulated_s'])} | "
                + " | ".join(cells) + " |")
    add("")
    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write("\n".join(lines))


def _advice(result: dict) -> str:
    """A paragraph of advice drawn from the numbers."""
    parts = []
    rest = result["times"][-1]
    chaotic = [n for n, sc in result["scenes"].items() if chaotic_times(sc)]
    steady = [n for n in result["scenes"] if n not in chaotic]
    for tol, what in ((1e-2, "1 cm"), (1e-3, "1 mm")):
        at_rest = recommend(result, tol, [rest])
        whole = recommend(result, tol)
        if steady:
            parts.append(f"To {what}: the resting shape needs " + "; ".join(
                f"{n} {_setting(at_rest[n])}" for n in steady) + "; the whole motion " + "; ".join(
                f"{n} {_setting(whole[n])}" for n in steady) + ".")
    if chaotic:
        parts.append(
            f"{', '.join(chaotic)}: no setting converges mass by mass (see the notes per scene); compare shapes "
            "(chamfer), and expect another fold pattern at another setting, or after any rounding.")
    ratios = []
    for n in steady:
        runs = {(r["precision"], r["substeps"]): r for r in result["scenes"][n]["runs"] if not r.get("forced")}
        for (p, k), r in runs.items():
            twin = runs.get(("float64", k))
            if p == "float32" and r["status"] == "ok" and twin and twin["status"] == "ok":
                ratios.append(worst_error(r) / max(worst_error(twin), 1e-300))
    if ratios:
        parts.append(f"Where float32 runs at all, its error is {min(ratios):.2f} to {max(ratios):.2f} times "
                     f"float64's at the same substeps in {', '.join(steady)}: pick float32 and the substep count, "
                     "and float64 only above float32's refusal or for a reference.")
    parts.append("More substeps cost wall time in proportion and buy accuracy at about first order (twice the "
                 "substeps, half the error) early in the motion, less once the stretch limit and contacts act. "
                 "`warpcloth simulate --substeps auto --tolerance T` picks the count for a scene from pilot runs "
                 "(`warpcloth.apps.accuracy.sweep.choose_substeps`).")
    return " ".join(parts)


def _float32_advice(result: dict) -> str:
    worst: dict[int, float] = {}
    for sc in result["scenes"].values():
        if chaotic_times(sc):
            continue
        for r in sc["runs"]:
            if r["precision"] == "float32" and r["status"] == "ok" and r["rounding"] and not r.get("forced"):
                worst[r["substeps"]] = max(worst.get(r["substeps"], 0.0),
                                           max(e["rms"] for e in r["rounding"].values()))
    if not worst:
        return ""
    counts = sorted(worst)
    text = ("Largest float32 rounding error (RMS over the masses, worst sample time, non-chaotic scenes) by "
            "substep count: " + ", ".join(f"{k}: {_fmt(worst[k])}" for k in counts) + ".")
    return text


def fitted_cost(runs: list[dict]):
    """Wall s per simulated s as a function of the substep count, ``a + b * S``, fitted to measured runs.

    The measured times scatter with the machine's load; the fit keeps the plot's curves in substep order while
    following the measurements (``a`` is the per-frame overhead, ``b`` the cost of a step's launches).
    """
    import numpy as np

    pts = [(r["substeps"], r["wall_s_per_simulated_s"]) for r in runs if r.get("wall_s_per_simulated_s")]
    if len(pts) < 2:
        return lambda s: dict(pts).get(s, math.nan)
    x, y = np.array(pts, dtype=float).T
    b, a = np.polyfit(x, y, 1)
    if a < 0.0:  # no negative overhead: refit through the origin
        a, b = 0.0, float((x @ y) / (x @ x))
    return lambda s: a + b * s


def write_plot(path: str, result: dict) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times = result["times"]
    names = list(result["scenes"])
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(2, len(times), figsize=(4.2 * len(times), 7.5), sharex=True, squeeze=False)
    for row, measure in enumerate(("rms", "chamfer")):
        for col, t in enumerate(times):
            ax = axes[row][col]
            for k, name in enumerate(names):
                scene = result["scenes"][name]
                colour = colours[k % len(colours)]
                for precision, style in (("float32", "-o"), ("float64", "--s")):
                    runs = [r for r in scene["runs"] if r["precision"] == precision and r["status"] == "ok"
                            and t in r["errors"] and not r.get("forced")]
                    runs.sort(key=lambda r: r["substeps"])
                    if not runs:
                        continue
                    cost = fitted_cost(runs)
                    x = [cost(r["substeps"]) for r in runs]
                    y = [max(r["errors"][t][measure], 1e-12) for r in runs]
                    ax.loglog(x, y, style, color=colour, ms=3.5, lw=1.2,
                              label=f"{name} {precision}" if row == 0 and col == 0 else None)
                    for r in runs:
                        if (r["substeps"], r["precision"]) == CS184_DEFAULT:
                            ax.loglog([cost(r["substeps"])], [max(r["errors"][t][measure], 1e-12)], "*",
                                      color="black", ms=11, zorder=5,
                                      label="CS184 default (30, float32)" if (row == col == 0 and k == 0) else None)
                spread = scene["reference"]["self"].get(t, {}).get(measure)
                if spread:
                    ax.axhline(spread, color=colour, ls=":", lw=0.8)
            ax.set_title(f"{measure} at {t}", fontsize=10)
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.grid(True, which="both", alpha=0.3)
            if row == 1:
                ax.set_xlabel("wall s per simulated s (fitted)")
            if col == 0:
                ax.set_ylabel(f"position error ({measure}, scene units)")
    fig.legend(loc="lower center", ncol=6, fontsize=8, frameon=False)
    fig.suptitle("warpcloth: error against wall time, per scene and precision (one point per substep count)")
    fig.tight_layout(rect=(0, 0.06, 1, 0.97))
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, dpi=110, format=os.path.splitext(path)[1][1:] or "png")
    finally:
        plt.close(fig)


def write_all(out_dir: str, result: dict, command: str = "", plot: bool = True) -> list[str]:
    """Writes accuracy.json, accuracy.md and (with matplotlib) accuracy.png into ``out_dir``; returns the paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = [os.path.join(out_dir, "accuracy.json"), os.path.join(out_dir, "accuracy.md")]
    write_json(paths[0], result)
    plot_name = None
    if plot:
        try:
            write_plot(os.path.join(out_dir, "accuracy.png"), result)
            plot_name = "accuracy.png"
            paths.append(os.path.join(out_dir, plot_name))
        except ImportError:
            pass
    write_markdown(paths[1], result, plot_name=plot_name, command=command)
    return paths

