"""The ``warpcloth`` command line: simulate, render, study, fit and bench.

Exit codes: 0 success; 2 bad input (scene file, arguments, a device that is not there, settings float32 cannot
represent); 3 the simulation diverged. Errors are one message on stderr, never a traceback, and no output file is
left half-written. Results go to stdout; notes (kernel compilation, --substeps auto, warnings) to stderr. Warp's own
log is off unless ``WARPCLOTH_WARP_LOG=1`` (see :mod:`warpcloth._quiet`).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

from .._quiet import WARP_LOG_ENV

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3


class BadInput(Exception):
    """A command's input is wrong; :func:`main` prints the message and exits 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors exit 2 too, with our prefix
        self.print_usage(sys.stderr)
        self.exit(EXIT_BAD_INPUT, f"warpcloth: error: {message}\n")


def progress_printer(label: str, stream=None):
    """A progress callback ``(done, total)`` that draws a bar on a terminal and stays silent otherwise.

    The rate counts from the first call on, so that the first frame's kernel compilation does not drag it down.
    """
    stream = stream or sys.stderr
    if not stream.isatty():
        return None
    first = None  # (done, time) at the first call

    def show(done: int, total: int) -> None:
        nonlocal first
        now = time.perf_counter()
        first = first or (done, now)
        width = 30
        filled = int(width * done / max(total, 1))
        rate = f", {(done - first[0]) / max(now - first[1], 1e-9):.1f} frames/s" if done > first[0] else ""
        stream.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames{rate}")
        if done == total:
            stream.write("\n")
        stream.flush()

    return show


def scene_help(what: str = "scene") -> str:
    """The help text of a SCENE argument: a file, or the name of a shipped scene."""
    from ..scene import shipped_scenes

    return f"{what}: a scene JSON file (CS184 format) or the name of a shipped scene ({', '.join(shipped_scenes())})"


def _add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a scene and write an animated USD stage",
                       description="Simulate a CS184 scene and write the cloth as an animated USD stage.")
    p.add_argument("scene", help=scene_help())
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
    import numpy as np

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
    # Kernels compile (once, then load from Warp's cache) in the pilot runs of --substeps auto, the simulator's
    # set-up and the first frame: that time is reported on its own, and the ms per step start after it.
    with KernelCompilation():
        scene = _with_substeps(scene, args)
        for warning in scene_warnings(scene):
            print(f"warpcloth: warning: {warning}", file=sys.stderr)
        start = time.perf_counter()
        sim = Simulator(scene, device=args.device, precision=args.precision)
        trajectory = sim.rollout(min(args.frames, 1))
    progress = progress_printer("simulating")
    if progress is not None and args.frames:
        progress(1, args.frames)
    later = time.perf_counter()
    if args.frames > 1:
        shown = None if progress is None else (lambda done, total: progress(done + 1, total + 1))
        trajectory = np.concatenate([trajectory, sim.rollout(args.frames - 1, progress=shown)[1:]])
    end = time.perf_counter()
    write_usd(args.out, scene, trajectory,
              metadata={"device": str(sim.device), "precision": args.precision, "frames": args.frames})
    steps = (args.frames - 1) * scene.simulation.simulation_steps
    per_step = f", {(end - later) / steps * 1e3:.3f} ms per step after the first frame" if steps > 0 else ""
    frames = f"{args.frames} frame{'' if args.frames == 1 else 's'}"
    print(f"wrote {args.out}: {frames} of {scene.cloth.num_points} masses in {end - start:.2f} s{per_step}")
    return EXIT_OK


def _with_substeps(scene, args):
    """The scene at the substep count that ``--substeps`` asks for.

    Raises:
        BadInput: a bad ``--substeps`` or ``--tolerance``, or no count meets the tolerance.
    """
    if args.substeps == "auto":
        from .accuracy.sweep import choose_substeps

        if not args.tolerance > 0:
            raise BadInput(f"--tolerance must be > 0, got {args.tolerance}")
        # The error estimate holds for a material that is the same at every substep count.
        scene = scene.with_simulation(damping_mode="per_second")
        horizon = min(1.0, max(args.frames, 1) / scene.simulation.frames_per_sec)
        try:
            steps = choose_substeps(scene, args.tolerance, precision=args.precision, horizon=horizon,
                                    device=args.device, progress=lambda line: _note(f"choosing substeps: {line}"))
        except ValueError as e:
            raise BadInput(f"--substeps auto: {e}") from None
        _note(f"--substeps auto: {steps} substeps per frame keep the error under {args.tolerance:g}")
        return scene.with_simulation(simulation_steps=steps)
    if args.substeps is None:
        return scene
    try:
        steps = int(args.substeps)
    except ValueError:
        raise BadInput(f"--substeps must be an integer >= 1 or 'auto', got {args.substeps!r}") from None
    if steps < 1:
        raise BadInput(f"--substeps must be >= 1, got {steps}")
    return scene.with_simulation(simulation_steps=steps)


