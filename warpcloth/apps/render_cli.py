"""The ``warpcloth render`` and ``warpcloth study`` subcommands, wired into :mod:`warpcloth.apps.cli`.

``add_render_command`` / ``add_study_command`` take the subparsers object of the main parser; the four functions
they use (``add_*_arguments``, ``run_render``, ``run_study_cli``) work on any parser too.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from .errors import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    MAX_FRAMES,
    Activity,
    BadInput,
    check_memory,
    check_out_folder,
    check_outputs,
    error_message,
    fail,
    integer,
    one_line,
)

__all__ = ["EXIT_BAD_INPUT", "EXIT_OK", "add_render_command", "add_study_command", "load_frame", "run_render"]

DEFAULT_FRAME = 90  # a scene is simulated this many frames unless --frame says otherwise, as `simulate` does
MAX_SIDE = 16384  # pixels: the largest texture OpenGL implementations commonly allow; beyond, the image is a typo
MAX_SAMPLES = 64  # multisampling samples per pixel: more than any driver offers


def add_render_command(subparsers) -> None:
    """Adds ``render`` to the main parser's subcommands."""
    parser = subparsers.add_parser(
        "render",
        help="render one frame of a scene or of a USD stage to PNG",
        description="Render one frame headlessly (OpenGL through EGL) with one of the CS184 materials.",
    )
    add_render_arguments(parser)
    parser.set_defaults(run=run_render)


def add_study_command(subparsers) -> None:
    """Adds ``study`` to the main parser's subcommands."""
    parser = subparsers.add_parser(
        "study",
        help="simulate and render the CS184 writeup's comparison images as contact sheets",
        description="Simulate the shipped scenes with one parameter changed at a time and write labelled PNGs.",
    )
    add_study_arguments(parser)
    parser.set_defaults(run=run_study_cli)


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``warpcloth render``."""
    from .render.renderer import SHADERS

    parser.add_argument("input", help="scene JSON (simulated to --frame first) or a .usda/.usdc stage")
    parser.add_argument("--out", required=True, help="output PNG file")
    parser.add_argument("--shader", choices=SHADERS, default="phong", help="material (default phong)")
    parser.add_argument(
        "--frame",
        type=integer(0, MAX_FRAMES, "a frame number"),
        default=None,
        help=f"frame to render: a scene is simulated up to it (default {DEFAULT_FRAME}); "
        "a stage's frame number (default its last)",
    )
    parser.add_argument("--size", default="800x600", help="image size WIDTHxHEIGHT (default 800x600)")
    parser.add_argument(
        "--camera",
        default=None,
        metavar="EX,EY,EZ[,TX,TY,TZ[,FOV]]|cs184",
        help="the view. Default: from the +z side, 20 degrees up, vertical field of view 35 degrees, backed off "
        "until the cloth as it is at the rendered frame, the mesh colliders and the sphere fit in the image. "
        "'cs184': CS184's initial camera, fixed by the cloth's initial layout (looking along -z at the mean of its "
        "points with y halved, "
        "from 1.8 times its larger side away, field of view 35 degrees); it does not follow the cloth, so a cloth "
        "that falls or drapes may leave the frame. EX,EY,EZ[,TX,TY,TZ[,FOV]]: an explicit eye position and target, "
        "scene units, and vertical field of view, degrees; a missing target or field of view is the default view's",
    )
    parser.add_argument(
        "--terms", default="ambient,diffuse,specular", help="Blinn-Phong terms: ambient, diffuse, specular or all"
    )
    parser.add_argument("--texture", default=None, help="image file of the texture shader (default a checker)")
    parser.add_argument(
        "--height-map", default=None, help="grey image of bump and displacement heights (default tileable noise)"
    )
    parser.add_argument("--height-scale", type=float, default=0.02, help="displacement per unit height, scene units")
    parser.add_argument("--normal-scale", type=float, default=1.0, help="multiplier on the bump slopes")
    parser.add_argument(
        "--sphere-resolution",
        default="40x40",
        help="sphere LATITUDESxLONGITUDES, CS184's -a/-o (default 40x40); displacement needs many",
    )
    parser.add_argument("--springs", default=None, help="wireframe spring types, e.g. structural,shearing")
    parser.add_argument("--background", default="0.25,0.25,0.25", help="R,G,B clear colour in [0, 1]")
    parser.add_argument(
        "--samples",
        type=integer(0, MAX_SAMPLES, "a sample count"),
        default=4,
        help="multisampling samples per pixel (0 for none)",
    )
    parser.add_argument("--device", default="cpu", help="Warp device when simulating a scene (default cpu)")


def add_study_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``warpcloth study``."""
    from .study import SHEETS, StudySettings

    d = StudySettings()
    parser.add_argument("--out", default="study", help="output folder (default ./study)")
    parser.add_argument("--sheets", default=None, help=f"comma-separated subset of: {', '.join(SHEETS)}")
    parser.add_argument(
        "--frames",
        type=integer(1, MAX_FRAMES, "a frame count"),
        default=d.frames,
        help=f"frames to the rest state (default {d.frames})",
    )
    parser.add_argument("--size", default="x".join(map(str, d.size)), help="panel size WIDTHxHEIGHT")
    parser.add_argument("--device", default=d.device, help="Warp device (default cpu)")
    parser.add_argument("--ks", default=_numbers(d.ks_values), help="spring constants compared")
    parser.add_argument("--density", default=_numbers(d.density_values), help="densities compared")
    parser.add_argument("--damping", default=_numbers(d.damping_values), help="dampings compared (low, high)")
    parser.add_argument(
        "--self-collision-frames", default=_numbers(d.self_collision_frames), help="early, mid and rest frames"
    )
    parser.add_argument(
        "--sphere-resolutions",
        default=",".join(f"{a}x{b}" for a, b in d.sphere_resolutions),
        help="sphere resolutions of the bump / displacement sheet",
    )


