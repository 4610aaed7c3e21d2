"""Shared helpers of the benchmark scripts: the machine's name and scaled CS184 scenes."""

from __future__ import annotations

import json
import subprocess

from warpcloth import load_scene
from warpcloth.machine import cpu_name  # noqa: F401  (the benchmark scripts import it from here)
from warpcloth.scene import Scene
from importlib.resources import files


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


LAYOUT_KEYS = ("tile_rows", "fast_math")  # warpcloth.grid_passes.CUDA_TILE_ROWS, CUDA_FAST_MATH


def cuda_layout() -> dict:
    """The forward CUDA two-pass step's layout settings now in force (warpcloth/grid_passes.py)."""
    from warpcloth import grid_passes as g

    return {"tile_rows": g.CUDA_TILE_ROWS, "fast_math": g.CUDA_FAST_MATH}


def set_cuda_layout(tile_rows: int, fast_math: bool) -> None:
    from warpcloth import grid_passes as g

    g.CUDA_TILE_ROWS, g.CUDA_FAST_MATH = int(tile_rows), bool(fast_math)


def load_cuda_layout(path: str | None) -> dict:
    """Applies a layout file written by ``benchmarks.gpu_passes --best`` (if given); returns the layout in force."""
    if path:
        with open(path) as f:
            layout = json.load(f)
        set_cuda_layout(*(layout.get(k, default) for k, default in zip(LAYOUT_KEYS, (0, False))))
    return cuda_layout()
