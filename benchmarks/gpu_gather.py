"""GPU: what the stencil's memory pattern alone costs, without the springs' arithmetic.

Run on a CUDA machine: ``python -m benchmarks.gpu_gather [--sizes 1024,2048]``. Each kernel reads a mass's x and v
and its twelve stencil neighbours' x (the springs of kernels/grid_step.py), sums a cheap function of the offsets,
and writes x and v, 48 bytes a mass like a pass of the step. The positions are read three ways: as 12-byte vectors
from global memory (the shipped passes), as three float arrays (a layout the package does not use, for scale), and
from a block's patch staged in shared memory with one tile load (the patch layout, warpcloth.grid_passes.CUDA_PATCH).
A plain copy of x and v is the floor. Each is replayed 200 times from a CUDA graph; the times are per launch, with
the device's copy bandwidth measured in the same run. Each form's positions written are compared with the vectors'
(the same sums). ``--device cpu`` runs it too, as a check only (the patch form copies a whole patch per thread
there).
"""

from __future__ import annotations

import argparse
import functools
import time
from typing import Any

import numpy as np
import warp as wp

from warpcloth.kernels.grid_mass import position_func
from warpcloth.kernels.stencil import DIRECTION_OFFSETS, in_grid

from .common import gpu_name
from .gpu_speed import copy_bandwidth

REPEATS = 200
WIDTH, ROWS = 64, 4  # a block's tile: 4 rows of 64 masses, 256 threads
PAD_X, PAD_Y = 4, 2  # as kernels/grid_patch.py's patch layout
STAGED_W, STAGED_ROWS = WIDTH + 2 * PAD_X, ROWS + 2 * PAD_Y


@wp.func
def mass_of(tid: int, tiles_x: int):
    tile = tid // 256
    lane = tid - tile * 256
    ty = tile // tiles_x
    tx = tile - ty * tiles_x
    return tx, ty, tx * WIDTH + lane % WIDTH, ty * ROWS + lane // WIDTH


@wp.func
def finish(i: int, xi: wp.vec3, s: wp.vec3, v: wp.array(dtype=wp.vec3), x_out: wp.array(dtype=wp.vec3),
           v_out: wp.array(dtype=wp.vec3)):
    vn = v[i] * 0.99 + s * 1.0e-6
    x_out[i] = xi + vn
    v_out[i] = vn


@wp.kernel
def copy_kernel(nw: int, nh: int, tiles_x: int, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                x_out: wp.array(dtype=wp.vec3), v_out: wp.array(dtype=wp.vec3)):
    tx, ty, px, py = mass_of(wp.tid(), tiles_x)
    i = py * nw + px
    finish(i, x[i], wp.vec3(), v, x_out, v_out)


@wp.func
def soa_position(xs: wp.array2d(dtype=float), j: int):
    return wp.vec3(xs[0, j], xs[1, j], xs[2, j])


@functools.cache
def stencil_sum_func(position):
    """``stencil_sum(xs, c, stride, xi, px, py, nw, nh)``: a cheap function of the offsets to the mass's twelve
    stencil neighbours, positions read by ``position(xs, j)`` with the mass at ``c`` and rows ``stride`` apart."""

    @wp.func
    def stencil_sum(xs: Any, c: int, stride: int, xi: wp.vec3, px: int, py: int, nw: int, nh: int):
        s = wp.vec3()
        for d in range(wp.static(len(DIRECTION_OFFSETS))):
            dx = wp.static(DIRECTION_OFFSETS[d][0])
            dy = wp.static(DIRECTION_OFFSETS[d][1])
            for sign in range(2):
                k = 1 - 2 * sign
                if in_grid(px + k * dx, py + k * dy, nw, nh):
                    e = position(xs, c + k * (dy * stride + dx)) - xi
                    s += e * wp.dot(e, e)
        return s

    return stencil_sum


vector_sum = stencil_sum_func(position_func(wp.float32, False))
soa_sum = stencil_sum_func(soa_position)
patch_sum = stencil_sum_func(position_func(wp.float32, True))


@wp.kernel
def vectors_kernel(nw: int, nh: int, tiles_x: int, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                   x_out: wp.array(dtype=wp.vec3), v_out: wp.array(dtype=wp.vec3)):
    tx, ty, px, py = mass_of(wp.tid(), tiles_x)
    i = py * nw + px
    xi = x[i]
    finish(i, xi, vector_sum(x, i, nw, xi, px, py, nw, nh), v, x_out, v_out)