def run_render(args: argparse.Namespace) -> int:
    """Runs ``warpcloth render``; returns the exit code (0, or 2 for bad input)."""
    from .render.camera import default_camera, framing_camera, parse_camera
    from .render.renderer import render_frame, save_png

    activity = _activity(args)
    try:
        size = parse_size(args.size)
        resolution = parse_resolution(args.sphere_resolution)
        background = _floats(args.background, 3, "--background")
        springs = tuple(s.strip() for s in args.springs.split(",")) if args.springs else None
        if not args.out.lower().endswith(".png"):
            raise BadInput(f"--out {args.out}: the output must be a .png file")
        inputs = {"the input": args.input, "--texture": args.texture, "--height-map": args.height_map}
        check_outputs({"--out": args.out}, inputs)
        for option in ("--texture", "--height-map"):
            path = inputs[option]
            if path is not None and not os.path.isfile(path):
                raise BadInput(f"{option} {path}: no such image file")
        check_memory(size[0] * size[1] * 4 * max(args.samples, 1) * 2, f"a {size[0]}x{size[1]} image")
        require_opengl()
        activity.will_write(args.out)
        scene, positions, frame = load_frame(args.input, args.frame, args.device, activity)
        camera = framing_camera(scene, positions)
        if args.camera == "cs184":
            camera = default_camera(scene)
        elif args.camera is not None:
            camera = parse_camera(args.camera, camera)
        activity.at("rendering")
        image = render_frame(
            scene,
            positions,
            args.shader,
            size=size,
            camera=camera,
            terms=args.terms,
            texture=args.texture,
            height_map=args.height_map,
            height_scale=args.height_scale,
            normal_scale=args.normal_scale,
            sphere_resolution=resolution,
            springs=springs,
            background=background,
            samples=args.samples,
            frame=frame,
        )
    except (BadInput, ValueError, OSError) as e:  # SceneError is a ValueError: bad input too
        return fail(error_message(e))
    activity.at(f"writing {args.out}")
    save_png(args.out, image)
    activity.wrote(args.out)
    print(f"wrote {args.out}: {args.shader}, {size[0]}x{size[1]}")
    return EXIT_OK


