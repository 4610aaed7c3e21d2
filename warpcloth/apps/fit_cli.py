"""``warpcloth fit``: fit scene parameters to a target motion from the command line.

    warpcloth fit SCENE --target TARGET.usda --params ks,damping [--frames F] [--out fitted.json] [--report r.json]

Prints one line per accepted step, then the fitted values; writes the fitted scene (a valid scene JSON with the
recovered values) and a JSON report. A target written by warpcloth keeps the scene that produced it, and then the
report also gives the relative error of every fitted value against it.
"""

from __future__ import annotations

import json
import math
import os

from .errors import MAX_FRAMES, Activity, BadInput, check_outputs, error_message, fail, integer, number

__all__ = ["add_fit_arguments", "add_fit_command", "run_fit"]


def add_fit_command(subparsers) -> None:
    """Adds the ``fit`` subcommand to ``subparsers`` (the object ``add_subparsers`` returns)."""
    p = subparsers.add_parser("fit", help="fit material parameters of a scene to a target motion",
                              description="Fit ks, damping, density or friction of a scene so that its simulation "
                                          "matches a target motion (a USD stage, e.g. one written by "
                                          "'warpcloth simulate').")
    add_fit_arguments(p)


def add_fit_arguments(parser) -> None:
    """Adds the arguments of ``warpcloth fit`` to ``parser`` and makes :func:`run_fit` its command."""
    from .cli import scene_help

    parser.add_argument("scene", help=scene_help("the starting point of the fit"))
    parser.add_argument("--target", required=True,
                        help="target motion: a USD stage (.usda/.usd/.usdc) with one point-based mesh of the scene's "
                             "point count, or a .npy array (F+1, N, 3)")
    parser.add_argument("--params", default="ks,damping",
                        help="comma-separated parameters to fit among ks, damping, density, friction, "
                             "sphere_friction, plane_friction (default ks,damping)")
    parser.add_argument("--frames", type=integer(1, MAX_FRAMES, "a frame count"), default=None,
                        help="horizon in frames (default: the target's last)")
    parser.add_argument("--initial", default=None,
                        help="starting values overriding the scene's, e.g. ks=2500,damping=0.4")
    parser.add_argument("--out", default=None, help="write the fitted scene JSON here")
    parser.add_argument("--report", default=None, help="write a JSON report (values, loss, history) here")
    parser.add_argument("--device", default="cpu", help="Warp device (default cpu)")
    parser.add_argument("--precision", choices=("float32", "float64"), default="float32")
    parser.add_argument("--max-iterations", type=integer(1, 1_000_000, "an iteration count"), default=50,
                        help="iterations of the last stage (default 50)")
    parser.add_argument("--time-limit", type=number(0.0, strict=True, what="a number of seconds"), default=None,
                        help="seconds after which no new step starts")
    parser.add_argument("--no-curriculum", action="store_true", help="fit the full horizon from the start")
    parser.add_argument("--truncate", default="auto",
                        help="substeps each loss term is differentiated back through: auto (default: one frame "
                             "for scenes with a plane), none (exact gradient), or a number")
    parser.add_argument("--checkpoint", default="auto",
                        help="substeps per taped segment: auto (default), sqrt, none, or a number")
    parser.set_defaults(run=run_fit)


