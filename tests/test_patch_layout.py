"""The two passes' patch layout (kernels/grid_patch.py; ``patch`` in kernels/grid_step.py), a CUDA layout in which
each block stages the positions its stencil reads in shared memory, as floats in one tile load.

The arithmetic is the row-major passes' (the same funcs, positions read from the patch), so both passes must give
their result bit for bit: at the grid's edges (where the patch's corner is clamped), where blocks overhang the
grid, in batches (whose copies follow each other in the rows the patch is loaded from), with pins and with rest
lengths read per spring. The CPU runs the blocks with or without ``wp.config.enable_cpu_blocks``.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from test_kernels_vs_oracle import grid_passes_of, grid_passes_start, separate_passes
from warpcloth.grid_passes import GridPasses
from warpcloth.kernels.grid_patch import patch_block


@pytest.fixture(params=[False, True], ids=["fibers-off", "cpu-blocks"])
def cpu_blocks(request):
    before = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = request.param
    yield request.param
    wp.config.enable_cpu_blocks = before


def two_passes(passes: GridPasses, mat, start, solver):
    return [a.numpy().copy() for state in separate_passes(passes, mat, start, solver) for a in (state.x, state.v)]


# Patches narrower and wider than the grid, one mass or several a thread; a batch of three copies; pins; the
# vertical selfCollision cloth (rest lengths per spring); a grid 70 wide and 9 high (blocks overhang it).
PATCH_CASES = [
    ("sphere+plane:small12:no-self-collision", 3, (8, 4)),
    ("sphere+plane:small12:no-self-collision", 2, (16, 8, 2)),
    ("pinned4:small16:pins:no-self-collision", 1, (4, 4)),
    ("selfCollision:small14", 1, (8, 8, 4)),
    ("pinned2:wide70x9", 1, (32, 8)),
    ("pinned2:wide70x9", 2, (64, 4, 2)),
]


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("case,copies,patch", PATCH_CASES)
def test_patch_layout_is_the_row_major_passes_bit_for_bit(cpu_blocks, case, copies, patch, precision):
    scene, solver, mat, x, start = grid_passes_start(case, copies, precision)
    want = two_passes(grid_passes_of(solver, scene, patch=False), mat, start, solver)
    staged = grid_passes_of(solver, scene, patch=patch)
    assert staged.patch == patch
    got = two_passes(staged, mat, start, solver)
    assert np.isfinite(want[2]).all() and not np.array_equal(want[2], np.tile(x, (copies, 1)).astype(want[2].dtype))
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("patch,message", [((6, 4), "multiple of 4"), ((8, 6, 4), "multiple of its masses")])
def test_patch_shapes_that_cannot_be_laid_out_are_refused(patch, message):
    with pytest.raises(ValueError, match=message):
        patch_block(patch)