def run_study_cli(args: argparse.Namespace) -> int:
    """Runs ``warpcloth study``; returns the exit code (0, or 2 for bad input)."""
    from .study import SHEETS, run_study

    activity = _activity(args)
    try:
        sheets = [s.strip() for s in args.sheets.split(",")] if args.sheets else list(SHEETS)
        unknown = [s for s in sheets if s not in SHEETS]
        if unknown:
            raise BadInput(f"--sheets: unknown sheet {', '.join(unknown)} (expected some of: {', '.join(SHEETS)})")
        changes = {
            "frames": args.frames,
            "size": parse_size(args.size),
            "device": args.device,
            "ks_values": _floats(args.ks, None, "--ks"),
            "density_values": _floats(args.density, None, "--density"),
            "damping_values": _floats(args.damping, None, "--damping"),
            "self_collision_frames": _frame_list(args.self_collision_frames, 3, "--self-collision-frames"),
            "sphere_resolutions": tuple(parse_resolution(r) for r in args.sphere_resolutions.split(",")),
        }
        paths = [os.path.join(args.out, f"{name}.png") for name in sheets]
        check_study_folder(args.out, paths)
        frames = max(args.frames, *changes["self_collision_frames"])
        check_memory(_trajectory_bytes(_largest_shipped_cloth(), frames), f"a study of {frames} frames")
        require_opengl()
        activity.will_write(*paths)
        paths = run_study(args.out, sheets, progress=_progress_factory(activity), **changes)
    except (BadInput, ValueError, OSError) as e:
        return fail(error_message(e))
    for path in paths:
        print(f"wrote {path}")
    return EXIT_OK


def check_study_folder(folder: str, paths: list[str]) -> None:
    """Refuses, before any work, a study folder that is a file or cannot be created, and sheets that cannot be
    written in it."""
    check_out_folder(folder, {f"--out {folder}: sheet {os.path.basename(p)[:-4]}:": p for p in paths})


def require_opengl() -> None:
    """Refuses, before any simulation, a machine where no headless OpenGL context can be made.

    Raises:
        BadInput: the message says which packages provide one.
    """
    from .render.context import get_context

    try:
        get_context()
    except RuntimeError as e:
        raise BadInput(str(e)) from None


def load_frame(path: str, frame: int | None, device: str = "cpu", activity: Activity | None = None):
    """The scene, the cloth positions and the frame number of one frame of a scene (simulated) or of a USD stage
    that ``warpcloth simulate`` wrote.

    A stage that holds no simulation but marks its prims with warpcloth's attributes (a stage as a scene,
    :mod:`warpcloth.usd_scene`) is a scene: it is simulated to the frame.

    Returns:
        ``(scene, positions, frame)`` with positions (N, 3) float64.

    Raises:
        ValueError: the frame is not in the stage, or the stage holds neither a warpcloth simulation nor a scene.
        SceneError: the file is not a valid scene or stage.
        BadInput: the file is not a USD stage pxr can read, or the simulation would not fit in memory.
    """
    if os.path.splitext(path)[1].lower() in (".usda", ".usdc", ".usd") and not _marks_a_scene(path):
        trajectory = read_stage(path)
        if trajectory.scene is None:
            raise ValueError(f"{path}: the stage has no warpcloth scene (write it with `warpcloth simulate`)")
        if frame is None:
            return trajectory.scene, trajectory.points[-1], trajectory.frames[-1]
        if frame not in trajectory.frames:
            raise ValueError(
                f"{path}: no frame {frame} (frames {trajectory.frames[0]} to {trajectory.frames[-1]} are stored)"
            )
        return trajectory.scene, trajectory.points[trajectory.frames.index(frame)], frame
    from ..scene import load_scene
    from ..simulator import Simulator
    from .cli import simulate_rest

    scene = load_scene(path)
    frame = DEFAULT_FRAME if frame is None else frame
    if frame < 0:
        raise ValueError(f"--frame must be >= 0, got {frame}")
    check_memory(_trajectory_bytes(scene.cloth.num_points, frame), f"simulating {frame} frames")
    if frame == 0:
        return scene, Simulator(scene, device=device).rollout(0)[-1], 0
    simulator = Simulator(scene, device=device)
    progress = _progress_factory(activity)(f"simulating {os.path.basename(path)}")
    last = simulator.rollout(1)[-1]
    progress(1, frame)
    # Frame by frame as `simulate` goes, so that a far-beyond-usual run says what it will cost.
    rest = simulate_rest(simulator, frame, progress)
    return scene, rest[-1] if len(rest) else last, frame