def run_fit(args) -> int:
    """Runs ``warpcloth fit``; returns the exit code (0 done, 2 bad input, 3 diverged)."""
    from ..diff.fit import fit
    from ..diff.loss import load_target
    from ..diff.params import resolve_parameters
    from ..scene import load_scene
    from .cli import EXIT_OK

    activity = _activity(args)
    try:
        # A fit must never overwrite what it reads: its scene, its target, or one of its outputs with the other.
        scene_file = args.scene if os.path.isfile(args.scene) else None
        check_outputs({"--out": args.out, "--report": args.report}, {"the scene": scene_file, "--target": args.target})
        scene = load_scene(args.scene)
        params = resolve_parameters(scene, args.params)
        initial = _parse_initial(args.initial)
        checkpoint = _parse_checkpoint(args.checkpoint, "--checkpoint")
        truncate = _parse_checkpoint(args.truncate, "--truncate")
        if truncate == "sqrt":
            raise ValueError("--truncate must be auto, none or a number of substeps")
        if args.frames is not None and args.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {args.frames}")
        truth_scene = None
        activity.at(f"reading {args.target}")
        if args.target.lower().endswith(".npy"):
            target = load_target(_load_npy(args.target), scene.cloth.num_points)
        else:
            from .render_cli import read_stage

            trajectory = read_stage(args.target, num_points=scene.cloth.num_points)
            target = load_target(trajectory, scene.cloth.num_points)
            truth_scene = trajectory.scene  # what a stage written by warpcloth was simulated from
    except (BadInput, ValueError, OSError) as e:
        return fail(error_message(e))
    activity.will_write(args.out, args.report)

    def show(info) -> None:
        activity.at(f"fitting, stage {info['stage']} of {info['stages']}", info["iteration"], unit="step")
        values = "  ".join(f"{n} {v:.6g}" for n, v in info["params"].items())
        print(f"stage {info['stage']}/{info['stages']} ({info['frames']} frames)  step {info['iteration']:3d}  "
              f"loss {info['loss']:.4e}  {values}  [{info['elapsed_s']:.1f} s]", flush=True)

    try:
        result = fit(scene, target, [p.name for p in params], frames=args.frames, device=args.device,
                     precision=args.precision, initial=initial, max_iterations=args.max_iterations,
                     time_limit=args.time_limit, curriculum=None if args.no_curriculum else "auto",
                     checkpoint=checkpoint, truncate=truncate, progress=show)
    except ValueError as e:
        return fail(error_message(e))

    # A shipped scene (given by name, see load_scene) is recorded by its name.
    scene_path = os.path.abspath(args.scene) if os.path.isfile(args.scene) else scene.source
    report = {"scene": scene_path, "target": os.path.abspath(args.target),
              "device": args.device, "precision": args.precision, **result.to_dict()}
    print(f"{result.stop_reason} after {result.evaluations} rollouts in {result.wall_time:.1f} s; "
          f"loss {result.loss:.4e} over {result.frames} frames")
    if truth_scene is not None:
        truth = {p.name: p.value(truth_scene) for p in params}
        report["target_scene_values"] = truth
        report["relative_error"] = {n: result.params[n] / truth[n] - 1.0 if truth[n] else None for n in truth}
    for p in params:
        line = f"  {p.name} = {result.params[p.name]:.6g} {p.unit}".rstrip()
        line += f"  (started at {result.initial[p.name]:.6g}"
        if truth_scene is not None:
            line += f"; the target's scene has {truth[p.name]:.6g}"
        print(line + ")")
        left, sigma = result.remaining[p.name], result.uncertainty[p.name]
        if math.isfinite(left) and left > max(3.0 * sigma, 1e-3 * abs(result.params[p.name])):
            # The noise-based uncertainty would understate the error of a search that stopped short (by more than
            # 0.1%: against a noise-free target a converged fit's residual, and so its uncertainty, is rounding).
            unit = f" {p.unit}" if p.unit else ""
            print(f"    short of the minimum: the Gauss-Newton step left is {left:.3g}{unit}, beyond the "
                  f"uncertainty from the residual ({sigma:.3g}{unit})")
    for path, data in ((args.out, result.scene.to_dict()), (args.report, report)):
        if path is not None:
            activity.at(f"writing {path}")
            _write_json(path, data)
            activity.wrote(path)
            print(f"wrote {path}")
    return EXIT_OK


def _load_npy(path: str):
    import numpy as np

    try:
        return np.load(path)  # no pickles: a target is numbers, and a pickle could run code
    except FileNotFoundError:
        raise BadInput(f"--target {path}: no such file") from None
    except (ValueError, OSError, EOFError) as e:
        raise BadInput(f"--target {path}: not a NumPy .npy array of positions ({error_message(e)})") from None


def _parse_initial(text: str | None) -> dict[str, float]:
    if not text:
        return {}
    out = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--initial expects name=value pairs separated by commas, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"--initial {name.strip()}: {value!r} is not a number") from None
    return out


def _parse_checkpoint(text: str, option: str):
    if text in ("auto", "sqrt"):
        return text
    if text == "none":
        return None
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"{option} must be auto, none or a number of substeps, got {text!r}") from None
    if value < 1:
        raise ValueError(f"{option} must be >= 1 substeps, got {value}")
    return value


def _write_json(path: str, data) -> None:
    from ..atomic import atomic_output

    # Whole or not at all: a failure or an interrupt never leaves a half-written file or a temporary one.
    with atomic_output(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2)
        f.write("\n")


def _activity(args) -> Activity:
    # main() puts one in the arguments; a command run on its own (from a test, say) gets a fresh one.
    activity = getattr(args, "activity", None)
    return activity if activity is not None else Activity()