def _note(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class KernelCompilation:
    """A block during which Warp may compile kernels; says on stderr, once, how many it compiled and how long it took.

    Warp logs each module it loads as "Module ... took 812.31 ms (compiled)" or "(cached)" at its info level. The
    block runs with a Warp logger (this object) that counts the compiled ones and passes on warnings and errors, and
    the info lines too where Warp's log level showed them before (``WARPCLOTH_WARP_LOG=1``). On a terminal it also
    says when the first module has compiled, since the rest can take a minute. A Warp without ``wp.set_logger``
    runs the block unchanged and says nothing.
    """

    _COMPILED = re.compile(r" took ([0-9.]+) ms\s+\(compiled\)")

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.modules = 0  # modules compiled in the block
        self.seconds = 0.0  # their compile and load time, s

    def __enter__(self):
        import warp as wp

        self._previous = None
        if hasattr(wp, "set_logger"):
            self._previous = (wp.get_logger(), wp.config.log_level)
            wp.set_logger(self)
            wp.config.log_level = min(wp.config.log_level, wp.LOG_INFO)  # module loads are logged at info
        return self

    def __exit__(self, *exc) -> None:
        import warp as wp

        if self._previous is not None:
            wp.set_logger(self._previous[0])
            wp.config.log_level = self._previous[1]
        if self.modules:
            modules = f"{self.modules} kernel module{'' if self.modules == 1 else 's'}"
            self.stream.write(f"compiled {modules} in {self.seconds:.1f} s (cached for later runs)\n")
            self.stream.flush()

    # The Warp logger protocol (wp.set_logger).
    def info(self, message: str) -> None:
        import warp as wp

        found = self._COMPILED.search(message)
        if found:
            if self.modules == 0 and self.stream.isatty():
                self.stream.write("compiling kernels (first run; cached for later runs) ...\n")
                self.stream.flush()
            self.modules += 1
            self.seconds += float(found.group(1)) / 1e3
        if self._previous[1] <= wp.LOG_INFO:
            self._previous[0].info(message)

    def debug(self, message: str) -> None:
        self._previous[0].debug(message)  # Warp only calls it where its log level asks for debug lines

    def warning(self, message: str, category=None, stacklevel: int = 1) -> None:
        self._previous[0].warning(message, category=category, stacklevel=stacklevel + 1)

    def error(self, message: str) -> None:
        self._previous[0].error(message)


def device_problem(name: str) -> str | None:
    """Why the Warp device ``name`` cannot run here (a sentence for ``--device``), or None if it can."""
    import warp as wp

    present = [d.alias for d in wp.get_devices()]
    cuda_count = wp.get_cuda_device_count()
    if name in present or (name == "cuda" and cuda_count > 0):
        return None
    if name.startswith("cuda") and cuda_count == 0:
        why = ("Warp could not load the NVIDIA CUDA driver" if wp.get_cuda_driver_version() is None
               else "the CUDA driver reports no GPU")
        return f"--device {name}: no CUDA device is available on this machine ({why}); use --device cpu"
    return f"--device {name}: no such Warp device here (available: {', '.join(present)})"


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
    parser = _Parser(prog="warpcloth", description="A differentiable CS184 cloth simulator on NVIDIA Warp.",
                     epilog="Warp's own log (its banner, a line per kernel module, the CUDA-driver warning) is off; "
                            f"set {WARP_LOG_ENV}=1 to see it.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_simulate(sub)
    _optional_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ..scene import SceneError
    from ..stability import DivergenceError, PrecisionError

    # Importing warpcloth quieted Warp (no banner, no module-load lines, no missing-driver warning on a machine
    # without a GPU) unless WARPCLOTH_WARP_LOG=1: see warpcloth/_quiet.py.
    args = build_parser().parse_args(argv)
    device = getattr(args, "device", None)
    if device is not None and (problem := device_problem(device)):
        return _bad_input(problem)
    try:
        return args.run(args)
    except (SceneError, PrecisionError, BadInput) as e:
        return _bad_input(str(e))
    except DivergenceError as e:
        print(f"warpcloth: error: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    except KeyboardInterrupt:
        print("warpcloth: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
