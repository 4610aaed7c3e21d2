"""The fast-math float32 form of the forward kernels (kernels/integrate.py ``hooke_func(reciprocal_root=True)``,
kernels/grid_mass.py ``reciprocal_root_springs``): the spring force from one reciprocal square root.

On the CPU the reciprocal root is 1 / sqrtf (CUDA's rsqrtf is within 2 ulp of it), so these tests check the formula
and the threading through the passes; benchmarks/gpu_check.py compares the CUDA trajectories with the CPU's.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from cases import grid_passes_of, grid_passes_start, separate_passes, unwritten_state
from warpcloth.kernels.integrate import hooke_func


def spring_forces(xi: np.ndarray, xj: np.ndarray, rest: np.ndarray, k: float, **form) -> np.ndarray:
    """The force on each i of the springs (xi, xj) with ``hooke_func(wp.float32, **form)``, on the CPU."""
    hooke = hooke_func(wp.float32, **form)

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def forces(xi: wp.array(dtype=wp.vec3), xj: wp.array(dtype=wp.vec3), rest: wp.array(dtype=wp.float32),
               k: wp.float32, out: wp.array(dtype=wp.vec3)):
        s = wp.tid()
        out[s] = hooke(xi[s], xj[s], rest[s], k)

    out = wp.empty(len(xi), dtype=wp.vec3, device="cpu")
    wp.launch(forces, len(xi), inputs=[wp.array(xi, dtype=wp.vec3, device="cpu"),
                                       wp.array(xj, dtype=wp.vec3, device="cpu"),
                                       wp.array(rest, dtype=wp.float32, device="cpu"), k, out], device="cpu")
    return out.numpy()


def test_reciprocal_root_force_is_hookes_law_and_zero_for_coincident_ends():
    rng = np.random.default_rng(7)
    n = 4000
    xi = rng.uniform(-1.0, 1.0, size=(n, 3)).astype(np.float32)
    # Springs from 0.3x to 1.7x their rest length, and some with coincident ends.
    rest = rng.uniform(0.005, 0.05, size=n).astype(np.float32)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    xj = (xi + direction * (rest * rng.uniform(0.3, 1.7, size=n))[:, None]).astype(np.float32)
    xj[:50] = xi[:50]
    k = 5000.0
    got = spring_forces(xi, xj, rest, k, reciprocal_root=True)
    assert np.isfinite(got).all()
    np.testing.assert_array_equal(got[:50], 0.0)
    d = xj.astype(np.float64) - xi
    length = np.linalg.norm(d, axis=1)
    want = d[50:] * (k * (length[50:] - rest[50:]) / length[50:])[:, None]
    # float32 differences of positions near 1 carry ~1e-7 of error relative to the spring's length, which k
    # multiplies: the force is good to about k * 1e-7 * |d| / rest per coordinate, the exact form's too.
    scale = k * np.maximum(length[50:], rest[50:])
    assert (np.abs(got[50:] - want).max(axis=1) / scale).max() < 2e-6
    exact = spring_forces(xi, xj, rest, k)
    assert (np.abs(exact[50:] - want).max(axis=1) / scale).max() < 2e-6


def test_reciprocal_root_form_is_float32_only():
    with pytest.raises(ValueError, match="float32 only"):
        hooke_func(wp.float64, reciprocal_root=True)


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("case", ["sphere+plane:small12:no-self-collision", "pinned2:wide70x9"])
def test_fast_math_passes_follow_the_exact_ones(case, precision):
    # The fast-math tiled layout, fused (the CUDA default), against the differentiated row-major exact passes on
    # the same crumpled start (springs far from rest, Provot corrections, collider contacts). float64 keeps the
    # exact spring force, so it is the same bit for bit; float32 differs in the rounding of the forces only.
    scene, solver, mat, x, start = grid_passes_start(case, 1, precision)
    _, want = separate_passes(grid_passes_of(solver), mat, start, solver)
    fast = grid_passes_of(solver, tile_rows=4, fast_math=True)
    got = unwritten_state(solver)
    fast.run_fused(mat, start, start, got)
    if precision == "float64":
        np.testing.assert_array_equal(got.x.numpy(), want.x.numpy())
        np.testing.assert_array_equal(got.v.numpy(), want.v.numpy())
        return
    # A step moves a mass by |v| < 0.01 here; the forces' rounding changes that by a few ulp of x (|x| < 2).
    step = np.abs(want.v.numpy()).max()
    assert 1e-4 < step < 0.05
    np.testing.assert_allclose(got.x.numpy(), want.x.numpy(), rtol=0, atol=3e-7)
    np.testing.assert_allclose(got.v.numpy(), want.v.numpy(), rtol=0, atol=3e-7)
    assert not np.array_equal(got.v.numpy(), want.v.numpy()), "the fast form should round differently somewhere"
