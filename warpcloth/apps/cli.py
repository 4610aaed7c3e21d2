"""The ``warpcloth`` command line: simulate, render, study, fit and bench.

Exit codes (see :mod:`warpcloth.apps.errors`): 0 success; 1 a bug (one line says so; ``--debug`` or
``WARPCLOTH_DEBUG=1`` shows the traceback); 2 bad input or an unusable resource (scene file, arguments, a device
that is not there, an output that cannot be written, settings float32 cannot represent, not enough memory or
disk); 3 the simulation diverged; 130 interrupted (SIGINT or SIGTERM). Errors are one line on stderr, never a
traceback, and no output file is left half-written. Results go to stdout; notes (kernel compilation, --substeps
auto, progress, warnings) to stderr. Warp's own log is off unless ``WARPCLOTH_WARP_LOG=1`` (see
:mod:`warpcloth._quiet`).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from collections.abc import Callable

from .._quiet import WARP_LOG_ENV
from .errors import (
    DEBUG_ENV,
    EXIT_BAD_INPUT,
    EXIT_DIVERGED,
    EXIT_OK,
    MAX_FRAMES,
    PROGRESS_ENV,
    Activity,
    BadInput,
    Progress,
    check_disk,
    check_memory,
    check_outputs,
    debug_requested,
    integer,
    number,
    run_command,
)

__all__ = ["EXIT_BAD_INPUT", "EXIT_DIVERGED", "EXIT_OK", "BadInput", "build_parser", "main", "progress_printer"]

# Bytes per mass per frame of a stage: points and normals, 3 floats each, about 12 characters a float in text
# (.usda) or 4 bytes in a binary crate (.usd, .usdc).
USD_BYTES_PER_MASS_FRAME = {".usda": 2 * 3 * 12, ".usd": 2 * 3 * 4, ".usdc": 2 * 3 * 4}
# A run is announced (with its cost) beyond these: mass-substeps per frame, substeps in all, and the
# self-collision radius (2 * thickness) in grid spacings, beyond which every mass meets many neighbours.
COSTLY_MASS_SUBSTEPS_PER_FRAME = 4_000_000
COSTLY_SUBSTEPS = 1_000_000
COSTLY_COLLISION_SPACINGS = 4.0
# Substeps per frame beyond which the count is a typo: 1e5 substeps at 90 fps is a substep of 0.1 microseconds.
MAX_SUBSTEPS = 100_000


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors exit 2 too, on one line with our prefix
        self.exit(EXIT_BAD_INPUT, f"warpcloth: error: {message} (see '{self.prog} --help')\n")


def frames_type(minimum: int = 1):
    """The argparse type of a frame count: ``minimum`` to :data:`MAX_FRAMES`."""
    return integer(minimum, MAX_FRAMES, "a frame count")


def substeps_type(text: str) -> int | str:
    """The argparse type of ``--substeps``: ``auto`` or a count from 1 to :data:`MAX_SUBSTEPS`."""
    if text == "auto":
        return text
    try:
        return integer(1, MAX_SUBSTEPS)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a substep count from 1 to {MAX_SUBSTEPS}, "
                                         f"got {text!r}") from None


def progress_printer(label: str, stream=None, activity: Activity | None = None) -> Progress:
    """A progress callback ``(done, total)``: a bar on a terminal, a line every few seconds otherwise."""
    return Progress(label, activity, stream)


def scene_help(what: str = "scene") -> str:
    """The help text of a SCENE argument: a file, or the name of a shipped scene."""
    from ..scene import shipped_scenes

    return f"{what}: a scene JSON file (CS184 format) or the name of a shipped scene ({', '.join(shipped_scenes())})"


def _add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a scene and write an animated USD stage",
                       description="Simulate a CS184 scene and write the cloth as an animated USD stage.")
    p.add_argument("scene", help=scene_help())
    p.add_argument("--out", required=True, help="output stage: .usda (text), .usd or .usdc (binary crate)")
    p.add_argument("--frames", type=frames_type(), default=90,
                   help=f"frames to simulate, 1 to {MAX_FRAMES} (default 90 = 1 s at 90 fps)")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:0 (default cpu)")
    p.add_argument("--substeps", type=substeps_type, default=None,
                   help=f"substeps per frame, 1 to {MAX_SUBSTEPS} (default: the scene's simulation_steps, 30 for "
                        "CS184 scenes), or 'auto': the smallest stable count that keeps the position error under "
                        "--tolerance")
    p.add_argument("--tolerance", type=number(0.0, strict=True), default=1e-2,
                   help="position error (scene units) that --substeps auto must stay under (default 0.01)")
    p.add_argument("--precision", choices=("float32", "float64"), default="float32")
    p.set_defaults(run=_run_simulate)


def _run_simulate(args) -> int:
    import numpy as np

    from ..scene import load_scene
    from ..simulator import Simulator
    from ..stability import scene_warnings
    from ..usd import write_usd

    activity = _activity(args)
    ext = os.path.splitext(args.out)[1].lower()
    if ext not in USD_BYTES_PER_MASS_FRAME:
        raise BadInput(f"--out {args.out}: the output must end in .usda (text), .usd or .usdc (binary)")
    check_outputs({"--out": args.out}, {"the scene": args.scene if os.path.isfile(args.scene) else None})
    scene = load_scene(args.scene)
    check_room(args.out, scene.cloth.num_points, args.frames)
    activity.will_write(args.out)
    # Kernels compile (once, then load from Warp's cache) in the pilot runs of --substeps auto, the simulator's
    # set-up and the first frame: that time is reported on its own, and the ms per step start after it.
    activity.at("preparing the simulation")
    with KernelCompilation():
        scene = _with_substeps(scene, args)
        for warning in scene_warnings(scene):
            print(f"warpcloth: warning: {warning}", file=sys.stderr)
        forewarn_cost(scene, args.frames)
        start = time.perf_counter()
        sim = Simulator(scene, device=args.device, precision=args.precision)
        trajectory = sim.rollout(1)
    progress = progress_printer("simulating", activity=activity)
    progress(1, args.frames)
    later = time.perf_counter()
    trajectory = np.concatenate([trajectory, simulate_rest(sim, args.frames, progress)])
    end = time.perf_counter()
    activity.at(f"writing {args.out}")
    progress.note(f"writing {args.out} ...")
    write_usd(args.out, scene, trajectory,
              metadata={"device": str(sim.device), "precision": args.precision, "frames": args.frames})
    activity.wrote(args.out)
    steps = (args.frames - 1) * scene.simulation.simulation_steps
    per_step = f", {(end - later) / steps * 1e3:.3f} ms per step after the first frame" if steps > 0 else ""
    frames = f"{args.frames} frame{'' if args.frames == 1 else 's'}"
    print(f"wrote {args.out}: {frames} of {scene.cloth.num_points} masses in {end - start:.2f} s{per_step}")
    return EXIT_OK


def _activity(args) -> Activity:
    # main() puts one in the arguments; a command run on its own (from a test, say) gets a fresh one.
    activity = getattr(args, "activity", None)
    return activity if activity is not None else Activity()


def trajectory_bytes(masses: int, frames: int) -> int:
    """Bytes of the float64 positions a rollout of ``frames`` frames holds in memory."""
    return (frames + 1) * masses * 3 * 8


def check_room(out: str, masses: int, frames: int) -> None:
    """Refuses a stage that will not fit: the positions in memory (twice: the rollout and the stage being
    written) and the file on the disk of ``out``.

    Raises:
        BadInput: the message says how much is needed and how much there is.
    """
    ext = os.path.splitext(out)[1].lower()
    stage = (frames + 1) * masses * USD_BYTES_PER_MASS_FRAME.get(ext, USD_BYTES_PER_MASS_FRAME[".usda"])
    check_memory(2 * trajectory_bytes(masses, frames), f"{frames} frames of {masses} masses")
    check_disk(out, stage, "--out")


def costly_reasons(scene, frames: int) -> list[str]:
    """Why a run of ``frames`` frames of ``scene`` costs far more than the usual one, if it does."""
    from ..stability import grid_spacing

    masses, substeps = scene.cloth.num_points, scene.simulation.simulation_steps
    reasons = []
    if masses * substeps > COSTLY_MASS_SUBSTEPS_PER_FRAME:
        reasons.append(f"{masses} masses x {substeps} substeps per frame")
    if frames * substeps > COSTLY_SUBSTEPS:
        reasons.append(f"{frames * substeps:,} substeps in all")
    if scene.self_collision_active:
        spacings = 2.0 * scene.cloth.thickness / grid_spacing(scene)
        if spacings > COSTLY_COLLISION_SPACINGS:
            reasons.append(f"a self-collision radius of {spacings:.0f} grid spacings (2 x thickness)")
    return reasons


def simulate_rest(sim, frames: int, progress: Callable[[int, int], None]):
    """Frames 2 to ``frames`` of ``sim``, whose first frame has run: (frames - 1, N, 3) positions.

    A far-beyond-usual run (:func:`costly_reasons`) is announced once on stderr, with its cost estimated from the
    second frame: the first one also compiled kernels, which would make the estimate much too long.
    """
    import numpy as np

    parts = [np.empty((0, *sim.positions.shape))]
    done = 1
    if frames > 1 and costly_reasons(sim.scene, frames):
        probe = time.perf_counter()
        parts.append(sim.rollout(1)[1:])
        done = 2
        progress(done, frames)
        announce_cost(sim.scene, frames, time.perf_counter() - probe)
    if frames > done:
        offset = done
        parts.append(sim.rollout(frames - done, progress=lambda k, n: progress(k + offset, n + offset))[1:])
    return np.concatenate(parts)


def forewarn_cost(scene, frames: int, stream=None) -> None:
    """Says, before the first frame, that a far-beyond-usual run is starting: its first frame (which also compiles
    kernels) can itself take minutes, and the estimate (:func:`announce_cost`) comes only after the second."""
    reasons = costly_reasons(scene, frames)
    if reasons:
        stream = stream or sys.stderr
        stream.write(f"warpcloth: note: a costly run ({'; '.join(reasons)}): setting up {scene.cloth.num_points} "
                     "masses and timing the first frames to estimate the rest\n")
        stream.flush()


def announce_cost(scene, frames: int, seconds_per_frame: float, stream=None) -> None:
    """Says once, on stderr, what a far-beyond-usual run will cost (masses, substeps, memory, time), then goes on."""
    from .errors import format_duration, format_size

    reasons = costly_reasons(scene, frames)
    if not reasons:
        return
    stream = stream or sys.stderr
    masses, substeps = scene.cloth.num_points, scene.simulation.simulation_steps
    memory = format_size(trajectory_bytes(masses, frames))
    total = format_duration(seconds_per_frame * frames)
    stream.write(f"warpcloth: note: a costly run ({'; '.join(reasons)}): {frames} frames of {masses} masses at "
                 f"{substeps} substeps per frame hold about {memory} of positions; a frame takes "
                 f"{seconds_per_frame:.2f} s, so all {frames} take about {total}\n")
    stream.flush()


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
                     epilog="Exit codes: 0 success, 1 a bug, 2 bad input or an unusable resource, 3 the simulation "
                            "diverged, 130 interrupted. Warp's own log (its banner, a line per kernel module, the "
                            f"CUDA-driver warning) is off; set {WARP_LOG_ENV}=1 to see it. Progress goes to stderr: "
                            f"a bar on a terminal, otherwise a line every {PROGRESS_ENV} seconds (default 5).")
    # main() takes --debug out of the arguments wherever it stands; it is declared here for --help.
    parser.add_argument("--debug", action="store_true",
                        help=f"print the traceback of an error too (or set {DEBUG_ENV}=1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_simulate(sub)
    _optional_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Runs the command line ``argv`` (default ``sys.argv[1:]``); returns its exit code.

    argparse's own errors (and ``--help``) raise ``SystemExit`` with code 2 (0), as argparse does.
    """
    # Importing warpcloth quieted Warp (no banner, no module-load lines, no missing-driver warning on a machine
    # without a GPU) unless WARPCLOTH_WARP_LOG=1: see warpcloth/_quiet.py.
    debug, argv = debug_requested(sys.argv[1:] if argv is None else list(argv))
    activity = Activity()

    def command() -> int:
        args = build_parser().parse_args(argv)
        args.activity = activity
        device = getattr(args, "device", None)
        if device is not None and (problem := device_problem(device)):
            raise BadInput(problem)
        return args.run(args)

    # Parsing runs inside too: an interrupt while the parser imports the commands' modules is an interrupt.
    return run_command(command, activity, debug)


if __name__ == "__main__":
    sys.exit(main())
