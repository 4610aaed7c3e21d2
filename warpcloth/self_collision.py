"""The self-collision stage: neighbour search with ``wp.HashGrid`` and the pushes of kernels/self_collision.py."""

from __future__ import annotations

from collections.abc import Callable

import warp as wp

from .kernels.self_collision import self_collision_kernel, to_float32_kernel


def make_self_collision_stage(solver, differentiable: bool = False) -> Callable:
    """Returns ``run(material, last, src, dst)`` for the solver's self-collision stage."""
    if differentiable:
        from .diff.self_collision_pairs import make_pair_stage  # the tape-friendly form over candidate pairs

        return make_pair_stage(solver)

    scene, dtype, dev = solver.scene, solver.dtype, solver.device
    n = solver.num_points
    dim = solver.copies * n
    reach = 2.0 * scene.cloth.thickness
    collide_self = self_collision_kernel(dtype)
    to32 = to_float32_kernel(dtype)
    # Cells twice the reach wide: a query of radius `reach` then spans at most 2 x 2 x 2 cells.
    grid = wp.HashGrid(48, 48, 48, device=dev)
    grid.reserve(dim)
    points32 = wp.empty(dim, dtype=wp.vec3, device=dev) if dtype != wp.float32 else None

    def run_self_collision(mat, last, src, dst) -> None:
        points = src.x
        if points32 is not None:  # the hash grid takes float32 points
            wp.launch(to32, dim, inputs=[src.x], outputs=[points32], device=dev)
            points = points32
        grid.build(points, 2.0 * reach)
        wp.launch(collide_self, dim, device=dev,
                  inputs=[n, grid.id, solver.pinned, dtype(scene.cloth.thickness),
                          dtype(1.0 / scene.simulation.simulation_steps), points, src.x, src.v],
                  outputs=[dst.x, dst.v])

    return run_self_collision