@wp.kernel
def floats_kernel(nw: int, nh: int, tiles_x: int, coords: wp.array2d(dtype=float), v: wp.array(dtype=wp.vec3),
                  x_out: wp.array(dtype=wp.vec3), v_out: wp.array(dtype=wp.vec3)):
    tx, ty, px, py = mass_of(wp.tid(), tiles_x)
    i = py * nw + px
    xi = soa_position(coords, i)
    finish(i, xi, soa_sum(coords, i, nw, xi, px, py, nw, nh), v, x_out, v_out)


@wp.kernel
def patch_kernel(nw: int, nh: int, tiles_x: int, x_rows: wp.array2d(dtype=float), v: wp.array(dtype=wp.vec3),
                 x_out: wp.array(dtype=wp.vec3), v_out: wp.array(dtype=wp.vec3)):
    tx, ty, px, py = mass_of(wp.tid(), tiles_x)
    x0 = wp.max(tx * WIDTH - PAD_X, 0)
    y0 = wp.max(ty * ROWS - PAD_Y, 0)
    staged = wp.tile_load(x_rows, shape=(wp.static(STAGED_ROWS), wp.static(3 * STAGED_W)), offset=(y0, 3 * x0),
                          storage="shared")
    p = wp.tile_reshape(staged, shape=(wp.static(STAGED_ROWS * 3 * STAGED_W),))
    c = (py - y0) * STAGED_W + px - x0
    xi = wp.vec3(p[3 * c], p[3 * c + 1], p[3 * c + 2])
    finish(py * nw + px, xi, patch_sum(p, c, STAGED_W, xi, px, py, nw, nh), v, x_out, v_out)


def per_launch(launch, device: str) -> float:
    launch()
    wp.synchronize_device(device)
    with wp.ScopedCapture(device=device) as capture:
        for _ in range(REPEATS):
            launch()
    wp.capture_launch(capture.graph)
    wp.synchronize_device(device)
    t = time.perf_counter()
    wp.capture_launch(capture.graph)
    wp.synchronize_device(device)
    return (time.perf_counter() - t) / REPEATS


def gather_times(n: int, device: str) -> dict[str, tuple[float, np.ndarray]]:
    """Seconds per launch and the positions written, per way of reading, on an n x n grid (n a multiple of 64)."""
    start = np.random.default_rng(0).random((n * n, 3)).astype(np.float32)
    x = wp.array(start, dtype=wp.vec3, device=device)
    v = wp.zeros_like(x)
    x_out, v_out = wp.zeros_like(x), wp.zeros_like(x)
    rows = wp.array(ptr=x.ptr, dtype=wp.float32, shape=(n, 3 * n), device=device, copy=False)
    coords = wp.array(np.ascontiguousarray(start.T), dtype=float, device=device)
    grid = [n, n, n // WIDTH]
    launch = dict(dim=n * n, device=device, block_dim=256)
    forms = {
        "copy": lambda: wp.launch(copy_kernel, inputs=[*grid, x, v, x_out, v_out], **launch),
        "vectors": lambda: wp.launch(vectors_kernel, inputs=[*grid, x, v, x_out, v_out], **launch),
        "floats": lambda: wp.launch(floats_kernel, inputs=[*grid, coords, v, x_out, v_out], **launch),
        "patch": lambda: wp.launch(patch_kernel, inputs=[*grid, rows, v, x_out, v_out], **launch),
    }
    out = {}
    for name, run in forms.items():
        x_out.zero_()
        out[name] = (per_launch(run, device), x_out.numpy())
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1024,2048")
    parser.add_argument("--device", default="cuda:0")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    bandwidth = copy_bandwidth(args.device) if wp.get_device(args.device).is_cuda else float("nan")
    print(f"device: {gpu_name()} ({args.device}), warp {wp.__version__}; copy bandwidth {bandwidth:.0f} GB/s")
    for n in (int(s) for s in args.sizes.split(",")):
        if n % WIDTH:
            raise SystemExit(f"--sizes: {n} is not a multiple of {WIDTH}")
        results = gather_times(n, args.device)
        reference = results["vectors"][1]
        for name, (seconds, written) in results.items():
            agree = "" if name == "copy" else f", max |difference| from vectors {np.abs(written - reference).max():.1e}"
            print(f"  {n}x{n} {name}: {seconds * 1e3:.4f} ms ({48 * n * n / seconds / 1e9:.0f} GB/s at 48 bytes a "
                  f"mass){agree}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
