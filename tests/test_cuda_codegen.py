"""The CUDA forms of the kernels that only a GPU runs, compiled here to sm_90 PTX (NVRTC ships in warp-lang; no GPU
or driver is needed), and what their PTX must show.

The CPU tests run the same Warp code, but some of it is CUDA-only: the tile load's 16-byte path, CUDA's fast math,
the block reductions of the kept neighbour list. A kernel that fails to compile for CUDA, or a patch layout whose
staging fell back to 4-byte loads, or whose stencil still reads global memory, fails here instead of on the first
GPU call.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import warp as wp

from warpcloth.kernels.grid_patch import patch_block
from warpcloth.kernels.grid_step import grid_provot_kernel, grid_step_kernel, grid_verlet_kernel, step_block
from warpcloth.kernels.integrate import enabled_directions
from warpcloth.kernels.self_collision_list import BOX_BLOCK, displacement_box_kernel, listed_push_kernel, stale_kernel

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


@pytest.mark.parametrize("pass_name", ["verlet", "provot"])
@pytest.mark.parametrize("patch", [(32, 8), (32, 16, 2)])
def test_patch_layout_stages_with_16_byte_loads_and_reads_its_stencil_from_shared_memory(tmp_path, pass_name, patch):
    if pass_name == "verlet":
        kernel = grid_verlet_kernel(wp.float32, ALL_SPRINGS, True, False, True, False, batched=False,
                                    fast_math=True, patch=patch)
    else:
        kernel = grid_provot_kernel(wp.float32, True, False, batched=False, fast_math=True, patch=patch)
    ptx = forward_ptx(kernel, patch_block(patch)[0], tmp_path)
    assert count(ptx, "ld.global.v4.u32") > 0  # the tile load's vector path
    assert count(ptx, "bar.sync") > 0
    # The stencil: the mass and its 12 neighbours, three coordinates each, from the patch.
    assert count(ptx, "ld.shared.f32") >= 13 * 3
    # Global scalar loads left: the edge blocks' scalar fallback of the tile load (about one per round of the
    # staged floats a thread copies, 6 or 7 here), the mass's own v and, in the Verlet pass, the material values
    # (10 to 14 in all); reading the neighbours from global memory would take 39.
    assert count(ptx, "ld.global.f32") < 20


def test_shipped_two_passes_read_the_stencil_from_global_memory(tmp_path):
    # The contrast the patch layout is for: in tiles of rows, every neighbour is three 4-byte global loads.
    kernel = grid_verlet_kernel(wp.float32, ALL_SPRINGS, True, False, True, False, batched=False, tile_rows=4,
                                fast_math=True)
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
    kernel = grid_verlet_kernel(wp.float64, ALL_SPRINGS, True, False, True, False, batched=False, tile_rows=4,
                                fast_math=True)
    ptx = forward_ptx(kernel, 256, tmp_path)
    assert count(ptx, "sqrt.rn.f64") == 2 * 12
    assert "rsqrt" not in ptx


def test_forward_provot_pass_tests_every_spring_before_reading_any_again(tmp_path):
    # The split layouts' Provot pass (kernels/grid_mass.py provot_mean_two_step_func): the interior masses' first
    # step reads the twelve neighbours with no branch between the loads; the exact sums read them again through
    # volatile loads (twelve of three coordinates, unrolled, in each of the interior and the edge forms), so that
    # the first step's values die at its test. Its edge form (the differentiated layout's) reads through plain
    # loads only.
    kernel = grid_provot_kernel(wp.float32, True, False, batched=False, tile_rows=4, fast_math=True,
                                v_in_place=True)
    ptx = forward_ptx(kernel, 256, tmp_path / "split")
    assert longest_branchless_run(ptx, "ld.global.f32") >= 12 * 3
    assert count(ptx, "ld.volatile.global.f32") == 2 * 12 * 3
    edges = grid_provot_kernel(wp.float32, True, False, batched=False, tile_rows=4, fast_math=True,
                               v_in_place=True, split=False)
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
    kernel = grid_verlet_kernel(wp.float32, ALL_SPRINGS, True, False, True, False, batched=False, tile_rows=4,
                                fast_math=True)
    exact = grid_verlet_kernel(wp.float32, ALL_SPRINGS, True, False, True, False, batched=False)
    assert longest_branchless_run(forward_ptx(kernel, 256, tmp_path / "forward"), "ld.global.f32") >= 12 * 3
    assert longest_branchless_run(forward_ptx(exact, 256, tmp_path / "exact"), "ld.global.f32") < 12


@pytest.mark.parametrize("region", [(36, 36, 4), (32, 16)])
def test_one_pass_step_stages_with_16_byte_loads(tmp_path, region):
    kernel = grid_step_kernel(wp.float32, ALL_SPRINGS, True, False, True, False, batched=False, region=region,
                              fast_math=True)
    ptx = forward_ptx(kernel, step_block(region)[0], tmp_path)
    assert count(ptx, "ld.global.v4.u32") > 0
    assert count(ptx, "ld.shared.f32") >= 13 * 3


@pytest.mark.parametrize("name", ["displacement_box", "stale", "listed_push"])
def test_kept_list_kernels_compile_for_cuda(tmp_path, name):
    # forward_ptx fails if the kernel does not compile for CUDA or has no forward entry.
    kernel, block = {"displacement_box": (displacement_box_kernel(wp.float32), BOX_BLOCK),
                     "stale": (stale_kernel(wp.float32), 1),
                     "listed_push": (listed_push_kernel(wp.float32, 32), 256)}[name]
    ptx = forward_ptx(kernel, block, tmp_path)
    if name == "displacement_box":
        # A block-wide reduction (barriers), then global atomics for the bounds, one per block and bound.
        assert count(ptx, "bar.sync") > 0
        assert "atom.global" in ptx


def test_gather_benchmark_kernels_compile_for_cuda(tmp_path, monkeypatch):
    # benchmarks/gpu_gather.py runs only on a GPU machine: its staged form must take the vector path there too.
    # benchmarks/ is not installed with warpcloth: import it from the repository.
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))
    from benchmarks.gpu_gather import floats_kernel, patch_kernel, vectors_kernel

    ptx = {}
    for k in (vectors_kernel, floats_kernel, patch_kernel):
        (tmp_path / k.key).mkdir()
        ptx[k.key] = forward_ptx(k, 256, tmp_path / k.key)
    assert count(ptx[patch_kernel.key], "ld.global.v4.u32") > 0
    assert count(ptx[vectors_kernel.key], "ld.shared.f32") == 0