def _marks_a_scene(path: str) -> bool:
    """Whether a stage is a scene (a prim marked ``warpcloth:cloth``) rather than one ``simulate`` wrote."""
    from ..usd import SCENE_KEY, _open_stage
    from ..usd_scene import CLOTH_FLAG

    stage = _open_stage(path)
    if SCENE_KEY in stage.GetRootLayer().customLayerData:
        return False
    return any(prim.GetAttribute(CLOTH_FLAG).Get() is True for prim in stage.Traverse())


def read_stage(path: str, num_points: int | None = None):
    """:func:`warpcloth.usd.read_trajectory`, with pxr's own errors (a file that is not a stage) as BadInput."""
    from ..usd import read_trajectory

    try:
        return read_trajectory(path, num_points=num_points)
    except RuntimeError as e:
        if not type(e).__module__.startswith("pxr"):  # only pxr's parse errors say the file is bad
            raise
        raise BadInput(f"{path}: cannot read it as a USD stage ({one_line(str(e))[:200]})") from None


def parse_size(text: str) -> tuple[int, int]:
    """``"800x600"`` -> ``(800, 600)``."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() and 0 < int(p) <= MAX_SIDE for p in parts):
        raise ValueError(f"--size must be WIDTHxHEIGHT in pixels, each 1 to {MAX_SIDE}, e.g. 800x600, got {text!r}")
    return int(parts[0]), int(parts[1])


def parse_resolution(text: str) -> tuple[int, int]:
    """``"40x40"`` or ``"40"`` -> ``(40, 40)`` sphere latitudes and longitudes."""
    parts = text.lower().split("x")
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or not all(p.isdigit() for p in parts) or int(parts[0]) < 2 or int(parts[1]) < 3:
        raise ValueError(f"sphere resolution must be LATxLON with LAT >= 2 and LON >= 3, got {text!r}")
    return int(parts[0]), int(parts[1])


def _floats(text: str, count: int | None, option: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or (count is not None and len(values) != count) or not np.all(np.isfinite(values)):
        expected = f"{count} comma-separated numbers" if count else "comma-separated numbers"
        raise ValueError(f"{option} expects {expected}, got {text!r}")
    return values


def _frame_list(text: str, count: int, option: str) -> tuple[int, ...]:
    values = _floats(text, count, option)
    if not all(v == int(v) and 0 <= v <= MAX_FRAMES for v in values):
        raise ValueError(f"{option} expects {count} comma-separated frame numbers from 0 to {MAX_FRAMES}, got {text!r}")
    return tuple(int(v) for v in values)


def _numbers(values) -> str:
    return ",".join(f"{v:g}" for v in values)


def _trajectory_bytes(masses: int, frames: int) -> int:
    from .cli import trajectory_bytes

    return trajectory_bytes(masses, frames)


def _largest_shipped_cloth() -> int:
    from ..scene import load_scene

    return max(load_scene(name).cloth.num_points for name in ("pinned2", "sphere", "selfCollision"))


def _activity(args: argparse.Namespace) -> Activity:
    # main() puts one in the arguments; a command run on its own (from a test, say) gets a fresh one.
    activity = getattr(args, "activity", None)
    return activity if activity is not None else Activity()


def _progress_factory(activity: Activity | None = None):
    from .cli import progress_printer  # the progress `simulate` shows: a bar on a terminal, else a line now and then

    return lambda label: progress_printer(label, activity=activity)
