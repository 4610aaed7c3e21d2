"""Shared helpers of the benchmark scripts: the machine's name and scaled CS184 scenes."""

from __future__ import annotations

import json
import subprocess

from warpcloth import load_scene
from warpcloth.apps.machine import cpu_name  # noqa: F401  (the benchmark scripts import it from here)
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


# warpcloth.grid_passes.CUDA_TILE_ROWS, CUDA_FAST_MATH, CUDA_STEP_REGION (None: two passes), CUDA_MAX_REGISTERS,
# CUDA_PATCH (None: the two passes in tiles of CUDA_TILE_ROWS rows), CUDA_FUSED_PASSES, CUDA_PROVOT_SPLIT (a layout
# file written before these two were keys gets True for both)
LAYOUT_KEYS = ("tile_rows", "fast_math", "step_region", "max_registers", "patch", "fused", "provot_split", "column")
LAYOUT_DEFAULTS = (0, False, None, None, None, True, True, 1)


def cuda_layout() -> dict:
    """The forward CUDA step's layout settings now in force (warpcloth/grid_passes.py)."""
    from warpcloth import grid_passes as g

    region, patch = g.CUDA_STEP_REGION, g.CUDA_PATCH
    return {"tile_rows": g.CUDA_TILE_ROWS, "fast_math": g.CUDA_FAST_MATH,
            "step_region": list(region) if region else None, "max_registers": g.CUDA_MAX_REGISTERS,
            "patch": list(patch) if patch else None, "fused": g.CUDA_FUSED_PASSES,
            "provot_split": g.CUDA_PROVOT_SPLIT, "column": g.CUDA_COLUMN_MASSES}


def set_cuda_layout(tile_rows: int, fast_math: bool, step_region=None, max_registers=None, patch=None,
                    fused=True, provot_split=True, column=1) -> None:
    from warpcloth import grid_passes as g

    g.CUDA_COLUMN_MASSES = int(column)
    g.CUDA_FUSED_PASSES = bool(fused)
    g.CUDA_PROVOT_SPLIT = bool(provot_split)
    g.CUDA_TILE_ROWS, g.CUDA_FAST_MATH = int(tile_rows), bool(fast_math)
    g.CUDA_STEP_REGION = tuple(int(k) for k in step_region) if step_region else None
    g.CUDA_MAX_REGISTERS = int(max_registers) if max_registers else None
    g.CUDA_PATCH = tuple(int(k) for k in patch) if patch else None


def parse_layout(text: str) -> tuple:
    """``"tile_rows[xM],fast_math[,WxH[xM]|none[,registers|none[,WxH[xM]|none[,fused|separate[,split|edges]]]]]"``
    as a layout tuple: tiles of ``tile_rows`` bands (``xM``: M masses a thread down its column), then after the
    first two, the one-pass step's blocks, a register cap, the two passes' patch, ``separate`` for the two passes
    as two stages instead of fused, and ``edges`` for the Provot pass's edge form at every mass, e.g. ``4,true``,
    ``4x2,true``, ``4,true,32x16``, ``4,true,32x32x4``, ``4,true,none,64``, ``4,true,none,none,32x8x2``,
    ``4,true,none,none,none,separate`` or ``4,true,none,none,none,fused,edges``."""
    parts = [p.strip().lower() for p in text.split(",")] + ["none"] * 5

    def shape(part):
        return tuple(int(k) for k in part.split("x")) if part != "none" else None

    registers = int(parts[3]) if parts[3] != "none" else None
    if parts[5] not in ("none", "fused", "separate"):
        raise ValueError(f"a layout's sixth field is 'fused' or 'separate', got {parts[5]!r} in {text!r}")
    if parts[6] not in ("none", "split", "edges"):
        raise ValueError(f"a layout's seventh field is 'split' or 'edges', got {parts[6]!r} in {text!r}")
    tile_rows, column = (*shape(parts[0]), 1)[:2]
    return (tile_rows, parts[1] == "true", shape(parts[2]), registers, shape(parts[4]), parts[5] != "separate",
            parts[6] != "edges", column)


def layout_label(layout: tuple) -> str:
    tile_rows, fast_math, region, registers, patch, fused, split, column = layout

    def blocks(shape):
        return f"{shape[0]}x{shape[1]}" + (f" masses, {shape[2]} a thread" if len(shape) > 2 else "")

    tiles = f"tile_rows {tile_rows}" + (f", {column} masses a thread" if column > 1 else "")
    passes = (f"one pass, blocks of {blocks(region)}" if region
              else f"two passes, patches of {blocks(patch)}" if patch else f"two passes, {tiles}")
    stages = "" if region else (", fused" if fused else ", separate stages") + ("" if split else ", Provot edge form")
    return f"{passes}{stages}, fast_math {fast_math}" + (f", at most {registers} registers" if registers else "")


def load_cuda_layout(path: str | None) -> dict:
    """Applies a layout file written by ``benchmarks.gpu_passes --best`` (if given); returns the layout in force."""
    if path:
        with open(path) as f:
            layout = json.load(f)
        set_cuda_layout(*(layout.get(k, default) for k, default in zip(LAYOUT_KEYS, LAYOUT_DEFAULTS)))
    return cuda_layout()
