"""Shared helpers of the benchmark scripts: the machine's name, the commit, and scaled CS184 scenes."""

from __future__ import annotations

import os
import subprocess

from warpcloth import load_scene
from warpcloth.apps.machine import cpu_name  # noqa: F401  (the benchmark scripts import it from here)
from warpcloth.scene import Scene
from importlib.resources import files


def commit() -> str:
    """The checkout's short commit hash, for the figures a benchmark prints ("unknown" outside a checkout)."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
                             cwd=os.path.dirname(os.path.abspath(__file__)))
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def gpu_name() -> str:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=20)
        return out.stdout.strip().splitlines()[0]
    except (OSError, IndexError, subprocess.SubprocessError):
        return "unknown GPU"


def shipped_scene(name: str) -> Scene:
    return load_scene(files("warpcloth.scenes") / f"{name}.json")


def grid_scene(base: Scene, points: int, self_collision: bool) -> Scene:
    """``base`` with a ``points`` x ``points`` cloth of the same size and material per area.

    The mass per point falls as 1 / points^2, so the explicit stability limit of the CS184 ks shrinks like
    1 / points; ks is scaled by (49 / (points - 1))^2 to keep the CS184 substep stable on every grid. The thickness
    keeps its ratio to the grid spacing (CS184: 0.0095 against 1/49).
    """
    c = base.cloth
    ratio = 49.0 / (points - 1)
    return base.with_cloth(num_width_points=points, num_height_points=points, ks=c.ks * ratio * ratio,
                           thickness=c.thickness * ratio).with_simulation(self_collision=self_collision)


def parse_layout(text: str):
    """``"tile_rows,fast_math"`` (e.g. ``8,true``; tile_rows 0: row-major) as the
    :class:`~warpcloth.SolverOptions` of the forward CUDA passes."""
    from warpcloth.options import SolverOptions

    parts = [p.strip().lower() for p in text.split(",")]
    if len(parts) != 2 or parts[1] not in ("true", "false"):
        raise ValueError(f"a layout is 'tile_rows,fast_math', e.g. '8,true'; got {text!r}")
    return SolverOptions(tile_rows=int(parts[0]), fast_math=parts[1] == "true")


def layout_label(options) -> str:
    tiles = f"tiles of {options.tile_rows} rows" if options.tile_rows else "row-major"
    return f"{tiles}, fast_math {options.fast_math}"


def layout_of(options) -> dict:
    """The layout fields of :class:`~warpcloth.SolverOptions` as JSON."""
    return {"tile_rows": options.tile_rows, "fast_math": options.fast_math, "hash_grid_cells": options.hash_grid_cells}
