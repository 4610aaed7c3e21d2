"""``warpcloth bench accuracy``: the speed-against-error sweep of the CS184 scenes, written as JSON, Markdown and PNG.

Wire-up: the ``bench`` subcommand's subparsers get ``add_bench_arguments(subparsers)``; the parsed arguments run
through ``args.run(args)`` (that is :func:`run_bench`). ``benchmarks/accuracy.py`` runs the same sweep as a script.
"""

from __future__ import annotations

import os
import sys
import time

from ..errors import Activity, BadInput, check_out_folder, error_message, fail, integer, number
from ..machine import cpu_name as _cpu_name

__all__ = ["add_bench_arguments", "run_bench"]

CS184_SCENES = ("pinned2", "pinned4", "plane", "sphere", "selfCollision")


def _int_list(text: str) -> tuple[int, ...]:
    import argparse

    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected integers >= 1, got {text!r}")
    return values


def _float_list(text: str) -> tuple[float, ...]:
    import argparse

    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or min(values) <= 0:
        raise argparse.ArgumentTypeError(f"expected numbers > 0, got {text!r}")
    return values


def _precision_list(text: str) -> tuple[str, ...]:
    import argparse

    values = tuple(v.strip() for v in text.split(",") if v.strip())
    unknown = [v for v in values if v not in ("float32", "float64")]
    if not values or unknown:
        raise argparse.ArgumentTypeError(f"expected float32, float64 or float32,float64, got {text!r}")
    return values


def add_bench_arguments(subparsers) -> None:
    """Adds the ``accuracy`` parser to the ``bench`` subcommand's subparsers."""
    from .sweep import DEFAULT_SUBSTEPS, REFERENCE_SUBSTEPS, REST_TIME, SAMPLE_TIMES

    p = subparsers.add_parser(
        "accuracy", help="error against wall time of the CS184 scenes at a range of substep counts",
        description="Simulate each scene at a range of substep counts per frame, in float32 and float64, and "
                    "measure the position error against a converged float64 reference of the same physics "
                    "(dt-independent damping) at fixed simulated times, with the wall time per simulated "
                    "second. Writes accuracy.json, accuracy.md and accuracy.png into --out. The default sweep "
                    "takes about 20 minutes on one CPU core.")
    p.add_argument("--scenes", nargs="+", default=list(CS184_SCENES), metavar="SCENE",
                   help="shipped scene names or scene JSON files (default: the five CS184 scenes)")
    p.add_argument("--substeps", type=_int_list, default=DEFAULT_SUBSTEPS, metavar="S1,S2,...",
                   help=f"substep counts per frame (default: {','.join(map(str, DEFAULT_SUBSTEPS))})")
    p.add_argument("--precisions", type=_precision_list, default=("float32", "float64"),
                   metavar="P1,P2", help="float32, float64 or both (default)")
    p.add_argument("--times", type=_float_list, default=SAMPLE_TIMES, metavar="T1,T2,...",
                   help=f"sample times in seconds (default: {','.join(f'{t:g}' for t in SAMPLE_TIMES)})")
    p.add_argument("--rest-time", type=number(0.0, strict=True, what="a time in seconds"), default=REST_TIME,
                   help=f"the late sample time reported as rest, seconds (default {REST_TIME:g})")
    p.add_argument("--reference-substeps", type=integer(2, 10_000_000, "a substep count"), default=REFERENCE_SUBSTEPS,
                   help=f"substeps per frame of the float64 reference (default {REFERENCE_SUBSTEPS})")
    p.add_argument("--device", default="cpu", help="Warp device (default cpu)")
    p.add_argument("--jobs", type=integer(1, 1024, "a number of processes"), default=1,
                   help="runs in parallel, one process each (default 1)")
    p.add_argument("--out", default="docs", help="folder of accuracy.json, accuracy.md, accuracy.png (default docs)")
    p.add_argument("--no-plot", action="store_true", help="skip the matplotlib plot")
    p.set_defaults(run=run_bench)


def _resolve_scene(name: str):
    from importlib.resources import files

    from ...scene import load_scene

    if os.path.exists(name):
        return os.path.splitext(os.path.basename(name))[0], load_scene(name)
    shipped = files("warpcloth.scenes") / f"{name}.json"
    if not shipped.is_file():
        from ...scene import SceneError

        raise SceneError(f"{name}: neither a scene file nor a shipped scene (shipped: {', '.join(CS184_SCENES)})")
    return name, load_scene(shipped)


