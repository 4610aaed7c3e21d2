"""The CUDA forms of the forward passes, compiled here to sm_90 PTX (NVRTC ships in warp-lang; no GPU or driver is
needed), and what their PTX must show.

The CPU tests run the same Warp code, but some of it is CUDA-only: CUDA's fast math, the volatile rereads, the
pointer reads. These pin the compiler's output, so they are opt-in (``pytest -m codegen``): a Warp or CUDA update
may change it without anything being wrong.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import warp as wp

from warpcloth.kernels.grid_step import grid_provot_kernel, grid_verlet_kernel
from warpcloth.kernels.integrate import enabled_directions

pytestmark = pytest.mark.codegen

ALL_SPRINGS = enabled_directions(True, True, True)


def forward_ptx(kernel, block_dim: int, tmp_path) -> str:
    """The PTX of ``kernel``'s forward CUDA entry, compiled as a launch with ``block_dim`` threads would be."""
    Path(tmp_path).mkdir(parents=True, exist_ok=True)
    options = kernel.module.options
    saved = dict(options)
    options.update(block_dim=block_dim, enable_backward=False)
    try:
        wp.compile_aot_module(kernel.module, arch=90, module_dir=str(tmp_path), use_ptx=True)
    finally:
        options.clear()
        options.update(saved)
    (ptx,) = tmp_path.glob("*.ptx")
    text = ptx.read_bytes().replace(b"\x00", b"").decode()
    entries = re.split(r"\.visible \.entry ", text)[1:]
    name = re.sub(r"\W", "_", kernel.key)
    forward = [e for e in entries if e.startswith(name) and "cuda_kernel_forward" in e.split("(")[0]]
    assert len(forward) == 1, f"expected one forward entry for {name}"
    return forward[0]


def count(ptx: str, instruction: str) -> int:
    return len(re.findall(rf"\b{re.escape(instruction)}\b", ptx))


def test_shipped_two_passes_read_the_stencil_from_global_memory(tmp_path):
    # In tiles of rows, every neighbour is three 4-byte global loads (from the cache), none from shared memory.
    kernel = grid_verlet_kernel(wp.float32, ALL_SPRINGS, uniform_rest=True, has_pins=False, plane=True, sphere=False,
                                batched=False, tile_rows=4, fast_math=True)
    ptx = forward_ptx(kernel, 256, tmp_path)
    assert count(ptx, "ld.global.f32") >= 13 * 3
    assert count(ptx, "ld.shared.f32") == 0
    # Fast math, float32: one approximate reciprocal root a spring (kernels/integrate.py ``reciprocal_root``), in
    # each of the two forms of the stencil (interior and edges), and no square root or division in the springs.
    assert count(ptx, "rsqrt.approx.ftz.f32") == 2 * 12
    assert count(ptx, "sqrt.approx.ftz.f32") == 0
    assert count(ptx, "div.approx.ftz.f32") <= 2  # the step's dt^2 / m


def test_float64_fast_math_keeps_the_exact_spring_force(tmp_path):
    # Float64 keeps the exact form (CUDA and the CPU then agree to its rounding): a root and a division a spring.
    kernel = grid_verlet_kernel(wp.float64, ALL_SPRINGS, uniform_rest=True, has_pins=False, plane=True, sphere=False,
                                batched=False, tile_rows=4, fast_math=True)
    ptx = forward_ptx(kernel, 256, tmp_path)
    assert count(ptx, "sqrt.rn.f64") == 2 * 12
    assert "rsqrt" not in ptx


def test_forward_provot_pass_tests_every_spring_before_reading_any_again(tmp_path):
    # The split layouts' Provot pass (kernels/grid_mass.py provot_mean_two_step_func): the interior masses' first
    # step reads the twelve neighbours with no branch between the loads; the exact sums read them again through
    # volatile loads (twelve of three coordinates, unrolled, in each of the interior and the edge forms), so that
    # the first step's values die at its test. The differentiated layout's edge form reads through plain loads only.
    kernel = grid_provot_kernel(wp.float32, uniform_rest=True, has_pins=False, batched=False, tile_rows=4,
                                fast_math=True, v_in_place=True)
    ptx = forward_ptx(kernel, 256, tmp_path / "split")
    assert longest_branchless_run(ptx, "ld.global.f32") >= 12 * 3
    assert count(ptx, "ld.volatile.global.f32") == 2 * 12 * 3
    edges = grid_provot_kernel(wp.float32, uniform_rest=True, has_pins=False, batched=False)
    ptx = forward_ptx(edges, 256, tmp_path / "edges")
    assert count(ptx, "ld.volatile.global.f32") == 0
    assert longest_branchless_run(ptx, "ld.global.f32") < 12


def longest_branchless_run(ptx: str, load: str) -> int:
    """The most ``load`` instructions that follow one another with no branch between them."""
    longest = run = 0
    for line in ptx.splitlines():
        if line.strip().startswith(load):
            run += 1
            longest = max(longest, run)
        elif re.search(r"\bbra\b", line):
            run = 0
    return longest


def test_forward_verlet_pass_loads_an_interior_stencil_without_branches(tmp_path):
    # Where no neighbour needs a test (two or more masses inside every edge), the forward layouts' Verlet pass reads
    # the twelve neighbours' positions with no branch between the loads, so they can all be in flight together; the
    # edge form (and the differentiated row-major exact pass, which has no interior form) branches before each
    # neighbour.
    kernel = grid_verlet_kernel(wp.float32, ALL_SPRINGS, uniform_rest=True, has_pins=False, plane=True, sphere=False,
                                batched=False, tile_rows=4, fast_math=True)
    exact = grid_verlet_kernel(wp.float32, ALL_SPRINGS, uniform_rest=True, has_pins=False, plane=True, sphere=False,
                               batched=False)
    assert longest_branchless_run(forward_ptx(kernel, 256, tmp_path / "forward"), "ld.global.f32") >= 12 * 3
    assert longest_branchless_run(forward_ptx(exact, 256, tmp_path / "exact"), "ld.global.f32") < 12
