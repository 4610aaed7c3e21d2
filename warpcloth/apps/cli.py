"""The ``warpcloth`` command line: simulate, render, study, fit and bench.

Exit codes: 0 success; 2 bad input (scene file, arguments, settings float32 cannot represent); 3 the simulation
diverged. Errors are one message on stderr, never a traceback, and no output file is left half-written.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors exit 2 too, with our prefix
        self.print_usage(sys.stderr)
        self.exit(EXIT_BAD_INPUT, f"warpcloth: error: {message}\n")


def progress_printer(label: str, stream=None):
    """A progress callback ``(done, total)`` that draws a bar on a terminal and stays silent otherwise."""
    stream = stream or sys.stderr
    if not stream.isatty():
        return None
    start = time.perf_counter()

    def show(done: int, total: int) -> None:
        width = 30
        filled = int(width * done / max(total, 1))
        rate = done / max(time.perf_counter() - start, 1e-9)
        stream.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames, {rate:.1f} frames/s")
        if done == total:
            stream.write("\n")
        stream.flush()

    return show


def _add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a scene and write an animated USD stage",
                       description="Simulate a CS184 scene file and write the cloth as an animated USD stage.")
    p.add_argument("scene", help="scene JSON file (CS184 format)")
    p.add_argument("--out", required=True, help="output stage: .usda (text), .usd or .usdc (binary crate)")
    p.add_argument("--frames", type=int, default=90, help="frames to simulate (default 90 = 1 s at 90 fps)")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:0 (default cpu)")
    p.add_argument("--substeps", default=None,
                   help="substeps per frame (default: the scene's simulation_steps, 30 for CS184 scenes), or 'auto': "
                        "the smallest stable count that keeps the position error under --tolerance")
    p.add_argument("--tolerance", type=float, default=1e-2,
                   help="position error (scene units) that --substeps auto must stay under (default 0.01)")
    p.add_argument("--precision", choices=("float32", "float64"), default="float32")
    p.set_defaults(run=_run_simulate)


def _run_simulate(args) -> int:
    from ..scene import load_scene
    from ..simulator import Simulator
    from ..stability import scene_warnings
    from ..usd import write_usd

    if args.frames < 0:
        return _bad_input(f"--frames must be >= 0, got {args.frames}")
    if os.path.splitext(args.out)[1].lower() not in (".usda", ".usd", ".usdc"):
        return _bad_input(f"--out {args.out}: the output must end in .usda, .usd or .usdc")
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        return _bad_input(f"--out {args.out}: the folder {out_dir} does not exist")
    scene = load_scene(args.scene)
    if args.substeps == "auto":
        from .accuracy.sweep import choose_substeps

        if not args.tolerance > 0:
            return _bad_input(f"--tolerance must be > 0, got {args.tolerance}")
        # The error estimate holds for a material that is the same at every substep count.
        scene = scene.with_simulation(damping_mode="per_second")
        horizon = min(1.0, max(args.frames, 1) / scene.simulation.frames_per_sec)
        try:
            steps = choose_substeps(scene, args.tolerance, precision=args.precision, horizon=horizon,
                                    device=args.device)
        except ValueError as e:
            return _bad_input(f"--substeps auto: {e}")
        print(f"--substeps auto: {steps} substeps per frame keep the error under {args.tolerance:g}", file=sys.stderr)
        scene = scene.with_simulation(simulation_steps=steps)
    elif args.substeps is not None:
        try:
            steps = int(args.substeps)
        except ValueError:
            return _bad_input(f"--substeps must be an integer >= 1 or 'auto', got {args.substeps!r}")
        if steps < 1:
            return _bad_input(f"--substeps must be >= 1, got {steps}")
        scene = scene.with_simulation(simulation_steps=steps)
    for warning in scene_warnings(scene):
        print(f"warpcloth: warning: {warning}", file=sys.stderr)
    sim = Simulator(scene, device=args.device, precision=args.precision)
    start = time.perf_counter()
    trajectory = sim.rollout(args.frames, progress=progress_printer("simulating"))
    elapsed = time.perf_counter() - start
    write_usd(args.out, scene, trajectory,
              metadata={"device": str(sim.device), "precision": args.precision, "frames": args.frames})
    steps = args.frames * scene.simulation.simulation_steps
    per_step = f", {elapsed / steps * 1e3:.3f} ms per step" if steps else ""
    print(f"wrote {args.out}: {args.frames} frames of {scene.cloth.num_points} masses in {elapsed:.2f} s{per_step}")
    return EXIT_OK


def _bad_input(message: str) -> int:
    print(f"warpcloth: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


# Subcommands that live with their features: (module, function adding the subparser). Imported when the parser is
# built, but each module keeps its heavy imports (moderngl, pxr) inside the functions that run the command.
_FEATURE_COMMANDS: tuple[tuple[str, str], ...] = (
    (".render_cli", "add_render_command"),
    (".render_cli", "add_study_command"),
    (".fit_cli", "add_fit_command"),
    (".cli", "add_bench_command"),
)


def add_bench_command(sub) -> None:
    """``warpcloth bench accuracy``: benchmarks that write reports (speed benchmarks live in benchmarks/)."""
    from .accuracy.cli import add_bench_arguments

    bench = sub.add_parser("bench", help="benchmarks: bench accuracy (error against wall time)",
                           description="Benchmarks that write reports.")
    kinds = bench.add_subparsers(dest="bench", metavar="BENCHMARK", parser_class=_Parser)
    kinds.required = True
    add_bench_arguments(kinds)


def _optional_commands(sub) -> None:
    import importlib

    for module, adder in _FEATURE_COMMANDS:
        getattr(importlib.import_module(module, __package__), adder)(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="warpcloth", description="A differentiable CS184 cloth simulator on NVIDIA Warp.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_simulate(sub)
    _optional_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ..scene import SceneError
    from ..stability import DivergenceError, PrecisionError

    args = build_parser().parse_args(argv)
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines between our messages
    try:
        return args.run(args)
    except (SceneError, PrecisionError) as e:
        return _bad_input(str(e))
    except DivergenceError as e:
        print(f"warpcloth: error: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    except KeyboardInterrupt:
        print("warpcloth: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