def _quiet_warp() -> None:
    import warp as wp

    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING  # no module-load lines between the progress lines


def _init_worker() -> None:
    import signal

    import warp as wp

    # Ctrl-C reaches the whole process group: the main process alone handles it (it ends the workers), so that
    # the workers print no traceback of their own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _quiet_warp()
    wp.init()


def run_bench(args) -> int:
    """Runs the sweep described by the parsed ``args`` and writes its outputs; returns the exit code."""
    import platform

    import warp as wp

    from .report import write_all
    from .sweep import SweepSettings, sweep

    activity = getattr(args, "activity", None) or Activity()
    try:
        if args.reference_substeps < 2 * max(args.substeps):
            raise BadInput(f"--reference-substeps {args.reference_substeps} must be at least twice the largest of "
                           f"--substeps ({max(args.substeps)})")
        names = ["accuracy.json", "accuracy.md"] + ([] if args.no_plot else ["accuracy.png"])
        paths = [os.path.join(args.out, name) for name in names]
        check_out_folder(args.out, {f"--out {args.out}: {os.path.basename(p)}:": p for p in paths})
        scenes = dict(_resolve_scene(name) for name in args.scenes)
    except (BadInput, ValueError, OSError) as e:  # SceneError is a ValueError
        return fail(error_message(e))
    settings = SweepSettings(substeps=tuple(args.substeps), precisions=tuple(args.precisions),
                             times=tuple(args.times), rest_time=args.rest_time,
                             reference_substeps=args.reference_substeps, device=args.device)
    _quiet_warp()
    wp.init()
    start = time.perf_counter()

    def progress(line: str) -> None:
        print(f"[{time.perf_counter() - start:7.1f} s] {line}", file=sys.stderr, flush=True)

    activity.will_write(*paths)
    activity.at("sweeping")
    if args.jobs > 1:
        import multiprocessing

        # Compile every kernel once here, so that the workers find them in the kernel cache.
        from .sweep import run_samples

        for scene in scenes.values():
            for precision in settings.precisions:
                run_samples(scene.with_simulation(damping_mode="per_second"), 30, precision, [1], args.device)
        # A multiprocessing pool rather than concurrent.futures: leaving its block on an interrupt terminates the
        # workers at once, where an executor would wait for the runs under way.
        with multiprocessing.get_context("spawn").Pool(args.jobs, initializer=_init_worker) as pool:
            result = sweep(scenes, settings, progress=progress, map_fn=pool.imap)
    else:
        result = sweep(scenes, settings, progress=progress)
    result["meta"] = {
        "machine": f"{_cpu_name()} ({os.cpu_count()} logical CPUs, {args.jobs} job(s))",
        "warp": wp.__version__,
        "python": platform.python_version(),
        "elapsed_s": time.perf_counter() - start,
    }
    command = "warpcloth bench accuracy " + " ".join(_command_line(args))
    activity.at(f"writing the reports into {args.out}")
    paths = write_all(args.out, result, command=command.strip(), plot=not args.no_plot)
    print("wrote " + ", ".join(paths))
    return 0


def _command_line(args) -> list[str]:
    from .sweep import DEFAULT_SUBSTEPS, REFERENCE_SUBSTEPS, REST_TIME, SAMPLE_TIMES

    out = []
    if list(args.scenes) != list(CS184_SCENES):
        out += ["--scenes", *args.scenes]
    if tuple(args.substeps) != DEFAULT_SUBSTEPS:
        out += ["--substeps", ",".join(map(str, args.substeps))]
    if tuple(args.times) != SAMPLE_TIMES:
        out += ["--times", ",".join(f"{t:g}" for t in args.times)]
    if args.rest_time != REST_TIME:
        out += ["--rest-time", f"{args.rest_time:g}"]
    if args.reference_substeps != REFERENCE_SUBSTEPS:
        out += ["--reference-substeps", str(args.reference_substeps)]
    if args.jobs != 1:
        out += ["--jobs", str(args.jobs)]
    out += ["--out", args.out]
    return out
